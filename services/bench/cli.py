"""``nbv bench``: per-stage times on clouds of about 4k, 40k and 200k points.

Stages and inputs (each timed on its own, median of ``--repeats`` runs, milliseconds):

* ``registration_ms``: ICP of a second scan onto a one-scan model
  (:func:`services.bench.fusion.make_case`, a smooth bumpy surface, 1 mm / 0.5 deg off);
* ``fusion_ms``: the whole fusion step of that scan (normals, registration, fusion);
* ``patches_ms``, ``grasps_ms``: patches and grasps on a fused box cloud of the same size
  at 1 mm spacing (:func:`services.bench.grasp.make_box_cloud`), which has opposed faces, so
  the grasp stage has real work.

Targets (issue): 4k points: registration, patches and grasps each under 15 ms; 40k: each
under 150 ms; patches no worse than O(n log n). ``--scan`` adds the scanner's 4k-point view
(target under 20 ms); ``--distributed`` the demo run over Zenoh beside the in-process loop.
"""

from __future__ import annotations

import json
import math
import sys

__all__ = ["add_commands", "run_bench"]

TARGETS_MS = {4_000: 15.0, 40_000: 150.0}


def run_bench(sizes=(4_000, 40_000, 200_000), repeats: int = 5) -> dict:
    from services.bench.fusion import make_case, time_fusion, time_registration
    from services.bench.grasp import make_box_cloud, time_grasps, time_patches

    rows = []
    for n in sizes:
        case = make_case(n, "synthetic")
        reg = time_registration(case.state.points, case.scan_points, case.state.normals,
                                spacing_m=case.scan.spacing_m,
                                view_direction=case.scan.view_direction,
                                scan_normals=case.scan_normals, repeats=repeats)
        fus = time_fusion(case.state, case.scan, repeats=repeats)
        pts, dirs = make_box_cloud(n, seed=0)[:2]
        patches, pf = time_patches(pts, dirs, repeat=repeats)
        _, gf = time_grasps(patches, pts, repeat=repeats)
        rows.append({"points": int(len(pts)), "registration_points": int(reg["n_points"]),
                     "registration_ms": round(reg["ms_median"], 2),
                     "fusion_ms": round(fus["ms_median"], 2),
                     "patches_ms": round(pf["ms_median"], 2),
                     "grasps_ms": round(gf["ms_median"], 2),
                     "patches": int(pf["patches"]), "pairs_scored": int(gf["pairs_scored"]),
                     "force_closure": int(gf["force_closure"])})
    for a, b in zip(rows, rows[1:], strict=False):
        ratio_n = b["points"] / a["points"]
        nlogn = ratio_n * math.log(b["points"]) / math.log(a["points"])
        b["scaling"] = {k: round(b[k] / a[k], 2) if a[k] > 0 else None
                        for k in ("registration_ms", "fusion_ms", "patches_ms", "grasps_ms")}
        b["scaling"]["points"] = round(ratio_n, 2)
        b["scaling"]["n_log_n"] = round(nlogn, 2)
    return {"sizes": rows}


def _print_table(doc: dict) -> None:
    cols = ("points", "registration_ms", "fusion_ms", "patches_ms", "grasps_ms")
    print(" ".join(f"{c:>16s}" for c in cols) + "   targets")
    for r in doc["sizes"]:
        t = TARGETS_MS.get(min(TARGETS_MS, key=lambda k: abs(k - r["points"])))
        near = abs(r["points"] - min(TARGETS_MS, key=lambda k: abs(k - r["points"]))) < 0.2 * \
            r["points"]
        flag = ""
        if near:
            ok = all(r[k] < t for k in ("registration_ms", "patches_ms", "grasps_ms"))
            flag = f"   < {t:g} ms each: {'met' if ok else 'NOT met'}"
        print(" ".join(f"{r[c]:>16}" for c in cols) + flag)
        if "scaling" in r:
            s = r["scaling"]
            print(f"{'x' + str(s['points']):>16s} " + " ".join(
                f"{'x' + str(s[c]):>16s}" for c in cols[1:])
                + f"   (n log n would be x{s['n_log_n']})")
    for k in ("scan", "distributed"):
        if k in doc:
            print(f"{k}: {json.dumps(doc[k])}")
    if "registration" in doc:
        print(f"\n{'registration step':>18} {'points':>7} {'ours ms':>8} {'open3d ms':>9} "
              f"{'ours err mm/deg':>16} {'open3d err mm/deg':>18}  target")
        for r in doc["registration"]:
            t = "" if r["target_ms"] is None else (f"<= {r['target_ms']:g} ms "
                                                   + ("met" if r["meets_target"] else "NOT met"))
            print(f"{r['case']:>18} {r['n_points']:>7} {r['step_ms']:>8.1f} "
                  f"{r['open3d_ms']:>9.1f} {r['step_error_mm']:>8.3f}/{r['step_error_deg']:<7.3f} "
                  f"{r['open3d_error_mm']:>9.3f}/{r['open3d_error_deg']:<8.3f}  {t}")


def _cmd_fleet(args) -> int:
    from services.bench.fleet import bench_fleet

    if args.robots < 1 or any(k < 1 for k in args.workers):
        raise SystemExit(f"nbv bench --fleet: expected --robots >= 1 and --workers >= 1, got "
                         f"{args.robots} and {args.workers}")
    docs = [bench_fleet(args.robots, k, args.runs, args.criterion, out=sys.stderr)
            for k in args.workers]
    if args.json:
        print(json.dumps(docs[0] if len(docs) == 1 else docs, indent=1))
    else:
        for d in docs:
            print(json.dumps(d))
    bad = [d for d in docs if d["scans_lost"] or d["scans_duplicated"] or
           d["equal_in_process"] != d["runs"]]
    return 1 if bad else 0


def _cmd_bench(args) -> int:
    if args.fleet:
        return _cmd_fleet(args)
    sizes = tuple(int(s) for s in args.sizes)
    doc = run_bench(sizes, args.repeats)
    if args.scan:
        from services.bench.scan import bench_scan

        doc["scan"] = bench_scan()
    if args.distributed:
        from services.bench.distributed import bench_distributed

        doc["distributed"] = bench_distributed()
    if args.registration:
        from services.bench.fusion import bench_step_vs_open3d

        doc["registration"] = bench_step_vs_open3d(repeats=args.repeats,
                                                   thinning=args.bunny_thinning)
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        _print_table(doc)
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("bench", help="per-stage timings at about 4k, 40k and 200k points")
    p.add_argument("--sizes", nargs="+", default=["4000", "40000", "200000"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scan", action="store_true", help="also time a 4k-point simulated view")
    p.add_argument("--distributed", action="store_true",
                   help="also time the demo run over Zenoh beside the in-process loop")
    p.add_argument("--registration", action="store_true",
                   help="also time the whole registration step (normals, ICP, checks) at 15k "
                        "and 40k points beside open3d's point-to-plane ICP on the same clouds")
    # services.bench.fusion.BUNNY_THINNING, written out: `nbv --help` imports no numpy
    p.add_argument("--bunny-thinning", choices=("grid", "voxel"), default="grid",
                   help="with --registration: how the real bunny scans are thinned to 15k "
                        "points: as the scanner resamples a real scan, in its raster order "
                        "(grid, the default), or open3d's voxel thinning in hash order (voxel, "
                        "the figures before session 9)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    f = p.add_argument_group("fleet (issue 14)")
    f.add_argument("--fleet", action="store_true",
                   help="instead: R robots' scanners and K workers of each pooled service as "
                        "processes on loopback, 2R concurrent searches; runs/min, p50/p95 "
                        "time to grasp, CPU per run, scans lost/duplicated, runs equal to the "
                        "in-process loop (exit 1 unless all equal and none lost/duplicated)")
    f.add_argument("--robots", type=int, default=8, metavar="R", help="robot cells (8)")
    f.add_argument("--workers", type=int, nargs="+", default=[2], metavar="K",
                   help="workers per pooled service; several values: one fleet each (2)")
    f.add_argument("--runs", type=int, default=None, metavar="N",
                   help="concurrent searches (2 R)")
    f.add_argument("--criterion", choices=("report", "executable"), default=None,
                   help="the runs' stop criterion (the planner's default); 'report' also "
                        "turns the grasp workers' executable-grasp search off")
    p.set_defaults(func=_cmd_bench)
