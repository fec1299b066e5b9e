"""Regenerate docs/results.md: the report's Appendix C beside ours, for every object and strategy.

Usage (from the repository root, after ``bash scripts/setup.sh``)::

    .venv/bin/python scripts/make_results.py [--quick] [--objects block stone ...]
                                               [--registration lenient|strict]

Writes ``docs/results.md``, its plots under ``docs/img/`` and the raw JSON under ``runs/results/``
(not committed). ``--quick`` runs only the built-in objects.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.data import data_dir  # noqa: E402
from common.params import (  # noqa: E402
    REGISTRATION_RULES,
    LoopParams,
    PerceptionParams,
    VoteParams,
)
from services.commands.evaluate import evaluate  # noqa: E402

#: The report's Appendix C (Tables C.1, C.2): total views per initial azimuth.
REPORT_C = {
    "block": {"views": [2, 2, 3, 2, 2, 2, 2, 11],
              "final": [0.91397, 0.91764, 0.93783, 0.84368, 0.91747, 0.95023, 0.94127, 0.92004]},
    "stone": {"views": [3, 5, 6, 5, 3, 12, 3, 5],
              "final": [0.79824, 0.83714, 0.79376, 0.82575, 0.80140, 0.85057, 0.79577, 0.84321]},
}

CONDITIONS = {
    "report": dict(sphere="report17", threshold=0.75, mu=None, pose_mm=0.0, pose_deg=0.0,
                   min_el=None, max_el=None,
                   text="report conditions: 17 cells, Q >= 0.75, default mu, "
                        "exact nominal poses (ICP still runs)"),
    "icp": dict(sphere="report17", threshold=0.75, mu=None, pose_mm=2.0, pose_deg=1.0,
                min_el=None, max_el=None,
                text="real ICP in the loop: pose error 2 mm / 1 deg per axis, n/30 gate active"),
    "hard": dict(sphere="geodesic2", threshold=0.9, mu=0.3, pose_mm=2.0, pose_deg=1.0,
                 min_el=10.0, max_el=70.0, oracle_budget=600,
                 text="hard: geodesic sphere (cells at elevation 10-70 deg), Q >= 0.9, "
                      "mu = 0.3, ICP with pose error"),
    "mu1": dict(sphere="report17", threshold=0.9, mu=1.0, pose_mm=2.0, pose_deg=1.0,
                min_el=None, max_el=None,
                text="mu = 1.0, Q >= 0.9, 17 cells, ICP with pose error"),
}


def _q(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def objects(quick: bool) -> dict[str, str]:
    objs = {"block": "block", "stone": "stone"}
    if quick:
        return objs
    d = data_dir()
    if (d / "stanford-bunny-scans").is_dir():
        objs["bunny-scans"] = str(d / "stanford-bunny-scans")
    for name in ("YcbFoamBrick", "YcbGelatinBox", "YcbPottedMeatCan", "YcbTomatoSoupCan"):
        p = d / "ycb-meshes" / name / "textured_simple_reoriented.obj"
        if p.exists():
            objs[name] = str(p)
    return objs


def make_scanner(src: str, cond: dict, seed: int):
    from services.commands.scan import scanner_from_args

    return scanner_from_args(argparse.Namespace(
        object=src, sphere=cond["sphere"], min_elevation=cond["min_el"],
        max_elevation=cond["max_el"], pose_error_mm=cond["pose_mm"],
        pose_error_deg=cond["pose_deg"], seed=seed, up="y" if "bunny" in src else "z"))


def params(cond: dict, rule: str = "lenient"):
    """``(LoopParams, PerceptionParams)`` of a condition; ``rule`` the registration of every
    run (``--registration``): ``lenient``, the report's own (ICP with its overlap gate, no
    acceptance evidence; the project's default before session 10), or ``strict``, the
    project's default since (docs/registration.md)."""
    import dataclasses

    from common.params import GraspParams

    gp = GraspParams()
    ch = {}
    if cond["mu"] is not None:
        ch["mu"] = cond["mu"]
    # The report's loop (its criterion, Q, and its registration: ICP with the overlap gate,
    # the lenient rule, unless --registration says otherwise): these tables reproduce and
    # extend the report.
    loop = LoopParams(criterion="report", quality_threshold=cond["threshold"], max_views=12,
                      vote=VoteParams())
    return loop, PerceptionParams(grasps=dataclasses.replace(gp, **ch), executable_search=False,
                                  registration=REGISTRATION_RULES[rule])


def run_all(quick: bool, only: list[str] | None, random_seeds: int, oracle_depth: int,
            rule: str = "lenient") -> dict:
    out: dict = {}
    for cname, cond in CONDITIONS.items():
        for oname, src in objects(quick).items():
            if only and oname not in only:
                continue
            loop, perc = params(cond, rule)
            for strategy in ("seed", "random", "oracle"):
                t0 = time.perf_counter()
                if strategy == "random":
                    docs = [evaluate(make_scanner(src, cond, 0), "random", "all", loop, perc,
                                     seed=s) for s in range(random_seeds)]
                    runs = [r for d in docs for r in d["runs"]]
                    from services.commands.evaluate import summarise

                    doc = {"object": oname, "strategy": "random", "runs": runs,
                           "summary": summarise(runs, loop.max_views), "seeds": random_seeds}
                else:
                    doc = evaluate(make_scanner(src, cond, 0), strategy, "all", loop, perc,
                                   oracle_depth=oracle_depth,
                                   oracle_budget=cond.get("oracle_budget", 1500))
                doc["elapsed_s"] = round(time.perf_counter() - t0, 2)
                out.setdefault(cname, {}).setdefault(oname, {})[strategy] = doc
                s = doc["summary"]
                print(f"[{cname}] {oname:18s} {strategy:7s} success {s['success_rate']:.2f} "
                      f"w2 {s['within_2']:.2f} w3 {s['within_3']:.2f} "
                      f"mean views {s['mean_views']:.2f} ({doc['elapsed_s']} s)", flush=True)
    return out


def plot_distribution(results: dict, cname: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs = list(results[cname])
    fig, axes = plt.subplots(1, len(objs), figsize=(3.2 * len(objs), 3), squeeze=False)
    for ax, o in zip(axes[0], objs, strict=True):
        for k, strategy in enumerate(("oracle", "seed", "random")):
            runs = results[cname][o][strategy]["runs"]
            n = np.array([r["n_views"] if r["success"] else 13 for r in runs], dtype=int)
            counts = np.bincount(np.clip(n, 1, 13), minlength=14)[1:] / max(len(runs), 1)
            ax.bar(np.arange(1, 14) + (k - 1) * 0.27, counts, width=0.27, label=strategy)
        ax.set_title(o, fontsize=9)
        ax.set_xlabel("views to a good grasp (13 = none)")
        ax.set_xticks([1, 2, 3, 4, 6, 8, 10, 13])
    axes[0][0].set_ylabel("fraction of runs")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(CONDITIONS[cname]["text"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def pairs_section(img: Path, rule: str = "lenient") -> list[str]:
    """Appendices A and B: every pair of views on the block and the stone, beside the report."""
    sys.path.insert(0, str(ROOT / "scripts"))
    from report_tables import read_table

    from services.planner.pairs import pair_tables, plot_pairs

    out = ["## Every pair of views (the report's Appendices A and B)", "",
           f"`nbv pairs --object block --registration {rule} --plot "
           "docs/img/pairs_block.png`: row = first view (the "
           "model), column = second view registered onto it, views numbered as in Table A.1. "
           "Report conditions (17 cells, mu and threshold defaults), with the scanner's pose "
           "error (2 mm / 1 deg per axis).", "",
           "| object | registered pairs (ours / report) | mean registration error mm (ours / "
           "report) | pairs with a force-closure grasp | pairs with max Q >= 0.75 | report's "
           "Q >= 0.75 pairs we also reach |", "|---|---|---|---|---|---|"]
    for o in ("block", "stone"):
        doc = pair_tables(make_scanner(o, CONDITIONS["icp"], 0), params(CONDITIONS["icp"], rule)[1])
        plot_pairs(doc, str(img / f"pairs_{o}.png"))
        t = {k: np.array([[np.nan if x is None else float(x) for x in r] for r in v])
             for k, v in doc["tables"].items()}
        rep_err, rep_q = read_table(o, "mean_error_mm"), read_table(o, "max_quality")
        ours_reg = int(np.isfinite(t["fused_points"]).sum())
        ours_fc = int((np.nan_to_num(t["force_closure"]) > 0).sum())
        ours_good = np.nan_to_num(t["max_quality"]) >= 0.75
        if rep_err is None:
            out.append(f"| {o} | {ours_reg} / ? | {np.nanmean(t['mean_error_mm']):.3f} / ? | "
                       f"{ours_fc} | {int(ours_good.sum())} | ? |")
            continue
        rep_good = np.nan_to_num(rep_q) >= 0.75
        both = int((rep_good & ours_good).sum())
        out.append(f"| {o} | {ours_reg} / {int(np.isfinite(rep_err).sum())} | "
                   f"{np.nanmean(t['mean_error_mm']):.3f} / {np.nanmean(rep_err):.3f} | "
                   f"{ours_fc} / {int(np.isfinite(rep_q).sum())} | {int(ours_good.sum())} / "
                   f"{int(rep_good.sum())} | {both} of {int(rep_good.sum())} |")
    out += ["", "![block pairs](img/pairs_block.png)", "", "![stone pairs](img/pairs_stone.png)",
            "", "Our registration refuses pairs that share no surface the second sensor can see "
                "(the report registered some horizon pairs its real, imperfectly cleaned scans "
                "let it); where both register, errors are of the same order (about half the "
                "sampling spacing).", ""]
    return out


DISCUSSION = """## What the numbers say

Measured on 2026-12-15 (random's figures with 5 seeds on 2026-12-16) with the code of this
commit; the tables above are regenerated, this paragraph is not, so re-read it against them
after a change.

* **Counting.** Every scan the robot takes counts as a view, registered or not (the report
  counted only registered views: its 0/45 -> 180/45 sequences hide a rejected 180/0 scan).
  Failed runs count as the whole budget (12) for every strategy. The planner predicts each
  cell's overlap with the model before choosing it (points of patches facing the cell), so
  most unregistrable views cost no scan; those that still fail are re-voted, as in the report.
* **The report's conditions.** On the block and the YCB boxes, two roughly opposed views
  give a good grasp: the seed strategy needs exactly the oracle's 2 views from every initial
  view (the report: 6 of 8 block runs within 2); random needs 2.7-3.0 on average. Here the
  choice of the first next view is all that matters.
* **Where the seed strategy loses to random** (bunny scans, potted meat can; by 0.03-0.3
  views): the vote asks for the view most opposite the patches, which is the view sharing
  least with the model. When the overlap prediction lets such a view through and ICP then
  rejects it (n/30 or facing check), the scan is wasted; random picks are more often
  neighbours that register, and on these objects (many opposable patches, a 0.75 threshold)
  a neighbouring view often completes a grasp. Raising the prediction's minimum overlap
  from 30 to 400 patch points removed most of these rejections on the can and the bunny
  (mean views 2.5 -> 2.0 and 2.4 -> 2.1) but made the stone worse at 100-200 points
  (3.1 -> 3.8-4.6): we kept 30 rather than tune on the evaluation objects.
* **Real ICP in the loop** costs the stone a view on average (seed 2.25 -> 3.1): its
  graspable sides are seen from the horizon, whose views share little with the 45-degree
  initial view (the report's own finding, its section 7.1).
* **Harder conditions.** At Q >= 0.9 with mu = 1.0 the stone separates the strategies:
  oracle 3.1, seed 7.5 (62% success), random 10.2 (42%). The seed strategy keeps voting for
  horizon cells around the stone, where each new view adds little; the report saw the same
  (5 views typical for its stone). At mu = 0.3 on the geodesic sphere (elevation 10-70 deg)
  almost nothing reaches Q >= 0.9 on the stone, for any strategy (oracle 2 of 8 within its
  search cap): the strategies do not differ because the grasp does not exist in the views.
  With the elevation limit the bunny scan set keeps only 2 scans (top2, top3): nothing to plan.
* **Oracle bounds.** Exhaustive over ordered view sequences up to 4 views with a node budget
  (1500; 600 on the geodesic sphere, where the oracle is restricted to the cells nearest the
  report's 17 directions); where it found nothing within them, its runs count as failures.
"""


def write_markdown(results: dict, path: Path, pairs: list[str] | None = None,
                   rule: str = "lenient") -> None:
    used = ("the report's registration (`--registration lenient`, the default here: ICP "
            "with the overlap gate; the project's own default is the strict rule, "
            "docs/registration.md)" if rule == "lenient"
            else "the strict registration (`--registration strict`)")
    lines = ["# Results: the report's experiments and ours", "",
             "Regenerate with `.venv/bin/python scripts/make_results.py` (about 15-30 min "
             f"on 2 cores; raw JSON in `runs/results/`). The report's experiments on this page "
             f"use {used}; the suites further down name their own.", ""]
    lines += _report_side_by_side(results)
    lines += pairs or []
    for cname, per_obj in results.items():
        lines += [f"## Conditions `{cname}`: {CONDITIONS[cname]['text']}", "",
                  "| object | strategy | runs | success | within 2 | within 3 | mean views | "
                  "mean final Q |", "|---|---|---|---|---|---|---|---|"]
        for o, per_s in per_obj.items():
            for s in ("oracle", "seed", "random"):
                su = per_s[s]["summary"]
                lines.append(f"| {o} | {s} | {su['runs']} | {su['success_rate']:.0%} | "
                             f"{su['within_2']:.0%} | {su['within_3']:.0%} | "
                             f"{su['mean_views']:.2f} | {_q(su['mean_final_quality'])} |")
        lines += ["", f"![views to grasp, {cname}](img/views_{cname}.png)", ""]
        lines += _ordering_notes(per_obj)
    lines += [DISCUSSION]
    # Sections measured by other commands, each naming its own: the depth camera (issue 15,
    # `nbv evaluate --sensor`), then scripts/nbv_suite.py --markdown (issue 11): the
    # executable suite, the same pooled over scanner seeds (--pool), then the report's
    for name in ("results_depth.md", "results_suite.md", "results_suite_pooled.md",
                 "results_suite_report.md"):
        suite = ROOT / "docs" / name
        if suite.exists():
            lines += [suite.read_text()]
    path.write_text("\n".join(lines) + "\n")


def _report_side_by_side(results: dict) -> list[str]:
    out = ["## The report's Appendix C beside ours (seed strategy, 8 initial azimuths at "
           "elevation 45)", ""]
    for cname in ("report", "icp"):
        if cname not in results:
            continue
        for o in ("block", "stone"):
            if o not in results[cname]:
                continue
            runs = results[cname][o]["seed"]["runs"]
            out += [f"### {o}, conditions `{cname}`", "",
                    "| initial azimuth | report views | our views | report final Q | "
                    "our final Q | our views in order |", "|---|---|---|---|---|---|"]
            for k, r in enumerate(runs):
                seq = " -> ".join(f"{v['azimuth_deg']:.0f}/{v['elevation_deg']:.0f}"
                                  + ("" if v["accepted"] else "(rejected)") for v in r["views"])
                ours = r["n_views"] if r["success"] else f"no grasp ({r['n_views']})"
                out.append(f"| {r['initial']['azimuth_deg']:.0f} | {REPORT_C[o]['views'][k]} | "
                           f"{ours} | {REPORT_C[o]['final'][k]:.3f} | {_q(r['final_quality'])} "
                           f"| {seq} |")
            rep_w2 = sum(v <= 2 for v in REPORT_C[o]["views"]) / 8
            rep_w3 = sum(v <= 3 for v in REPORT_C[o]["views"]) / 8
            su = results[cname][o]["seed"]["summary"]
            out += ["", f"Report: within 2 views {rep_w2:.0%}, within 3 {rep_w3:.0%}, mean "
                        f"{np.mean(REPORT_C[o]['views']):.2f} views. Ours: within 2 "
                        f"{su['within_2']:.0%}, within 3 {su['within_3']:.0%}, mean "
                        f"{su['mean_views']:.2f}.", ""]
    return out


def _ordering_notes(per_obj: dict) -> list[str]:
    notes = []
    for o, per_s in per_obj.items():
        mv = {s: per_s[s]["summary"]["mean_views"] for s in ("oracle", "seed", "random")}
        holds = mv["oracle"] <= mv["seed"] <= mv["random"]
        if not holds:
            notes.append(f"- {o}: oracle <= seed <= random does NOT hold (oracle "
                         f"{mv['oracle']:.2f}, seed {mv['seed']:.2f}, random {mv['random']:.2f}).")
        else:
            notes.append(f"- {o}: oracle {mv['oracle']:.2f} <= seed {mv['seed']:.2f} <= random "
                         f"{mv['random']:.2f} mean views.")
    return ["Measured ordering of mean views:", ""] + notes + [""]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--objects", nargs="*")
    ap.add_argument("--random-seeds", type=int, default=5)
    ap.add_argument("--oracle-depth", type=int, default=4)
    ap.add_argument("--from-json", metavar="FILE",
                    help="rebuild the doc from a saved runs/results/results.json")
    ap.add_argument("--registration", choices=("lenient", "strict"), default="lenient",
                    help="the registration rule of every run: the report's (lenient, the "
                         "default here) or the project's default (strict)")
    a = ap.parse_args()
    raw = ROOT / "runs" / "results"
    raw.mkdir(parents=True, exist_ok=True)
    if a.from_json:
        results = json.loads(Path(a.from_json).read_text())
    else:
        results = run_all(a.quick, a.objects, a.random_seeds, a.oracle_depth, a.registration)
        (raw / "results.json").write_text(json.dumps(results, indent=1))
    img = ROOT / "docs" / "img"
    img.mkdir(parents=True, exist_ok=True)
    for cname in results:
        plot_distribution(results, cname, img / f"views_{cname}.png")
    write_markdown(results, ROOT / "docs" / "results.md", pairs_section(img, a.registration),
                   a.registration)
    print("wrote docs/results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
