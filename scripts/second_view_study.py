"""What a second view gives, beside what ``antipodal`` predicted for it (issue 11 diagnostics).

After each initial view of a suite condition (scripts/nbv_suite.py), the ``antipodal``
strategy's terms for every candidate cell (one-view and two-view chance of completing a
predicted pair, information gain, predicted overlap, the planner's feasibility mask) are
recorded beside what taking that cell actually gives: registered or not (and the rule),
the executable criterion met or not. Usage (from the repository root)::

    .venv/bin/python scripts/second_view_study.py --condition x35 --json F.json \\
        [--objects block stone ...]
    .venv/bin/python scripts/second_view_study.py --summary F.json [F2.json ...]

    .venv/bin/python scripts/second_view_study.py --replay F.json [F2.json ...] \\
        [--antipodal-set NAME=VALUE ...]

The replay runs ``antipodal`` again (as this process builds it: ``--antipodal-set`` as in
``nbv_suite.py``) on each recorded first view and looks its choice up in the rows. A scan
that does not register leaves the model as it was, so the rows also answer the choices that
follow a refusal: it follows them to the first second view that registers (session 12). It
prints per object how often the first choice registers and completes the grasp, the refusals
before a registered second view, how often that view completes, and how often some candidate
does (the two-view oracle). Seconds to a minute per variant where a suite takes half an
hour; the second view only, so what it favours must still be measured with ``nbv_suite.py``.

The summary prints, for the tuning objects (block, stone, foam brick) and the held-out ones
apart: the share of candidates that register and that complete the grasp by elevation, how
well each term ranks the candidates (ROC AUC for "registers" and "completes"), and how often
the candidate the strategy chose, or the best by each single term, completes the grasp. It is
a study of the first decision only (the oracle needs 2 views in most cells, so that decision
decides most of a strategy's mean views).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import nbv_suite  # noqa: E402

TERMS = ("score", "one", "two", "ig", "overlap", "reg_share", "reg_weakest", "reg_front")


def registrability(strategy, D, front=None) -> dict:
    """Per candidate direction, what the occupancy grid predicts about registering a scan
    from it: ``reg_occ`` / ``reg_unknown``, the occupied / unknown hull elements it would see
    facing it (:meth:`AntipodalStrategy.facing_hull`, as ``register()`` keeps model points),
    ``reg_share`` the occupied share (:meth:`AntipodalStrategy.registrable`, the factor
    ``antipodal`` scales its grasp terms by), and ``reg_weakest`` the smallest eigenvalue
    ratio of the point-to-plane information matrix of those occupied elements (rotations
    scaled by their RMS radius, as :mod:`services.fusion.degeneracy` does): near 0 when the
    overlap leaves a direction free. ``front``: ``strategy.grid.front_images(D)``, if the
    caller has them."""
    from services.fusion.degeneracy import information_matrix

    front = strategy.grid.front_images(D) if front is None else front
    pos, n, occ, seen = strategy.facing_hull(D, front)
    n_occ = seen[occ].sum(axis=0)
    n_unk = seen[~occ].sum(axis=0)
    weakest = np.zeros(len(D))
    for m in range(len(D)):
        sel = occ & seen[:, m]
        if sel.sum() < 6:
            continue
        p, q = pos[sel], n[sel]
        c = p.mean(axis=0)
        r = max(float(np.sqrt(((p - c) ** 2).sum(axis=1).mean())), 1e-9)
        w = np.linalg.eigvalsh(information_matrix(p, q, c, r))
        weakest[m] = w[0] / w[-1] if w[-1] > 0 else 0.0
    return {"reg_occ": n_occ, "reg_unknown": n_unk,
            "reg_share": n_occ / np.maximum(n_occ + n_unk, 1), "reg_weakest": weakest,
            "reg_front": strategy.grid.front_share(D)}


def _first_decision(scanner, r0: int, loop, perc):
    """``antipodal`` after the first view ``r0`` (a row of ``scanner.view_sphere``), as the
    loop takes it: ``(planner, perception step, its GraspSet, the chosen row or None)``."""
    from services.perception.pipeline import perceive_messages
    from services.planner.planner import Planner, ScanOutcome, make_strategy

    scan0 = scanner.capture(int(scanner.view_sphere.ids[r0]), run_id="study")
    step, patches, grasps = perceive_messages(None, scan0, perc, "study")
    planner = Planner(scanner.view_sphere, make_strategy("antipodal", loop), loop,
                      run_id="study")
    chosen = planner.step(ScanOutcome(r0, step.report, patches, grasps,
                                      cloud=step.state)).decision.next_row
    return planner, step, grasps, chosen


def study(cname: str, objects: list[str], initial: str = "all", scanner_seed: int = 0
          ) -> list[dict]:
    """The rows of every (object, initial view) of condition ``cname``; ``initial`` as
    ``nbv evaluate --initial`` (``all``: the 8 initial azimuths at elevation 45);
    ``scanner_seed`` the scanner's noise and pose errors (``nbv_suite.py --scanner-seed``)."""
    from services.grasp.stage import grasp_set_message
    from services.perception.pipeline import perceive
    from services.planner.loop import initial_rows
    from services.planner.planner import best_so_far, meets_criterion

    cond = nbv_suite.SUITE[cname]
    available = nbv_suite.objects()
    rows = []
    for o in objects:
        scanner = nbv_suite.make_scanner(available[o], cond, scanner_seed)
        loop, perc = nbv_suite.params(cond, nbv_suite.criterion_of(cname))
        sphere = scanner.view_sphere
        D = sphere.directions
        for r0 in initial_rows(sphere, initial, loop.initial_elevation_deg):
            planner, first, gs0, chosen = _first_decision(scanner, r0, loop, perc)
            if chosen is None:  # the first view already ends the run
                continue
            strategy = planner.strategy
            feasible = planner._feasible()
            score, one, two, ig = strategy._scores(D, strategy._travel(sphere),
                                                   strategy.pairs())
            front = strategy.grid.front_images(D)
            overlap = strategy.overlap(D, front)
            reg = registrability(strategy, D, front)
            best0 = best_so_far(None, gs0, loop.earlier_grasps, loop.measure,
                                loop.weight_safety)
            for r in range(len(sphere)):
                if r == r0:
                    continue
                res = perceive(first.state, scanner.capture(int(sphere.ids[r]), run_id="study"),
                               perc)
                success = False
                if res.report.accepted:
                    gs = grasp_set_message("study", 2, res.state.points.shape[0],
                                           res.patches.centres.shape[0], res.evaluation,
                                           perc.top_k)
                    b = best_so_far(best0, gs, loop.earlier_grasps, loop.measure,
                                    loop.weight_safety)
                    success = bool(meets_criterion(b, gs, loop))
                rows.append(dict(
                    condition=cname, object=o, scanner_seed=int(scanner_seed),
                    initial=int(sphere.ids[r0]),
                    cand=int(sphere.ids[r]), chosen=bool(r == chosen),
                    feasible=None if feasible is None else bool(feasible[r]),
                    dir=D[r].tolist(), dir0=D[r0].tolist(), score=float(score[r]),
                    one=float(one[r]), two=float(two[r]), ig=float(ig[r]),
                    overlap=float(overlap[r]), **{k: float(v[r]) for k, v in reg.items()},
                    accepted=bool(res.report.accepted),
                    rule=res.report.rule, success=success))
            print(f"{cname} {o} from {sphere.ids[r0]}: chose {sphere.ids[chosen]}, completing "
                  f"{[x['cand'] for x in rows[-(len(sphere) - 1):] if x['success']]}",
                  flush=True)
    return rows


def _auc(x, y) -> float:
    from scipy.stats import rankdata

    x, y = np.asarray(x, float), np.asarray(y, bool)
    if y.all() or not y.any():
        return float("nan")
    r = rankdata(x)
    n1, n0 = int(y.sum()), int((~y).sum())
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def summary(rows: list[dict], gate: tuple[str, float] | None = None,
            scale: tuple[str, float] | None = None) -> None:
    """Print the tables of the module docstring; ``gate = (term, tau)``: also how often the
    best-scored candidate among those with ``term >= tau`` (all, if none) completes the grasp,
    per object; ``scale = (term, tau)``: the same for the best by ``score * min(1, term /
    tau)`` (``antipodal``'s opt-in ``registrable_share`` is ``scale = ("reg_share", 1/30)``
    applied before the travel term; the travel term is at most 0.02 here). Both re-score the
    recorded rows; neither is a run of the loop."""
    rows = [r for r in rows if r["feasible"] is not False]  # what the strategy chooses among
    for cls in ("tuning", "held out"):
        R = [r for r in rows if (r["object"] in nbv_suite.TUNING) == (cls == "tuning")]
        if not R:
            continue
        groups = collections.defaultdict(list)
        for r in R:
            groups[(r["condition"], r["object"], r["initial"])].append(r)
        print(f"## {cls}: {len(groups)} first decisions, {len(R)} feasible candidates")
        el = np.degrees(np.arcsin(np.clip([r["dir"][2] for r in R], -1, 1)))
        for lo, hi, name in ((-1, 5, "elevation < 5 deg"), (5, 80, "5-80 deg"),
                             (80, 91, ">= 80 deg")):
            m = (el >= lo) & (el < hi)
            if m.any():
                acc = np.mean([R[i]["accepted"] for i in np.flatnonzero(m)])
                suc = np.mean([R[i]["success"] for i in np.flatnonzero(m)])
                print(f"  {name}: {int(m.sum())} candidates, register {acc:.2f}, "
                      f"complete the grasp {suc:.2f}")
        # rows of earlier studies lack the later terms (reg_front: session 7)
        terms = [t for t in TERMS if all(t in r for r in R)]
        for label in ("accepted", "success"):
            y = [r[label] for r in R]
            aucs = ", ".join(f"{t} {_auc([r[t] for r in R], y):.2f}" for t in terms)
            print(f"  AUC for {'registering' if label == 'accepted' else 'completing'}: {aucs}")
        chosen = [r["success"] for v in groups.values() for r in v if r["chosen"]]
        print(f"  the strategy's choice completes the grasp in {np.mean(chosen):.2f}")
        for t in terms:
            hit = np.mean([max(v, key=lambda r: r[t])["success"] for v in groups.values()])
            print(f"  the best by {t} alone completes it in {hit:.2f}")
        for kind, spec in (("gated", gate), ("scaled", scale)):
            if spec is None:
                continue
            term, tau = spec
            per = collections.defaultdict(list)
            for (_, o, _), v in groups.items():
                per[(o, "chosen")].append(max((r for r in v if r["chosen"]),
                                              key=lambda r: r["score"])["success"])
                if kind == "gated":
                    best = max([r for r in v if r[term] >= tau] or v, key=lambda r: r["score"])
                else:
                    best = max(v, key=lambda r: r["score"] * min(1.0, r[term] / tau))
                per[(o, kind)].append(best["success"])
            how = (f"the best-scored with {term} >= {tau:g}" if kind == "gated"
                   else f"the best by score x min(1, {term} / {tau:g})")
            for o in sorted({o for o, _ in per}):
                print(f"  {o}: the choice completes {sum(per[(o, 'chosen')])} of "
                      f"{len(per[(o, 'chosen')])}, {how} {sum(per[(o, kind)])}")


#: The replay follows at most this many refusals from one first view.
MAX_REFUSALS = 6


def replay(rows: list[dict]) -> dict:
    """``antipodal``'s second-view decisions replayed on the first views of ``rows`` (the
    module docstring): per object, counts of ``first_views``, ``chosen_registers``,
    ``chosen_completes``, ``refusals``, ``completes_at_registered`` (the first second view
    that registered completes the grasp), ``some_view_completes``, and
    ``best_registered_completes``: the recorded best-scored candidate among those that
    registered completes it (what a perfect prediction of registration would take, scored
    as the study recorded)."""
    from common import messages as m
    from services.planner.planner import ScanOutcome

    groups = collections.defaultdict(dict)
    for r in rows:
        groups[(r["condition"], r["object"], r.get("scanner_seed", 0), r["initial"])][
            r["cand"]] = r
    available = nbv_suite.objects()
    per: dict = {}
    for (cname, o, seed, initial), by_id in sorted(groups.items()):
        cond = nbv_suite.SUITE[cname]
        loop, perc = nbv_suite.params(cond, nbv_suite.criterion_of(cname))
        scanner = nbv_suite.make_scanner(available[o], cond, seed)
        sphere = scanner.view_sphere
        planner, _, _, row = _first_decision(scanner, sphere.index_of(int(initial)), loop,
                                             perc)
        c = per.setdefault(o, dict.fromkeys(("first_views", "chosen_registers",
                                             "chosen_completes", "refusals",
                                             "completes_at_registered",
                                             "some_view_completes",
                                             "best_registered_completes"), 0))
        c["first_views"] += 1
        c["some_view_completes"] += any(x["success"] for x in by_id.values())
        registered = [x for x in by_id.values() if x["accepted"]]
        if registered:
            c["best_registered_completes"] += max(registered, key=lambda x: x["score"])[
                "success"]
        label = None if row is None else by_id[int(sphere.ids[row])]
        if label is not None:
            c["chosen_registers"] += label["accepted"]
            c["chosen_completes"] += label["success"]
        refused = 0
        while label is not None and not label["accepted"] and refused < MAX_REFUSALS:
            refused += 1
            report = m.RegistrationReport(
                view_id=label["cand"], accepted=False, rule=label["rule"],
                reason=f"{label['rule']} (recorded by second_view_study)", n_points=0,
                correspondences=0, mean_error_mm=None, fitness=0.0,
                T_world_sensor=np.eye(4))
            row = planner.step(ScanOutcome(row, report, None, None)).decision.next_row
            label = None if row is None else by_id[int(sphere.ids[row])]
        c["refusals"] += refused
        if label is not None and label["accepted"]:
            c["completes_at_registered"] += label["success"]
    return per


def replay_table(per: dict) -> str:
    lines = ["| object | first views | first choice registers | first choice completes | "
             "refusals before a registered view | that view completes | some view completes | "
             "the best-scored registered view completes |",
             "|---|---|---|---|---|---|---|---|"]
    for o, c in sorted(per.items()):
        n = max(c["first_views"], 1)
        lines.append(f"| {o}{'' if o in nbv_suite.TUNING else ' (held out)'} | "
                     f"{c['first_views']} | {c['chosen_registers'] / n:.2f} | "
                     f"{c['chosen_completes'] / n:.2f} | {c['refusals'] / n:.2f} | "
                     f"{c['completes_at_registered'] / n:.2f} | "
                     f"{c['some_view_completes'] / n:.2f} | "
                     f"{c['best_registered_completes'] / n:.2f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--condition", choices=tuple(nbv_suite.SUITE), default="x35")
    ap.add_argument("--objects", nargs="*",
                    default=["block", "stone", "YcbFoamBrick", "YcbGelatinBox",
                             "YcbPottedMeatCan", "YcbTomatoSoupCan"])
    ap.add_argument("--scanner-seed", type=int, default=0,
                    help="seed of the scanner's noise and pose errors (the suite: 0)")
    ap.add_argument("--json", metavar="FILE", help="write the per-candidate rows here")
    ap.add_argument("--summary", nargs="*", metavar="FILE",
                    help="only summarise these files (rows of earlier runs)")
    ap.add_argument("--replay", nargs="+", metavar="FILE",
                    help="replay antipodal's second-view decisions on these files' first "
                         "views (see replay())")
    ap.add_argument("--antipodal-set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="with --replay: AntipodalParams fields, as nbv_suite.py's")
    ap.add_argument("--gate", metavar="TERM=TAU",
                    help="also re-score with a gate, e.g. reg_share=0.014 (see summary())")
    ap.add_argument("--scale", metavar="TERM=TAU",
                    help="also re-score by score x min(1, TERM / TAU), e.g. "
                         "reg_share=0.0333 (see summary())")
    a = ap.parse_args()
    specs = {}
    for flag in ("gate", "scale"):
        text = getattr(a, flag)
        if text:
            term, _, tau = text.partition("=")
            try:
                value = float(tau)
            except ValueError:
                value = None
            if term not in TERMS or value is None or not value > 0:
                ap.error(f"--{flag}: expected TERM=TAU with TERM one of {TERMS} and TAU > 0, "
                         f"got {text!r}")
            specs[flag] = (term, value)
    if a.antipodal_set and not a.replay:
        ap.error("--antipodal-set: expected with --replay, got it without")
    if a.replay:
        if a.antipodal_set:
            nbv_suite.set_antipodal(ap, a.antipodal_set)
            print(f"antipodal with {nbv_suite.ANTIPODAL_SET}")
        rows = []
        for f in a.replay:
            try:
                rows += json.loads(Path(f).read_text())
            except (OSError, ValueError) as err:
                ap.error(f"--replay: expected a JSON file of rows written by --json, got "
                         f"{f!r} ({type(err).__name__}: {err})")
        print(replay_table(replay(rows)))
        return 0
    if a.summary:
        summary([r for f in a.summary for r in json.loads(Path(f).read_text())],
                specs.get("gate"), specs.get("scale"))
        return 0
    missing = [o for o in a.objects if o not in nbv_suite.objects()]
    if missing:
        ap.error(f"--objects: expected names from {sorted(nbv_suite.objects())}, got {missing}")
    rows = study(a.condition, a.objects, scanner_seed=a.scanner_seed)
    if a.json:
        Path(a.json).write_text(json.dumps(rows))
    summary(rows, specs.get("gate"), specs.get("scale"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
