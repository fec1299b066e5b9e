"""Calibrate the executable criterion's weight rule on the physics outcomes of the shared objects.

The rule (``LoopParams.weight_safety``, docs/physics.md): a grasp ends a search only if
``q_gravity_design`` (its ``q_gravity`` at ``ExecutableParams.design_mu``, about the volume
estimate of the centre of mass, with the pads' support levers) is at least ``s`` times the
object's *estimated* weight per pad force, ``W_est / G`` (the volume estimate of
``services.grasp.com`` times the assumed density, over ``GripperParams.grip_force_n``). Two
design frictions are compared: 0.3 (``q_gravity_design`` here) and the search's 0.5
(``q_gravity``); the tree's default is the one this measurement chose (0.5, ``s`` = 3).

For every object of ``scripts/executable_results.py`` this reruns the runs of
``nbv evaluate --strategy seed --seed 0 --criterion executable --weight-safety 0`` in process
(the rule off: the runs as before it) and takes, at every accepted view, the best ``--per-step``
executable grasps the grasp stage published (``GraspSet.executable``, with their ``q_gravity``,
``q_gravity_design`` and the set's ``mass_kg``). Each grasp is simulated
(``services.physics``, the default gripper's pads, its grip force) at mu 0.5 and 0.3 and at
several densities: the object's own 1000 kg/m^3 and densities that make its true weight per
pad force ``W / G`` reach each of ``--levels`` (the same shape, heavier or lighter: the
physics of a heavier object of the same mesh). The robot's estimate scales with the density
it assumes, which the calibration sets to the simulated one, so ``W_est / G`` scales alike;
the error of the volume estimate itself is shown per object (``V_est / V_true``).

Printed: the volume estimate's error per object; per condition the held fraction of the grasps
the rule accepts, for a grid of ``s``, with the rule's measure at the design friction (0.3) and
at the search's (0.5), with and without the ``q_gravity >= 0.35`` floor; the AUC of the margin
``q / (W_est / G)`` against held; and the smallest ``s`` with >= 95 % held at mu 0.3 (and at
0.5). ``--json F`` writes every record.

    nice -n 10 python scripts/weight_calibration.py [--objects block,...] [--json F]

Needs ``$NBV_DATA_DIR``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def auc(score, label):
    from study_measures import auc as _auc

    return _auc(score, label)


def collect(name, flags, per_step, final_k, levels, log):
    """Grasps of one object's runs, each simulated at every (density, mu)."""
    from common.params import GRAVITY_M_S2, PhysicsParams
    from common.params_cli import loop_params_from_args, perception_params_from_args
    from services.cli import build_parser
    from services.commands.scan import scanner_from_args
    from services.physics.graspfile import grasp_from_dict, physics_mesh
    from services.physics.simulate import PadGripper, PhysicsObject, PhysicsScene
    from services.planner.loop import initial_rows, run_search
    from services.planner.planner import make_strategy

    a = build_parser().parse_args(["evaluate", *flags, "--strategy", "seed", "--seed", "0",
                                   "--criterion", "executable", "--weight-safety", "0",
                                   "--physics"])
    scanner = scanner_from_args(a)
    loop = loop_params_from_args(a)
    perception = perception_params_from_args(a)
    # q_gravity_design at mu 0.3, to compare with q_gravity (mu 0.5); the runs (rule off) do
    # not depend on it.
    perception = dataclasses.replace(perception, executable=dataclasses.replace(
        perception.executable, design_mu=0.3))
    ex = perception.executable
    mesh = physics_mesh(scanner.source, a.physics_mesh)
    pads = PadGripper.from_gripper(perception.gripper)
    base = PhysicsObject.from_mesh(mesh, PhysicsParams())
    G = pads.force_n
    wg0 = base.mass * GRAVITY_M_S2 / G
    # density factors: the object's own (1) and those that put W/G at each level
    factors = sorted({1.0, *[lv / wg0 for lv in levels]})
    scenes = {}
    for f in factors:
        obj = dataclasses.replace(base, mass=base.mass * f, inertia=base.inertia * f)
        for mu in (0.5, 0.3):
            pp = dataclasses.replace(PhysicsParams(), mu=mu)
            scenes[(f, mu)] = PhysicsScene(obj, pads, pp)
    grasps, volumes = [], []
    for k, row in enumerate(initial_rows(scanner.view_sphere, "all")):
        steps = []

        def on_step(scan, step, outcome, result, steps=steps):
            if outcome.grasps is not None and outcome.report.accepted:
                steps.append(outcome.grasps)

        trace = run_search(scanner, row, make_strategy("seed", loop, seed=k), loop, perception,
                           run_id=f"seed-{k}", on_step=on_step)
        for si, gs in enumerate(steps):
            last = si == len(steps) - 1
            if gs.mass_kg is not None and gs.executable:   # the sets the rule judges
                volumes.append(gs.mass_kg / ex.density_kg_m3)
            for gi, g in enumerate(gs.executable[:final_k if last else per_step]):
                grasps.append({"object": name, "run": k, "step": si, "rank": gi,
                               "final": last and gi == 0, "n_views": gs.n_views,
                               "q_gravity": float(g.q_gravity),
                               "q_gravity_design": float(g.q_gravity_design),
                               "mass_est_kg": float(gs.mass_kg), "width": float(g.width),
                               "grasp": g.as_dict(), "views_run": len(trace.result.views)})
    # deduplicate (the same grasp on the same cloud twice cannot happen; across clouds it may
    # be the same pair: keep each, its q differs)
    t0 = time.perf_counter()
    for i, r in enumerate(grasps):
        spec = grasp_from_dict(r["grasp"], f"{name} {i}")
        r["sims"] = []
        for f in factors:
            out = {}
            for mu in (0.5, 0.3):
                o = scenes[(f, mu)].run(spec)
                out[f"held_mu{mu}"] = bool(o.held)
                out["table_collision"] = bool(o.table_collision)
                out["pad_overlap"] = bool(o.pad_overlap)
            r["sims"].append({"density_factor": f, "w_over_g_true": wg0 * f,
                              "w_over_g_est": r["mass_est_kg"] * f * GRAVITY_M_S2 / G, **out})
    log(f"{name}: {len(grasps)} grasps x {len(factors)} densities x 2 mu in "
        f"{time.perf_counter() - t0:.0f} s; true volume {1e6 * base.mass / 1000:.0f} cm^3, "
        f"estimates median {1e6 * np.median(volumes):.0f} ({1e6 * min(volumes):.0f}-"
        f"{1e6 * max(volumes):.0f}) cm^3")
    vinfo = {"object": name, "true_volume_m3": base.mass / 1000.0, "true_mass_kg": base.mass,
             "w_over_g": wg0, "estimates_m3": volumes, "factors": factors}
    return grasps, vinfo


def table(samples, measure_key, floor, grid, conds=("held_mu0.5", "held_mu0.3")):
    rows = []
    for s in grid:
        sel = [x for x in samples if x[measure_key] >= s * x["w_over_g_est"]
               and (not floor or x["q_gravity"] >= 0.35)]
        rows.append((s, len(sel), *[(sum(x[c] for x in sel) / len(sel)) if sel else float("nan")
                                    for c in conds]))
    return rows


def main(argv=None) -> int:
    from executable_results import objects

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=None, help="comma-separated names (default: all)")
    ap.add_argument("--per-step", type=int, default=3,
                    help="best executable grasps taken at each view but the last (3)")
    ap.add_argument("--final", type=int, default=5,
                    help="best executable grasps taken at each run's last view (5)")
    ap.add_argument("--levels", default="0.25,0.4,0.55",
                    help="true W/G levels the densities are scaled to, besides 1000 kg/m^3")
    ap.add_argument("--json", default=None)
    ap.add_argument("--load", default=None, help="re-print from a --json file")
    args = ap.parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.load:
        data = json.loads(Path(args.load).read_text())
    else:
        want = None if args.objects is None else set(args.objects.split(","))
        levels = [float(x) for x in args.levels.split(",") if x]
        data = {"grasps": [], "volumes": []}
        for name, flags in objects():
            if want is not None and name not in want:
                continue
            g, v = collect(name, flags, args.per_step, args.final, levels, log)
            data["grasps"] += g
            data["volumes"].append(v)
        if args.json:
            Path(args.json).write_text(json.dumps(data) + "\n")
    samples = []
    for r in data["grasps"]:
        for s in r["sims"]:
            samples.append({"object": r["object"], "q_gravity": r["q_gravity"],
                            "q_gravity_design": r["q_gravity_design"], **s,
                            "native": s["density_factor"] == 1.0})
    print("Volume estimate (GraspSet.mass_kg / 1000 kg/m^3 of every accepted view with an "
          "executable grasp):\n")
    print("| object | true volume cm^3 | true mass g (1000 kg/m^3) | W/G | views | "
          "V_est / V_true median (min-max) |")
    print("|---|---|---|---|---|---|")
    for v in data["volumes"]:
        ratio = np.asarray(v["estimates_m3"]) / v["true_volume_m3"]
        print(f"| {v['object']} | {1e6 * v['true_volume_m3']:.0f} | {1e3 * v['true_mass_kg']:.0f} "
              f"| {v['w_over_g']:.2f} | {ratio.size} | {np.median(ratio):.2f} "
              f"({ratio.min():.2f}-{ratio.max():.2f}) |")
    n_g = len(data["grasps"])
    print(f"\n{n_g} grasps, {len(samples)} (grasp, density) samples, each at mu 0.5 and 0.3.")
    for key, label in (("q_gravity_design", "q_gravity at mu 0.3 (design)"),
                       ("q_gravity", "q_gravity at mu 0.5 (search)")):
        margin = [x[key] / x["w_over_g_est"] for x in samples]
        a5 = auc(margin, [x["held_mu0.5"] for x in samples])
        a3 = auc(margin, [x["held_mu0.3"] for x in samples])
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        print(f"\nmargin {label} / (W_est/G): AUC vs held {fmt(a5)} (mu 0.5), {fmt(a3)} "
              f"(mu 0.3)")
    grid = [0.0, 0.5, 0.75, 1.0, 1.1, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0]
    for key, label in (("q_gravity_design", "q_gravity at mu 0.3"),
                       ("q_gravity", "q_gravity at mu 0.5")):
        for floor in (True, False):
            print(f"\nrule: {label} >= s x W_est/G" + (" and q_gravity >= 0.35" if floor else "")
                  + "\n\n| s | samples accepted | held mu 0.5 | held mu 0.3 |\n|---|---|---|---|")
            for s, n, h5, h3 in table(samples, key, floor, grid):
                print(f"| {s:g} | {n} | {h5:.3f} | {h3:.3f} |")
    # the chosen form: design friction, with the floor; per object at the candidate factors
    print("\nper object, rule q_gravity at mu 0.3 >= s x W_est/G and q_gravity >= 0.35 "
          "(samples accepted, held mu 0.5 / mu 0.3):\n")
    names = list(dict.fromkeys(x["object"] for x in samples))
    cands = [1.0, 1.25, 1.5, 2.0]
    print("| object | W/G levels | " + " | ".join(f"s = {s:g}" for s in cands) + " |")
    print("|---|---|" + "---|" * len(cands))
    for nm in names:
        sub = [x for x in samples if x["object"] == nm]
        lv = sorted({round(x["w_over_g_true"], 2) for x in sub})
        cells = []
        for _s, n, h5, h3 in table(sub, "q_gravity_design", True, cands):
            cells.append(f"{n}: {h5:.2f} / {h3:.2f}" if n else "0")
        print(f"| {nm} | {', '.join(f'{v:g}' for v in lv)} | " + " | ".join(cells) + " |")
    print("\nthe same with the rule on q_gravity at mu 0.5 (the tree's default form; s = 3 "
          "the default factor):\n")
    cands5 = [2.0, 2.5, 3.0, 3.5]
    print("| object | " + " | ".join(f"s = {s:g}" for s in cands5) + " |")
    print("|---|" + "---|" * len(cands5))
    for nm in names:
        sub = [x for x in samples if x["object"] == nm]
        cells = [f"{n}: {h5:.2f} / {h3:.2f}" if n else "0"
                 for s, n, h5, h3 in table(sub, "q_gravity", True, cands5)]
        print(f"| {nm} | " + " | ".join(cells) + " |")
    print("\nsmallest s (step 0.05) with the held fractions wanted (floor q_gravity >= 0.35): "
          "(s, samples accepted, held mu 0.5, held mu 0.3); and with the bunny left out\n")
    print("| rule's measure | wanted held mu 0.5 / mu 0.3 | all objects | without the bunny |")
    print("|---|---|---|---|")
    for key, label in (("q_gravity_design", "q_gravity at mu 0.3"),
                       ("q_gravity", "q_gravity at mu 0.5")):
        for want5, want3 in ((0.95, 0.90), (0.95, 0.95)):
            cells = []
            for sub in (samples, [x for x in samples if x["object"] != "bunny scans"]):
                best = None
                for s in np.arange(0.5, 5.001, 0.05):
                    (_, n, h5, h3), = table(sub, key, True, [float(s)])
                    if n and h5 >= want5 and h3 >= want3:
                        best = f"{float(s):.2f} ({n}, {h5:.3f}, {h3:.3f})"
                        break
                cells.append(best or "none")
            print(f"| {label} | {want5:.0%} / {want3:.0%} | {cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
