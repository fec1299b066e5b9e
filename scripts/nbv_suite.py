"""The benchmark suite where views matter: oracle / antipodal / ig / seed / random per object.

Usage (from the repository root, after ``bash scripts/setup.sh``)::

    nice -n 19 .venv/bin/python scripts/nbv_suite.py --json FILE [--objects block stone ...]
        [--criterion executable|report] [--conditions x35 x80 ...]
        [--strategies oracle antipodal ig seed random] [--random-seeds 3] [--from-json]

Two suites, one per stop criterion (``--criterion``): ``executable`` (the loop's default
since issue 10: an executable grasp whose ``q_gravity`` reaches the floor and that holds
``LoopParams.weight_safety`` times the estimated weight; conditions ``EXECUTABLE_SUITE``,
docs/results_suite.md) and ``report`` (the report's Q; conditions ``REPORT_SUITE``, as
docs/results_suite_report.md was measured).

Results are merged into ``--json FILE`` after every (condition, object, strategy), so an
interrupted suite resumes where it stopped (entries already there are not rerun unless
``--rerun``). Prints, per condition, object and strategy: success, within 2, within 3,
mean views (a failed run counts as the whole budget, 12), mean travel (degrees of
great-circle arc) and mean planning time per decision (ms; the oracle is a search, not a
per-decision planner: its time is not a decision time and is left out).

Conditions are those in which the oracle succeeds within its budget but two views rarely
do; an (object, condition) where the oracle itself does not always succeed is shown and
dropped from the headline (its targets are not checked). ``TUNING`` lists the only objects
the new strategy was tuned on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.data import data_dir  # noqa: E402

#: Objects the antipodal strategy's parameters were set on; all others are held out.
TUNING = ("block", "stone", "YcbFoamBrick")

#: The report's criterion (Q >= threshold): docs/results_suite_report.md.
REPORT_SUITE = {
    "q09": dict(sphere="report17", threshold=0.9, mu=None, min_el=None, max_el=None,
                text="17 cells, Q >= 0.9, mu 0.5, ICP with pose error 2 mm / 1 deg"),
    "mu1": dict(sphere="report17", threshold=0.9, mu=1.0, min_el=None, max_el=None,
                text="17 cells, Q >= 0.9, mu 1.0, ICP with pose error"),
    "geo": dict(sphere="geodesic2", threshold=0.9, mu=None, min_el=10.0, max_el=70.0,
                oracle_budget=600,
                text="geodesic sphere, cells at elevation 10-70 deg (reachable), Q >= 0.9, "
                     "mu 0.5, ICP with pose error"),
    "hard": dict(sphere="geodesic2", threshold=0.9, mu=0.3, min_el=10.0, max_el=70.0,
                 oracle_budget=600,
                 text="docs/results.md's `hard`: geodesic sphere, elevation 10-70 deg, "
                      "Q >= 0.9, mu 0.3, ICP with pose error"),
}

#: The executable criterion (the loop's default): docs/results_suite.md. ``q_gravity`` is the
#: floor on the grasp's ``q_gravity`` (None: the criterion's calibrated 0.35); the weight rule
#: (3 x the estimated weight at the design mu 0.5) always applies. Chosen by measurement
#: (docs/results_suite_notes.md): the oracle succeeds from every initial view on every object
#: but the bunny scans, and a second view chosen at random completes the grasp in 0-38 % of
#: runs on the tuning objects.
EXECUTABLE_SUITE = {
    "x35": dict(sphere="report17", q_gravity=None, mu=None, min_el=None, max_el=None,
                text="the loop's default: 17 cells, executable, q_gravity >= 0.35 at mu 0.5, "
                     "3 x the estimated weight, ICP with pose error 2 mm / 1 deg"),
    "x80": dict(sphere="report17", q_gravity=0.8, mu=None, min_el=None, max_el=None,
                text="17 cells, executable, q_gravity >= 0.8 at mu 0.5, 3 x the estimated "
                     "weight, ICP with pose error"),
    "xmu3": dict(sphere="report17", q_gravity=None, mu=0.3, min_el=None, max_el=None,
                 text="17 cells, executable, q_gravity >= 0.35 at mu 0.3, 3 x the estimated "
                      "weight (at the design mu 0.5), ICP with pose error"),
    "xgeo": dict(sphere="geodesic2", q_gravity=None, mu=None, min_el=10.0, max_el=70.0,
                 oracle_budget=600,
                 text="geodesic sphere, cells at elevation 10-70 deg (reachable), executable, "
                      "q_gravity >= 0.35 at mu 0.5, 3 x the estimated weight, ICP with pose "
                      "error"),
}

SUITES = {"executable": EXECUTABLE_SUITE, "report": REPORT_SUITE}
#: Every condition by name (the names of the two suites differ).
SUITE = {**REPORT_SUITE, **EXECUTABLE_SUITE}


def criterion_of(cname: str) -> str:
    return "report" if cname in REPORT_SUITE else "executable"


STRATEGIES = ("oracle", "antipodal", "ig", "seed", "random")


def objects() -> dict[str, str]:
    objs = {"block": "block", "stone": "stone"}
    d = data_dir()
    for name in ("YcbFoamBrick", "YcbGelatinBox", "YcbPottedMeatCan", "YcbTomatoSoupCan"):
        p = d / "ycb-meshes" / name / "textured_simple_reoriented.obj"
        if p.exists():
            objs[name] = str(p)
    if (d / "stanford-bunny-scans").is_dir():
        objs["bunny-scans"] = str(d / "stanford-bunny-scans")
    return objs


def make_scanner(src: str, cond: dict, seed: int = 0):
    from services.commands.scan import scanner_from_args

    return scanner_from_args(argparse.Namespace(
        object=src, sphere=cond["sphere"], min_elevation=cond["min_el"],
        max_elevation=cond["max_el"], pose_error_mm=2.0, pose_error_deg=1.0, seed=seed,
        up="y" if "bunny" in src else "z"))


#: ``--registration-set``: RegistrationParams fields every condition's runs get (experiments).
REGISTRATION_SET: dict = {}
#: ``--antipodal-set``'s fields, recorded beside each run like the registration's.
ANTIPODAL_SET: dict = {}
#: ``--executable-set``: ExecutableParams fields every condition's runs get (experiments).
EXECUTABLE_SET: dict = {}


def overrides() -> dict:
    """The experiment flags in force (``{}`` for the suite itself), as a suite entry records
    them under ``"overrides"``."""
    out = {}
    if ANTIPODAL_SET:
        out["antipodal"] = dict(ANTIPODAL_SET)
    if REGISTRATION_SET:
        out["registration"] = dict(REGISTRATION_SET)
    if EXECUTABLE_SET:
        out["executable"] = dict(EXECUTABLE_SET)
    return out

#: Every run's view budget (a failed run counts as this many views).
MAX_VIEWS = 12


def params(cond: dict, criterion: str = "report", registration: str | None = None):
    """``(LoopParams, PerceptionParams)`` of a condition; ``registration``: the acceptance
    rule's name (``common.params.REGISTRATION_RULES``: ``strict`` or ``lenient``, the rule
    before session 10; None: the tree's default ``RegistrationParams``)."""
    import dataclasses

    from common.params import REGISTRATION_RULES, GraspParams, LoopParams, PerceptionParams

    ch = {}
    if cond["mu"] is not None:
        ch["mu"] = cond["mu"]
    # report: Q >= the condition's threshold; executable: q_gravity >= its floor (None: the
    # criterion's default) and the weight rule.
    threshold = cond["threshold"] if criterion == "report" else cond.get("q_gravity")
    perc = PerceptionParams(grasps=dataclasses.replace(GraspParams(), **ch),
                            executable_search=criterion == "executable")
    if registration is not None:
        perc = dataclasses.replace(perc, registration=REGISTRATION_RULES[registration])
    if REGISTRATION_SET:
        perc = dataclasses.replace(perc, registration=dataclasses.replace(
            perc.registration, **REGISTRATION_SET))
    if EXECUTABLE_SET:
        perc = dataclasses.replace(perc, executable=dataclasses.replace(
            perc.executable, **EXECUTABLE_SET))
    return (LoopParams(criterion=criterion, quality_threshold=threshold, max_views=MAX_VIEWS),
            perc)


def run_one(src: str, oname: str, cond: dict, strategy: str, random_seeds: int,
            criterion: str = "report", scanner_seed: int = 0,
            registration: str | None = None) -> dict:
    """One (object, condition, strategy) cell: a run from each initial view (``random``:
    ``random_seeds`` of them each), the scanner's noise and pose errors drawn from
    ``scanner_seed``; ``registration`` as :func:`params`."""
    from common.params import DEFAULTS, registration_rule_name
    from services.commands.evaluate import evaluate, summarise

    loop, perc = params(cond, criterion, registration)
    t0 = time.perf_counter()
    if strategy == "random":
        docs = [evaluate(make_scanner(src, cond, scanner_seed), "random", "all", loop, perc,
                         seed=s, timings=True) for s in range(random_seeds)]
        runs = [r for d in docs for r in d["runs"]]
        doc = {"object": oname, "strategy": "random", "runs": runs,
               "summary": summarise(runs, loop.max_views), "seeds": random_seeds}
    else:
        doc = evaluate(make_scanner(src, cond, scanner_seed), strategy, "all", loop, perc,
                       oracle_budget=cond.get("oracle_budget", 1500), timings=True)
    doc["elapsed_s"] = round(time.perf_counter() - t0, 2)
    doc["scanner_seeds"] = [scanner_seed]
    doc["registration"] = registration or registration_rule_name()
    doc["defaults"] = DEFAULTS
    flags = overrides()
    if flags:
        doc["overrides"] = flags
    return doc


#: The rule of a suite entry written before entries recorded it (session 10): the default of
#: its time (``lenient``) unless it was run with ``--registration strict``.
UNRECORDED_RULE = "unrecorded (before session 10)"
#: The defaults set (``NBV_DEFAULTS``) of an entry written before entries recorded it
#: (session 11); ``antipodal``'s look-ahead weight, for one, differs between the sets.
UNRECORDED_DEFAULTS = "unrecorded (before session 11)"


def pool(files: list[str]) -> dict:
    """The suite files of several scanner seeds as one: per (condition, object, strategy)
    present in every file, the runs of all files together and their summary (a failed run
    counts as the whole budget, as in each file). A file without ``scanner_seeds`` entries
    is scanner seed 0 (the suite before the option)."""
    from services.commands.evaluate import summarise

    docs = [json.loads(Path(f).read_text()) for f in files]
    out: dict = {}
    for cname, per_o in docs[0].items():
        for oname, per_s in per_o.items():
            for strategy in per_s:
                entries = [d.get(cname, {}).get(oname, {}).get(strategy) for d in docs]
                if any(e is None for e in entries):
                    continue
                # what makes runs one experiment: recorded in every entry, or its default
                same = {what: _one_value(entries, f"{cname}/{oname}/{strategy}", what, get)
                        for what, get in _SAME_IN_EVERY_FILE.items()}
                seeds = [s for e in entries for s in e.get("scanner_seeds", [0])]
                if len(set(seeds)) != len(seeds):
                    raise ValueError(f"--pool: {cname}/{oname}/{strategy}: expected each "
                                     f"scanner seed once, got seeds {seeds}")
                runs = [r for e in entries for r in e["runs"]]
                out.setdefault(cname, {}).setdefault(oname, {})[strategy] = {
                    "object": oname, "strategy": strategy, "runs": runs,
                    "summary": summarise(runs, MAX_VIEWS), "scanner_seeds": seeds,
                    "registration": same["registration rule"],
                    "defaults": same["defaults (NBV_DEFAULTS)"],
                    **({"overrides": entries[0]["overrides"]} if "overrides" in entries[0]
                       else {})}
    return out


#: What :func:`pool` requires to be the same in every file, and how an entry gives it.
_SAME_IN_EVERY_FILE = {
    "experiment flags": lambda e: json.dumps(e.get("overrides", {}), sort_keys=True),
    "registration rule": lambda e: e.get("registration", UNRECORDED_RULE),
    "defaults (NBV_DEFAULTS)": lambda e: e.get("defaults", UNRECORDED_DEFAULTS),
}


def _one_value(entries: list, cell: str, what: str, get):
    """The value ``get`` gives every entry; ``ValueError`` naming the values if they differ."""
    values = sorted({get(e) for e in entries})
    if len(values) > 1:
        raise ValueError(f"--pool: {cell}: expected the same {what} in every file, got "
                         f"{values}")
    return values[0]


def line(cname, oname, strategy, s) -> str:
    dm = s.get("mean_decision_ms")
    return (f"| {cname} | {oname}{'' if oname in TUNING else ' (held out)'} | {strategy} | "
            f"{s['runs']} | {s['success_rate']:.0%} | {s['within_2']:.0%} | "
            f"{s['within_3']:.0%} | {s['mean_views']:.2f} | {s['mean_travel_deg']:.0f} | "
            f"{'-' if dm is None or strategy == 'oracle' else f'{dm:.1f}'} |")


HEADER = ("| condition | object | strategy | runs | success | within 2 | within 3 | mean views "
          "| mean travel deg | decision ms |\n|---|---|---|---|---|---|---|---|---|---|")


def _field_values(ap, flag: str, defaults, items: list[str], strings: bool = False) -> dict:
    """``NAME=VALUE`` items as ``{name: value}`` for the numeric fields of the dataclass
    instance ``defaults`` (fractions allowed for floats) and, with ``strings``, its text
    fields; a usage error otherwise, and for values the dataclass itself refuses (checked by
    building it with them, before any run starts)."""
    import dataclasses
    from fractions import Fraction

    values = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(defaults)}
    kw = {}
    for item in items:
        name, _, value = item.partition("=")
        kw[name] = None
        default = values.get(name)
        if isinstance(default, (int, float)):
            kind = type(default)
            try:
                kw[name] = float(Fraction(value)) if kind is float else kind(value)
            except (ValueError, ZeroDivisionError):
                pass
        elif strings and isinstance(default, str):
            try:
                dataclasses.replace(defaults, **{name: value})
                kw[name] = value
            except ValueError as err:
                ap.error(f"{flag}: {item!r}: {err}")
        if kw[name] is None:
            kinds = "NUMBER or TEXT" if strings else "NUMBER"
            ap.error(f"{flag}: expected NAME={kinds} with NAME a field of "
                     f"{type(defaults).__name__}, got {item!r}")
    try:
        dataclasses.replace(defaults, **kw)
    except ValueError as err:
        ap.error(f"{flag}: {err}")
    return kw


def set_antipodal(ap, items: list[str]) -> None:
    """``--antipodal-set``: every ``AntipodalParams`` this process builds gets these fields
    (the strategy is built inside ``evaluate`` from the loop's parameters, so the class is
    wrapped for this process only; nothing is written anywhere)."""
    import functools

    import services.planner.strategies as strategies

    kw = _field_values(ap, "--antipodal-set", strategies.AntipodalParams(), items)
    ANTIPODAL_SET.update(kw)
    strategies.AntipodalParams = functools.partial(strategies.AntipodalParams, **kw)


def set_registration(ap, items: list[str]) -> None:
    """``--registration-set``: these ``RegistrationParams`` fields for every run of this
    process (:data:`REGISTRATION_SET`, read by :func:`params`; on top of ``--registration``).
    """
    from common.params import RegistrationParams

    REGISTRATION_SET.update(_field_values(ap, "--registration-set", RegistrationParams(),
                                          items, strings=True))


def set_executable(ap, items: list[str]) -> None:
    """``--executable-set``: these ``ExecutableParams`` fields for every run of this process
    (:data:`EXECUTABLE_SET`, read by :func:`params`)."""
    from common.params import ExecutableParams

    EXECUTABLE_SET.update(_field_values(ap, "--executable-set", ExecutableParams(), items,
                                        strings=True))


def main() -> int:
    from common.params import registration_rule_name

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", required=True, metavar="FILE")
    ap.add_argument("--criterion", choices=tuple(SUITES), default="executable",
                    help="the suite: what ends a run (executable: the loop's default, "
                         "docs/results_suite.md; report: the report's Q, "
                         "docs/results_suite_report.md)")
    ap.add_argument("--objects", nargs="*")
    ap.add_argument("--conditions", nargs="*", help="default: every condition of the suite")
    ap.add_argument("--strategies", nargs="*", default=list(STRATEGIES))
    ap.add_argument("--random-seeds", type=int, default=3)
    ap.add_argument("--scanner-seed", type=int, default=0,
                    help="seed of the scanner's noise and pose errors (the suite: 0)")
    ap.add_argument("--registration", choices=("strict", "lenient"),
                    default=registration_rule_name(),
                    help="the registration's acceptance (common.params.REGISTRATION_RULES: "
                         "strict, issue 12's; lenient, the rule before session 10, legacy "
                         "normals); default: the parameter tree's, %(default)s "
                         "(NBV_DEFAULTS=session9: lenient)")
    ap.add_argument("--antipodal-set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="experiments: run antipodal with these AntipodalParams fields "
                         "changed (numbers or fractions), e.g. registrable_share=1/30")
    ap.add_argument("--registration-set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="experiments: run every strategy with these RegistrationParams "
                         "fields changed (numbers, fractions or text), e.g. prior_weight=0.01 "
                         "or normals_method=legacy")
    ap.add_argument("--executable-set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="experiments: run every strategy with these ExecutableParams fields "
                         "changed, e.g. rest_depth_m=0.01")
    ap.add_argument("--pool", nargs="*", default=[], metavar="SEED_FILE",
                    help="write to FILE the suite files of several scanner seeds as one "
                         "(their runs together, per cell present in all), then print it")
    ap.add_argument("--rerun", action="store_true", help="rerun entries already in FILE")
    ap.add_argument("--from-json", action="store_true", help="only print the table of FILE")
    ap.add_argument("--merge", nargs="*", default=[], metavar="OTHER",
                    help="first merge the entries of these suite JSON files into FILE")
    ap.add_argument("--markdown", metavar="FILE.md", help="write the tables and target checks")
    ap.add_argument("--plot", metavar="FILE.png", help="mean views per strategy and object")
    a = ap.parse_args()
    suite = SUITES[a.criterion]
    if a.conditions is None:
        a.conditions = list(suite)
    bad = [c for c in a.conditions if c not in suite]
    if bad:
        ap.error(f"--conditions: expected conditions of the {a.criterion} suite "
                 f"({', '.join(suite)}), got {', '.join(bad)}")
    if a.antipodal_set:
        set_antipodal(ap, a.antipodal_set)
    if a.registration_set:
        set_registration(ap, a.registration_set)
    if a.executable_set:
        set_executable(ap, a.executable_set)
    path = Path(a.json)
    if a.pool:
        path.write_text(json.dumps(pool(a.pool), indent=1))
        a.from_json = True
    results = json.loads(path.read_text()) if path.exists() else {}
    for other in a.merge:
        for cname, per_o in json.loads(Path(other).read_text()).items():
            for oname, per_s in per_o.items():
                results.setdefault(cname, {}).setdefault(oname, {}).update(per_s)
    if a.merge:
        path.write_text(json.dumps(results, indent=1))
    objs = objects()
    if not a.from_json:
        for cname in a.conditions:
            cond = SUITE[cname]
            for oname, src in objs.items():
                if a.objects and oname not in a.objects:
                    continue
                if cond["min_el"] is not None and oname == "bunny-scans":
                    continue  # the elevation limit leaves 2 of its 10 scans: nothing to plan
                for strategy in a.strategies:
                    have = results.get(cname, {}).get(oname, {}).get(strategy)
                    if have is not None and not a.rerun:
                        continue
                    doc = run_one(src, oname, cond, strategy, a.random_seeds, a.criterion,
                                  a.scanner_seed, a.registration)
                    results.setdefault(cname, {}).setdefault(oname, {})[strategy] = doc
                    path.write_text(json.dumps(results, indent=1))
                    print(line(cname, oname, strategy, doc["summary"])
                          + f" ({doc['elapsed_s']} s)", flush=True)
    results = {c: per_o for c, per_o in results.items() if c in suite}
    print(HEADER)
    for cname, per_o in results.items():
        for oname, per_s in per_o.items():
            for strategy in STRATEGIES:
                if strategy in per_s:
                    print(line(cname, oname, strategy, per_s[strategy]["summary"]))
    if a.markdown:
        if not a.pool and any(len(e.get("scanner_seeds", [0])) > 1 for per_o in results.values()
                              for per_s in per_o.values() for e in per_s.values()):
            # its own header names the seed files; the single-seed suite's notes are not its
            ap.error(f"--markdown: {a.json} pools several scanner seeds; write its markdown "
                     f"with --pool SEED_FILE ... (the files it was pooled from)")
        head = pooled_head(results, a.pool, a.plot) if a.pool else None
        Path(a.markdown).write_text("\n".join(markdown(results, a.criterion, head)) + "\n")
    if a.plot:
        plot(results, a.plot)
    return 0


def dropped(per_s: dict) -> str | None:
    """Why an (object, condition) is not in the headline: the oracle itself does not succeed
    from every initial view (no strategy can be judged against it there), or, where the
    oracle was not run, no strategy succeeds at all; else None."""
    if "oracle" not in per_s:
        if per_s and all(e["summary"]["success_rate"] == 0 for e in per_s.values()):
            return ("dropped from the headline: no strategy succeeds in any run (the oracle "
                    "was not run)")
        return None
    s = per_s["oracle"]["summary"]
    if s["success_rate"] < 1.0 - 1e-9:
        return (f"dropped from the headline: the oracle succeeds in "
                f"{round(s['success_rate'] * s['runs'])} of {s['runs']} runs")
    return None


def checks(per_s: dict) -> list[tuple[str, bool, str]]:
    """The issue's Done-when checks for the new strategy on one object and condition:
    ``(target, met, figures)``."""
    mv = {s: per_s[s]["summary"]["mean_views"] for s in STRATEGIES if s in per_s}
    if "antipodal" not in mv:
        return []
    new = mv["antipodal"]
    out = []
    if "oracle" in mv:
        out.append(("within 0.25 of oracle", new - mv["oracle"] <= 0.25 + 1e-9,
                    f"{new:.2f} vs {mv['oracle']:.2f}"))
    for s in ("seed", "ig"):
        if s in mv:
            out.append((f"<= {s} + 0.1", new <= mv[s] + 0.1 + 1e-9, f"{new:.2f} vs {mv[s]:.2f}"))
    if "random" in mv:
        out.append((">= 30% below random", new <= 0.7 * mv["random"] + 1e-9,
                    f"{new:.2f} vs 0.7 x {mv['random']:.2f} = {0.7 * mv['random']:.2f}"))
    w3 = per_s["antipodal"]["summary"]["within_3"]
    out.append((">= 95% within 3", w3 >= 0.95 - 1e-9, f"{w3:.0%}"))
    return out


def targets(per_s: dict) -> list[str]:
    """:func:`checks` as text."""
    return [f"{name}: {'met' if ok else 'MISSED'} ({fig})" for name, ok, fig in checks(per_s)]


def tally(results: dict) -> list[str]:
    """How many headline (object, condition) cells meet each target (cells with every
    strategy measured)."""
    n, met, cells = 0, {}, []
    for cname, per_o in results.items():
        for oname, per_s in per_o.items():
            c = checks(per_s)
            if not c or dropped(per_s) or any(s not in per_s for s in STRATEGIES):
                continue
            n += 1
            for name, ok, _ in c:
                met[name] = met.get(name, 0) + ok
            if all(ok for _, ok, _ in c):
                cells.append(f"{cname}/{oname}")
    if not n:
        return []
    out = [f"Headline: {n} (object, condition) cells; each target met in:", ""]
    out += [f"- {name}: {k} of {n}" for name, k in met.items()]
    out += [f"- every target: {len(cells)} of {n}" + (f" ({', '.join(cells)})" if cells else ""),
            ""]
    return out


_CRITERION_TEXT = {
    "executable": """The loop ends on the **executable criterion** (the loop's default since issue
10, `services/planner/planner.py` `meets_criterion`, docs/physics.md): a grasp the default gripper
can execute (approach, open and closed pose clear of the table, the cloud and unknown space)
whose `q_gravity` reaches the condition's floor and that holds 3 times the object's estimated
weight (`q_gravity` at the design mu 0.5 >= 3 W_est / G). Every strategy, the oracle included,
is judged by it. (The report-criterion suite: docs/results_suite_report.md.)""",
    "report": """The loop ends on the **report's criterion** (Q >= the condition's threshold), which
is no longer the loop's default (the executable suite: docs/results_suite.md).""",
}

#: The defaults the suites were measured with (session 10), as their markdown says.
_DEFAULTS_NOTE = """Measured in session 10 with its defaults: the strict registration with the
tensor normals, and `antipodal`'s front share 0.2 (docs/architecture.md, "Defaults that
changed"; the suite of sessions 1-9 repeats with `NBV_DEFAULTS=session9`)."""

#: The defaults the executable suite's page was measured with (session 12's, measured in
#: session 13).
_EXECUTABLE_NOTE = """Measured in session 13 with session 12's defaults, today's
(docs/architecture.md, "Defaults that changed"): the strict registration with the tensor
normals and the pose prior on its degenerate solves, `antipodal`'s front share 0.2 and
look-ahead weight 0.25. Scanner seed 0; `antipodal` over seeds 0-4 and 0-8:
[results_suite_notes.md](results_suite_notes.md), "Session 12" and "Session 13". The page
measured with session 10's defaults (its figures repeat with `NBV_DEFAULTS=session10` and the
commands below) is docs/results_suite.md at commit bf4991a."""

_COMMANDS = {
    "executable": _EXECUTABLE_NOTE + """

Produced by (raw figures outside the repository; the bunny scans, in which no strategy finds
a grasp that holds their estimated weight, were not re-run: session 10's page has them):

```
S="nice -n 10 .venv/bin/python scripts/nbv_suite.py"
H="block stone YcbFoamBrick YcbGelatinBox YcbPottedMeatCan YcbTomatoSoupCan"
$S --json BASE.json --strategies oracle seed ig random --objects $H
$S --json ANTI.json --strategies antipodal --objects $H
$S --json EXE0.json --merge BASE.json ANTI.json \\
   --from-json --markdown docs/results_suite.md --plot docs/img/views_suite.png
```""",
    "report": _DEFAULTS_NOTE + """

Produced by (raw figures: `/work/coord/s10/REP.json`,
outside the repository):

```
S="nice -n 10 .venv/bin/python scripts/nbv_suite.py --criterion report"
$S --json /work/coord/s10/REP.json
$S --json /work/coord/s10/REP.json --from-json --markdown docs/results_suite_report.md \\
   --plot docs/img/views_suite_report.png
```""",
}

_PLOT = {"executable": "img/views_suite.png", "report": "img/views_suite_report.png"}
_NOTES = {"executable": "results_suite_notes.md", "report": "results_suite_report_notes.md"}


def intro(criterion: str) -> str:
    title = ("Next-view strategies where views matter (issue 11)" if criterion == "executable"
             else "Next-view strategies where views matter, the report's criterion (issue 11)")
    return f"""## {title}

Every strategy side by side: `oracle` (exhaustive, the fewest views possible), `antipodal`
(new: antipodal coverage two views ahead, `services/planner/strategies.py`), `ig`
(volumetric information gain, the baseline of ethz-asl/active_grasp), `seed` (the
report's vote) and `random` (3 seeds). Success, within 2 / 3 views and mean views count a
failed run as the whole budget (12); travel is the summed great-circle angle between
consecutive scans; decision time is the planner's time per decision (strategy `observe` +
`choose`), measured during the runs on the shared 2-core machine (other agents' work running
beside them), so it is wall clock including waits for a core. `antipodal`'s parameters were
set on the block, the stone and the foam brick only; every other object is held out. No object
is special-cased anywhere. An (object, condition) where the oracle does not succeed from every
initial view is shown but dropped from the headline (its targets are not checked).

{_CRITERION_TEXT[criterion]}

{_COMMANDS[criterion]}

![mean views per strategy and object]({_PLOT[criterion]})
"""


def markdown(results: dict, criterion: str = "executable", head: str | None = None
             ) -> list[str]:
    """The suite's tables and target checks; ``head`` replaces the suite's introduction and
    notes (a pooled suite, ``--pool``)."""
    lines = [intro(criterion) if head is None else head]
    lines += tally(results)
    for cname, per_o in results.items():
        lines += [f"### Condition `{cname}`: {SUITE[cname]['text']}", "", HEADER]
        for oname, per_s in per_o.items():
            for strategy in STRATEGIES:
                if strategy in per_s:
                    lines.append(line(cname, oname, strategy, per_s[strategy]["summary"]))
        lines += ["", "Targets for `antipodal` (the issue's Done-when):", ""]
        for oname, per_s in per_o.items():
            why = dropped(per_s)
            t = targets(per_s)
            if why and t:
                lines.append(f"- {oname}: {why}; not checked")
            elif t:
                lines.append(f"- {oname}: " + "; ".join(t))
        lines.append("")
    notes = ROOT / "docs" / _NOTES[criterion]
    if head is None and notes.exists():
        lines.append(notes.read_text())
    return lines


def pooled_head(results: dict, files: list[str], plot: str | None = None) -> str:
    """The introduction of a pooled suite: which scanner seeds, from which files (and its
    plot, ``--plot``, linked as ``img/<name>`` beside the markdown under docs/)."""
    seeds = sorted({s for per_o in results.values() for per_s in per_o.values()
                    for e in per_s.values() for s in e["scanner_seeds"]})
    names = " ".join(Path(f).name for f in files)
    rules = sorted({e.get("registration", UNRECORDED_RULE) for per_o in results.values()
                    for per_s in per_o.values() for e in per_s.values()})
    return (f"## The suite pooled over scanner seeds {', '.join(map(str, seeds))}\n\n"
            f"Registration: {', '.join(rules)}. "
            f"Every cell's runs from the suite files {names} together (each a run of "
            f"`scripts/nbv_suite.py --scanner-seed S`: the scanner's range noise and the "
            f"robot's pose errors drawn from seed S, everything else as in the suite); only "
            f"the cells present in every file. The mean views, success and the targets are "
            f"over all the runs of a cell; a cell is dropped from the headline if the oracle "
            f"fails any of its runs. Produced by `scripts/nbv_suite.py --json POOLED.json "
            f"--pool {names} --markdown FILE.md"
            + (f" --plot {plot}`.\n\n![mean views per strategy and object, pooled over the "
               f"scanner seeds](img/{Path(plot).name})\n" if plot else "`.\n"))


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    conds = list(results)
    fig, axes = plt.subplots(len(conds), 1, figsize=(10, 2.8 * len(conds)), squeeze=False)
    for ax, cname in zip(axes[:, 0], conds, strict=True):
        objs = list(results[cname])
        x = np.arange(len(objs))
        for k, s in enumerate(STRATEGIES):
            v = [results[cname][o][s]["summary"]["mean_views"] if s in results[cname][o]
                 else np.nan for o in objs]
            ax.bar(x + (k - 2) * 0.16, v, width=0.16, label=s)
        ax.set_xticks(x)
        ax.set_xticklabels([(o if o in TUNING else o + "\n(held out)")
                            + ("\n(dropped)" if dropped(results[cname][o]) else "")
                            for o in objs], fontsize=7)
        ax.set_ylabel("mean views")
        ax.set_ylim(0, MAX_VIEWS + 0.5)
        ax.set_title(f"{cname}: {SUITE[cname]['text']}", fontsize=8)
    axes[0, 0].legend(fontsize=7, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
