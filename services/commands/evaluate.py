"""``nbv evaluate`` and ``nbv pairs``: the report's Appendix C and Appendices A-B experiments."""

from __future__ import annotations

import json
import sys
import time

from common.params_cli import (
    add_horizon_arg,
    add_loop_args,
    add_registration_args,
    add_rest_arg,
    loop_params_from_args,
)
from common.params_cli import perception_params_from_args as perception_from_args

__all__ = ["add_commands",
           "parse_view"]


def parse_view(text: str, scanner):
    """A scan name (scan sets) or what :func:`services.commands.scan.parse_view` reads
    (``AZ,EL`` in degrees, or a view id) -> capture argument."""
    from services.commands.scan import parse_view as parse_az_el_or_id

    for v in scanner.views():
        if v.get("name") == text.strip():
            return int(v["id"])
    return parse_az_el_or_id(text)


def _conditions(args, scanner) -> dict:
    return {"sphere": scanner.view_sphere.name, "cells": len(scanner.view_sphere),
            "criterion": args.criterion,
            "threshold": loop_params_from_args(args).threshold,
            "weight_safety": loop_params_from_args(args).weight_safety, "mu": args.mu,
            "max_views": args.max_views,
            "earlier_grasps": args.earlier_grasps, "vote_margin": args.vote_margin,
            "pose_error_mm": getattr(args, "pose_error_mm", None),
            "pose_error_deg": getattr(args, "pose_error_deg", None),
            "min_elevation_deg": getattr(args, "min_elevation", None),
            "max_elevation_deg": getattr(args, "max_elevation", None),
            "seed": args.seed}


def run_record(trace, timings: bool = False) -> dict:
    """One run of ``nbv evaluate`` as JSON (views in order, votes, patches, qualities).

    ``travel_deg``: great-circle angles between consecutive scans, summed (degrees).
    With ``timings``, ``decision_ms`` lists the planning time of each decision (the only
    field that differs between two runs with the same seed).
    """
    from services.planner.strategies import travel_deg

    r = trace.result
    views = r.views
    first = views[0]
    extra = {"decision_ms": [round(x, 3) for x in trace.decision_ms]} if timings else {}
    return {
        "initial": {"id": first["id"], "azimuth_deg": first["azimuth_deg"],
                    "elevation_deg": first["elevation_deg"]},
        "views": views,
        "n_views": len(views),
        "n_registered": sum(1 for v in views if v["accepted"]),
        "success": bool(r.success),
        "reason": r.reason,
        "quality_after": [round(q, 6) for q in r.quality_after],
        "final_quality": round(r.quality_after[-1], 6) if r.quality_after else 0.0,
        "patches_per_view": trace.patch_counts,
        "grasp": None if r.grasp is None else r.grasp.as_dict(),
        "travel_deg": round(travel_deg(views), 6),
        **extra,
    }


def summarise(runs: list[dict], max_views: int) -> dict:
    """Fractions of runs; ``mean_views`` counts a failed run as the whole budget
    (``max_views``), for every strategy alike, so running out of views early is no gain."""
    n = len(runs)
    ok = [r for r in runs if r["success"]]
    qs = [r["final_quality"] for r in runs if r["final_quality"] is not None]
    return {
        "runs": n,
        "success_rate": len(ok) / n if n else 0.0,
        "within_2": sum(r["n_views"] <= 2 for r in ok) / n if n else 0.0,
        "within_3": sum(r["n_views"] <= 3 for r in ok) / n if n else 0.0,
        "mean_views": (sum(r["n_views"] if r["success"] else max_views for r in runs) / n
                       if n else 0.0),
        "mean_views_success": (sum(r["n_views"] for r in ok) / len(ok)) if ok else None,
        "mean_final_quality": sum(qs) / len(qs) if qs else None,
        "max_views": max_views,
        "mean_travel_deg": (sum(r["travel_deg"] for r in runs if "travel_deg" in r)
                            / max(1, sum("travel_deg" in r for r in runs))),
        **_mean_decision(runs),
    }


def _mean_decision(runs: list[dict]) -> dict:
    """``{"mean_decision_ms": ...}`` over every decision of runs that carry timings."""
    ms = [x for r in runs for x in r.get("decision_ms", ())]
    if not any("decision_ms" in r for r in runs):
        return {}
    return {"mean_decision_ms": sum(ms) / len(ms) if ms else 0.0,
            "max_decision_ms": max(ms) if ms else 0.0}


def evaluate(scanner, strategy: str, initial: str, loop, perception, seed: int = 0,
             oracle_depth: int = 4, progress: bool = False, oracle_budget: int = 4000,
             timings: bool = False, rrd_dir=None) -> dict:
    """Run the loop from each initial view; return the JSON document of ``nbv evaluate``.

    With ``timings`` every run carries ``decision_ms`` and the summary ``mean_decision_ms``
    (measured, so not reproducible); without, the same seed gives the same document.
    With ``rrd_dir`` each run is drawn by the recorder's routing into
    ``<rrd_dir>/<run_id>/recording.rrd`` (its ``recording`` in the run's record), with the
    object's true mesh hidden at ``world/truth`` and the parameter trees as properties.
    """
    from services.planner.loop import initial_rows, run_search
    from services.planner.oracle import oracle_search
    from services.planner.planner import make_strategy

    draw = None
    if rrd_dir is not None:
        if strategy == "oracle":
            raise ValueError("--rrd-dir: expected a strategy that runs the loop (seed, random, "
                             "ig, antipodal), got oracle (a tree search, not one run)")
        from common.keys import KeySpace
        from services.recorder.main import RecorderState
        from services.scanner.objects import MeshObject

        draw = RecorderState(rrd_dir, KeySpace(), gripper=perception.gripper,
                             truth=scanner.source if isinstance(scanner.source, MeshObject)
                             else None)

    rows = initial_rows(scanner.view_sphere, initial)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(rows), desc=f"{scanner.name} {strategy}", unit="run", file=sys.stderr)
    runs = []
    for k, row in enumerate(rows):
        if strategy == "oracle":
            res = oracle_search(scanner, row, loop, perception, max_depth=oracle_depth,
                                node_budget=oracle_budget, run_id=f"oracle-{k}")
            if res.trace is None:
                v = {"id": int(scanner.view_sphere.ids[row]),
                     "azimuth_deg": float(scanner.view_sphere.azimuth_deg[row]),
                     "elevation_deg": float(scanner.view_sphere.elevation_deg[row])}
                rec = {"initial": v, "views": [v], "n_views": None, "n_registered": None,
                       "success": False, "reason": res.note, "quality_after": [],
                       "final_quality": None, "patches_per_view": [], "grasp": None,
                       "lower_bound_views": oracle_depth + 1 if res.exact else None}
            else:
                rec = run_record(res.trace, timings)
            rec["oracle"] = {"exact": res.exact, "nodes": res.nodes, "note": res.note}
        else:
            # A fresh strategy per run: the random strategy is seeded per initial view so that
            # one run's draws do not depend on the runs before it.
            strat = make_strategy(strategy, loop, seed=seed * 1000 + k)
            run_id, on_step = f"{strategy}-{k}", None
            if draw is not None:
                draw.properties(run_id, perception=perception, loop=loop)

                def on_step(scan, step, outcome, result, run_id=run_id):
                    draw.draw_step(run_id, scanner.name, scan, step, outcome, result)
            trace = run_search(scanner, row, strat, loop, perception, run_id=run_id,
                               on_step=on_step)
            rec = run_record(trace, timings)
            if draw is not None:
                draw.handle(draw.keys.result(run_id), trace.result)
                rec["recording"] = str(draw.path_of(run_id))
        runs.append(rec)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    # Timings stay out of the document (same --seed, same JSON); the command prints them.
    doc = {"object": scanner.name, "strategy": strategy, "runs": runs,
           "summary": summarise(runs, loop.max_views)}
    return doc


def _cmd_evaluate(args) -> int:
    from services.commands.scan import scanner_from_args

    scanner = scanner_from_args(args)
    loop = loop_params_from_args(args)
    perception = perception_from_args(args)
    t0 = time.perf_counter()
    if args.rrd_dir is not None and args.strategy == "oracle":
        print("nbv evaluate: error: --rrd-dir: expected a strategy that runs the loop (seed, "
              "random, ig, antipodal), got oracle", file=sys.stderr)
        return 2
    doc = evaluate(scanner, args.strategy, args.initial, loop, perception, seed=args.seed,
                   oracle_depth=args.oracle_depth, progress=sys.stderr.isatty(),
                   oracle_budget=args.oracle_budget, timings=args.timings,
                   rrd_dir=args.rrd_dir)
    elapsed = time.perf_counter() - t0
    doc["conditions"] = _conditions(args, scanner)
    if args.physics:
        from services.commands.physics import physics_for_evaluate

        physics_for_evaluate(doc, scanner, args)
    text = json.dumps(doc, indent=1)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    s = doc["summary"]
    dm = s.get("mean_decision_ms")
    print(f"{doc['object']} / {doc['strategy']}: {s['runs']} runs, success "
          f"{s['success_rate']:.0%}, within 2 views {s['within_2']:.0%}, within 3 "
          f"{s['within_3']:.0%}, mean views {s['mean_views']:.2f}, mean travel "
          f"{s['mean_travel_deg']:.0f} deg, decision "
          f"{'n/a' if dm is None else f'{dm:.1f} ms'}, "
          f"elapsed {elapsed:.2f} s", file=sys.stderr)
    if not args.json:
        print(text)
    return 0


def _cmd_pairs(args) -> int:
    from services.commands.scan import scanner_from_args
    from services.planner.pairs import pair_tables, plot_pairs

    scanner = scanner_from_args(args)
    perception = perception_from_args(args)
    doc = pair_tables(scanner, perception)
    text = json.dumps(doc, indent=1)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    else:
        print(text)
    if args.plot:
        plot_pairs(doc, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    from common.params_cli import add_scanner_args as add_object_args

    p = sub.add_parser("evaluate", help="the report's Appendix C experiment: run the loop from "
                                        "each initial view")
    add_object_args(p)
    add_loop_args(p)
    add_registration_args(p)
    add_horizon_arg(p)
    add_rest_arg(p)
    p.add_argument("--strategy", choices=("seed", "random", "oracle", "ig", "antipodal"),
                   default="seed")
    p.add_argument("--timings", action="store_true",
                   help="add the measured planning time per decision (decision_ms per run, "
                        "mean_decision_ms in the summary); off by default so that the same "
                        "--seed gives the same JSON")
    p.add_argument("--initial", default="all",
                   help="all (the 8 azimuths at elevation 45), an azimuth in degrees, or id:N")
    p.add_argument("--oracle-depth", type=int, default=4, help="oracle search depth cap (views)")
    p.add_argument("--oracle-budget", type=int, default=4000,
                   help="oracle: most perception steps per initial view (then a lower bound)")
    p.add_argument("--json", metavar="FILE", help="write the JSON document to FILE")
    p.add_argument("--rrd-dir", default=None, metavar="DIR",
                   help="write each run's Rerun recording to DIR/<run_id>/recording.rrd, with "
                        "the true mesh (hidden by default) to compare with (docs/recording.md)")
    from services.commands.physics import add_physics_args

    add_physics_args(p, prefix="physics-")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("pairs", help="the report's Appendices A and B for every pair of views")
    add_object_args(p)
    add_loop_args(p)
    add_registration_args(p)
    p.add_argument("--json", metavar="FILE", help="write the JSON document to FILE")
    p.add_argument("--plot", metavar="FILE.png", help="heatmaps laid out like Tables B.1-B.9")
    p.set_defaults(func=_cmd_pairs)
