"""Views at the horizon: does counting a view registered slightly below the table as a
horizon view help the executable search? (issue 11; docs/grasping.md, "Views at the horizon")

Runs ``nbv evaluate`` (every initial view, seed 0) under the suite's ``x35`` condition
(scripts/nbv_suite.py: the loop's default) with ``VisibilityParams.below_table_tolerance_rad``
0 (the default) and ``--tolerance-deg``, and prints mean views, success and within-2/3 per
object and strategy.

    python scripts/horizon_tolerance.py [--objects block stone YcbFoamBrick]
                                        [--strategies seed antipodal] [--tolerance-deg 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    import nbv_suite as suite

    from services.commands.evaluate import evaluate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", nargs="+", default=["block", "stone", "YcbFoamBrick"])
    parser.add_argument("--strategies", nargs="+", default=["seed", "antipodal"])
    parser.add_argument("--tolerance-deg", type=float, default=2.0)
    parser.add_argument("--condition", default="x35")
    args = parser.parse_args(argv)
    cond = suite.SUITE[args.condition]
    objs = suite.objects()
    print("| object | strategy | tolerance deg | mean views | success | within 2 | within 3 |"
          "\n|---|---|---|---|---|---|---|")
    for oname in args.objects:
        for strategy in args.strategies:
            for tol in (0.0, args.tolerance_deg):
                loop, perc = suite.params(cond, suite.criterion_of(args.condition))
                ex = perc.executable
                vis = dataclasses.replace(ex.visibility,
                                          below_table_tolerance_rad=math.radians(tol))
                perc = dataclasses.replace(perc, executable=dataclasses.replace(
                    ex, visibility=vis))
                doc = evaluate(suite.make_scanner(objs[oname], cond), strategy, "all", loop,
                               perc)
                s = doc["summary"]
                print(f"| {oname} | {strategy} | {tol:g} | {s['mean_views']:.2f} | "
                      f"{s['success_rate']:.0%} | {s['within_2']:.0%} | {s['within_3']:.0%} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
