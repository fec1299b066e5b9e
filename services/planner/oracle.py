"""The oracle: the fewest views any strategy could need, by exhaustive search.

Breadth-first over view sequences from the same initial view: every ordered
sequence of unvisited cells is tried, depth by depth, sharing the fused state of
common prefixes, until one reaches the quality threshold. The first depth that
succeeds is the lower bound for every strategy on that sphere (under the same
loop rules: the same registration, grasp scoring and earlier-grasp handling).

Bounds, stated honestly:

* depth is capped (``max_depth``, default 4 views); past it the result is
  "no sequence of <= max_depth views succeeds", i.e. the bound is > max_depth;
* a node budget caps the work; when it runs out the answer is a lower bound
  (no shorter sequence succeeded among those tried) and is marked so;
* on large spheres (grid5, geodesic) the candidates are restricted to a subset
  (``candidate_rows``, by default the cells nearest to the report's 17
  directions), so the oracle is exact only within that subset;
* a view that fails to register is never part of a shortest sequence (it adds a
  view and no data), so rejected branches are pruned.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.params import LoopParams, PerceptionParams
from common.viewsphere import make_view_sphere
from services.grasp.stage import grasp_set_message
from services.perception.pipeline import perceive
from services.planner.loop import SearchTrace, run_search
from services.planner.planner import FixedStrategy, best_so_far, meets_criterion

__all__ = ["OracleResult", "oracle_search", "default_candidates"]


@dataclass
class OracleResult:
    trace: SearchTrace | None
    sequence: list[int]
    exact: bool
    nodes: int
    note: str


def default_candidates(sphere) -> list[int]:
    """All cells on small spheres; the cells nearest the report's 17 directions otherwise."""
    if len(sphere) <= 40:
        return list(range(len(sphere)))
    ref = make_view_sphere("report17")
    rows = sorted({sphere.nearest(d) for d in ref.directions})
    return rows


def oracle_search(scanner, initial_row: int, loop: LoopParams = LoopParams(),
                  perception: PerceptionParams = PerceptionParams(), max_depth: int = 4,
                  node_budget: int = 4000, candidate_rows=None, run_id: str = "oracle"
                  ) -> OracleResult:
    sphere = scanner.view_sphere
    cands = list(default_candidates(sphere) if candidate_rows is None else candidate_rows)
    scans: dict[int, object] = {}

    def scan(row):
        if row not in scans:
            scans[row] = scanner.capture(int(sphere.ids[row]), run_id=run_id)
        return scans[row]

    def step(state, best, row, n_views):
        res = perceive(state, scan(row), perception)
        if not res.report.accepted:
            return None
        gs = grasp_set_message(run_id, n_views, res.state.points.shape[0],
                               res.patches.centres.shape[0], res.evaluation,
                               1 if not loop.weight_rule else perception.top_k)
        b = best_so_far(best, gs, loop.earlier_grasps, loop.measure,
                        loop.weight_safety if loop.weight_rule else 0.0)
        return res.state, b, meets_criterion(b, gs, loop)

    nodes = 1
    first = step(None, None, initial_row, 1)
    if first is None:
        return OracleResult(None, [initial_row], True, nodes, "initial view gave no data")
    frontier = [([initial_row], first[0], first[1])]
    found = None
    if first[2]:
        found = [initial_row]
    exact = True
    depth = 1
    while found is None and depth < min(max_depth, loop.max_views):
        depth += 1
        nxt = []
        for seq, state, best in frontier:
            for r in cands:
                if r in seq:
                    continue
                if nodes >= node_budget:
                    exact = False
                    break
                nodes += 1
                out = step(state, best, r, depth)
                if out is None:
                    continue
                s2, b2, ok = out
                if ok:
                    found = seq + [r]
                    break
                nxt.append((seq + [r], s2, b2))
            if found is not None or not exact:
                break
        frontier = nxt
        if not exact or not frontier:
            break
    if found is None:
        name = "Q" if loop.measure == "quality" else loop.measure
        why = (f"node budget {node_budget} exhausted at depth {depth}" if not exact
               else f"no sequence of <= {depth} views reaches {name} >= {loop.threshold}")
        return OracleResult(None, [], exact, nodes, why)
    # Replay the winning sequence through the ordinary loop: same trace format, same rules.
    trace = run_search(scanner, found[0], FixedStrategy(found[1:]), loop, perception, run_id)
    subset = "" if len(cands) == len(sphere) else f" (within {len(cands)} candidate cells)"
    return OracleResult(trace, found, exact, nodes, f"shortest sequence: {len(found)} views"
                        + subset)


