"""``nbv physics``, and the ``--physics`` option of ``nbv evaluate``.

``nbv physics --object SRC --grasp FILE [--mu 0.5] [--json]`` simulates every grasp in FILE
(``nbv grasp --json``, ``nbv demo --json`` or ``nbv evaluate --json`` output) on the object's
true mesh (:mod:`services.physics.simulate`). ``nbv evaluate ... --physics`` does the same for
each run's final grasp and adds ``physics_success``, ``table_collisions`` and ``pad_overlaps``
(fractions of *all* runs, 0-1; a run without a grasp counts as neither held nor colliding) to
the summary, and a ``physics`` record to each run.
"""

from __future__ import annotations

import dataclasses
import json
import sys

__all__ = ["add_commands", "add_physics_args", "physics_params_from_args",
           "physics_for_evaluate"]


def add_physics_args(p, prefix: str = "") -> None:
    """Engine flags. ``prefix="physics-"`` for ``nbv evaluate`` (whose ``--mu`` is the grasp
    search's)."""
    from common.params import PhysicsParams

    d = PhysicsParams()
    g = p.add_argument_group("physics check")
    if prefix:
        g.add_argument("--physics", action="store_true",
                       help="simulate each run's final grasp (lift and hold) in MuJoCo")
    from common.params import GRIPPERS, PerceptionParams

    g.add_argument("--gripper", choices=sorted(GRIPPERS), default=None,
                   help=f"the gripper whose pads are simulated (and, for nbv evaluate, the one "
                        f"the executable search plans for) ({PerceptionParams().gripper.name})")
    g.add_argument("--grip-force", type=float, default=None, metavar="N",
                   help=f"squeeze of each simulated pad, newtons (and, for nbv evaluate, the one "
                        f"the weight rule assumes) ({PerceptionParams().gripper.grip_force_n:g})")
    g.add_argument(f"--{prefix}mu", dest="physics_mu", type=float, default=d.mu,
                   help=f"friction coefficient of the simulation ({d.mu:g})")
    g.add_argument(f"--{prefix}mesh", dest="physics_mesh", default=None, metavar="FILE",
                   help="scan sets: the mesh to simulate against, in the set's frame "
                        "(e.g. stanford-bunny-mesh/bun_zipper_res2.ply)")
    g.add_argument(f"--{prefix}timestep-ms", dest="physics_timestep_ms", type=float,
                   default=d.timestep_s * 1e3, help=f"simulation step, ms ({d.timestep_s * 1e3:g})")
    g.add_argument(f"--{prefix}condim", dest="physics_condim", type=int, choices=(3, 4, 6),
                   default=d.condim,
                   help=f"contact dimensionality: 4 = with torsional friction ({d.condim})")
    g.add_argument(f"--{prefix}density", dest="physics_density", type=float,
                   default=d.density_kg_m3, help=f"object density, kg/m^3 ({d.density_kg_m3:g})")


def physics_params_from_args(args):
    from common.params import PhysicsParams

    return dataclasses.replace(PhysicsParams(), mu=args.physics_mu,
                               timestep_s=args.physics_timestep_ms * 1e-3,
                               condim=args.physics_condim, density_kg_m3=args.physics_density)


def _scene(source, args):
    from common.params_cli import perception_params_from_args
    from services.physics.graspfile import physics_mesh
    from services.physics.simulate import PadGripper, PhysicsObject, PhysicsScene

    params = physics_params_from_args(args)
    mesh = physics_mesh(source, args.physics_mesh)
    # The pads of the gripper the grasp search planned for (--gripper, else the default).
    pads = PadGripper.from_gripper(perception_params_from_args(args).gripper)
    return PhysicsScene(PhysicsObject.from_mesh(mesh, params), pads, params)


def _record(label, src, grasp, outcome) -> dict:
    keep = {k: src[k] for k in ("quality", "q_friction", "q_distance", "mu_min") if k in src}
    return {"label": label, **keep, "p1": grasp.p1.tolist(), "p2": grasp.p2.tolist(),
            "approach": grasp.approach.tolist(), **outcome.as_dict()}


def physics_for_evaluate(doc: dict, scanner, args) -> dict:
    """Add ``physics`` to each run of an ``nbv evaluate`` document and the three fractions to
    its summary; returns ``doc``."""
    from services.physics.graspfile import grasp_from_dict

    scene = _scene(scanner.source, args)
    n = len(doc["runs"])
    held = table = overlap = 0
    for k, run in enumerate(doc["runs"]):
        if not run.get("grasp"):
            run["physics"] = None
            continue
        g = grasp_from_dict(run["grasp"], f"run {k} grasp")
        out = scene.run(g)
        run["physics"] = {**out.as_dict(), "approach": g.approach.tolist()}
        run["physics"].pop("wall_s")  # keep the document reproducible
        held += out.held
        table += out.table_collision
        overlap += out.pad_overlap
    doc["summary"].update({"physics_success": held / n if n else 0.0,
                           "table_collisions": table / n if n else 0.0,
                           "pad_overlaps": overlap / n if n else 0.0,
                           "physics_mu": args.physics_mu})
    return doc


def _cmd_physics(args) -> int:
    from services.physics.graspfile import load_grasps
    from services.scanner.objects import load_object

    grasps = load_grasps(args.grasp)
    source = load_object(args.object, scale=args.scale, up=args.up, rest=args.rest)
    scene = _scene(source, args)
    records = [_record(lab, src, g, scene.run(g)) for lab, src, g in grasps]
    doc = {"object": source.name, "mu": args.physics_mu, "engine": "mujoco",
           "mass_kg": scene.obj.mass, "com": scene.obj.com.tolist(),
           "convex_parts": len(scene.obj.parts.parts), "decomposition_cached":
               scene.obj.parts.cached, "grasps": records,
           "held": sum(r["held"] for r in records) / len(records)}
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"{doc['object']}: mass {1e3 * doc['mass_kg']:.0f} g, {doc['convex_parts']} convex "
          f"parts, mu {args.physics_mu}")
    for r in records:
        flags = [n for n in ("table_collision", "pad_overlap", "approach_overlap") if r[n]]
        q = f"Q {r['quality']:.3f} " if "quality" in r else ""
        print(f"  {r['label'] or 'grasp'}: {q}width {1e3 * r['width_m']:.1f} mm -> "
              f"{'HELD' if r['held'] else 'DROPPED'} (lift {1e3 * r['com_lift_m']:.1f} mm, "
              f"swing {r['swing_deg']:.1f} deg, pads touching {r['pads_touching']})"
              f"{' [' + ', '.join(flags) + ']' if flags else ''}  {r['wall_s']:.2f} s")
    print(f"held {doc['held']:.0%} of {len(records)}", file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    from common.params_cli import add_scanner_args as add_object_args

    p = sub.add_parser("physics", help="simulate grasps (lift and hold) on the object's mesh")
    add_object_args(p, sensor_flags=False)
    p.add_argument("--grasp", required=True, metavar="FILE",
                   help="JSON from nbv grasp --json, nbv demo --json or nbv evaluate --json")
    add_physics_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_physics)
