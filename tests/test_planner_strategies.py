"""The occupancy grid, the ig and antipodal strategies, travel and decision time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.params import LoopParams
from common.viewsphere import ViewSphere
from services.planner.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, OccupancyParams
from services.planner.planner import make_strategy
from services.planner.strategies import IgStrategy, Observation, travel_deg


def _plane(z=0.02, half=0.02, step=0.001):
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])


def _box_seen_from(d, half=0.015, h=0.03, step=0.001):
    """Points of a box's faces that a view along unit ``d`` sees (top and one side)."""
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    top = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, h)])
    Z, Yy = np.meshgrid(np.arange(step, h, step), g)
    side = np.column_stack([np.full(Z.size, half), Yy.ravel(), Z.ravel()])
    pts = [top] + ([side] if d[0] > 0 else [])
    return np.vstack(pts)


def test_plane_scanned_from_above_free_occupied_unknown():
    P = _plane()
    grid = OccupancyGrid.around(P, OccupancyParams(voxel_m=0.003, table_z=0.0))
    newly = grid.integrate(P, [0.0, 0.0, 1.0])
    assert newly > 0
    s = grid.state_at([[0.0, 0.0, 0.035], [0.0, 0.0, 0.02], [0.0, 0.0, 0.008],
                       [0.005, -0.005, 0.012]])
    assert s.tolist() == [FREE, OCCUPIED, UNKNOWN, UNKNOWN]
    # Beside the plane every ray missed: free down to the table.
    assert grid.state_at([[0.03, 0.0, 0.005]]).tolist() == [FREE]
    c = grid.counts()
    assert c["occupied"] > 0 and c["unknown"] > 0 and c["free"] > c["unknown"]
    # The region under the plane is exactly what a view from the side would reveal.
    gains = grid.gain(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))
    assert gains[0] == 0.0 and gains[1] > 0.0


def test_integrate_rejects_bad_direction():
    P = _plane()
    grid = OccupancyGrid.around(P)
    with pytest.raises(ValueError, match="direction: expected"):
        grid.integrate(P, [0.0, 0.0, 0.0])


def test_ig_prefers_the_view_of_the_unknown_side():
    d = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    P = _box_seen_from(d)
    grid = OccupancyGrid.around(P, OccupancyParams(voxel_m=0.003))
    grid.integrate(P, d)
    dirs = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    g = grid.gain(dirs)
    assert g[1] > g[0] and g[1] > g[2]
    # Occlusion weighting discounts long unknown stretches: never more than the plain count.
    assert (grid.gain(dirs, weighting="occlusion") <= g + 1e-12).all()
    # Through the strategy: the same choice among the cells of a tiny sphere.
    az = np.array([0.0, 0.0, 180.0, 90.0])
    el = np.array([45.0, 0.0, 0.0, 90.0])
    dd = np.column_stack([np.cos(np.radians(el)) * np.cos(np.radians(az)),
                          np.cos(np.radians(el)) * np.sin(np.radians(az)),
                          np.sin(np.radians(el))])
    sphere = ViewSphere("test", np.arange(4), az, el, dd, 45.0)
    strat = IgStrategy()
    strat.observe(Observation(row=0, accepted=True, direction=d, points=P,
                              view_dirs=np.tile(d, (len(P), 1))))
    res = strat.choose(np.zeros((0, 3)), sphere, [0], [])
    assert res.chosen == 2, res.reason


def test_model_strategies_refuse_to_plan_without_the_cloud(block):
    from common.params import PerceptionParams
    from services.perception.pipeline import perceive_messages
    from services.planner.planner import Planner, ScanOutcome

    scan = block.capture(int(block.view_sphere.ids[0]))
    step, patches, grasps = perceive_messages(None, scan, PerceptionParams(), "t")
    planner = Planner(block.view_sphere, make_strategy("antipodal", LoopParams()), LoopParams())
    with pytest.raises(ValueError, match="needs the fused cloud"):
        planner.step(ScanOutcome(0, step.report, patches, grasps))
    planner = Planner(block.view_sphere, make_strategy("antipodal", LoopParams()), LoopParams())
    out = planner.step(ScanOutcome(0, step.report, patches, grasps, cloud=step.state))
    assert out.decision.next_row is not None and planner.strategy.grid is not None


def test_antipodal_predicts_grasps_with_the_grasp_stages_gripper(block):
    # issue 11: the gripper (mu, span) is not a second copy in the planner: it travels in
    # every GraspSet, so in process and over Zenoh the strategy uses the grasp stage's own
    import dataclasses

    from common.params import GraspParams, PerceptionParams
    from services.perception.pipeline import perceive_messages
    from services.planner.planner import Planner, ScanOutcome

    scan = block.capture(int(block.view_sphere.ids[0]))
    p = PerceptionParams(grasps=GraspParams(mu=0.4, max_width_m=0.12))
    step, patches, grasps = perceive_messages(None, scan, p, "t")
    assert (grasps.mu, grasps.min_width_m, grasps.max_width_m) == (0.4, 0.0, 0.12)

    def pairs_with(gs):
        planner = Planner(block.view_sphere, make_strategy("antipodal", LoopParams()),
                          LoopParams())
        planner.step(ScanOutcome(0, step.report, patches, gs, cloud=step.state))
        w = planner.strategy.pairs()[-1]  # each predicted pair's weight
        return len(w), float(w.sum())

    n, w = pairs_with(grasps)
    assert n > 0
    assert pairs_with(dataclasses.replace(grasps, mu=0.05))[1] < w  # a narrower friction cone
    assert pairs_with(dataclasses.replace(grasps, max_width_m=0.01))[0] < n  # a shorter span
    # a grasp set from a sender that does not say (schema 2) cannot be planned on
    for field in ("mu", "max_width_m"):
        with pytest.raises(ValueError, match=rf"Observation.{field}: expected the grasp "
                                             rf"stage's {field} > 0 .*got None"):
            pairs_with(dataclasses.replace(grasps, **{field: None}))


def test_travel_is_the_sum_of_great_circle_angles():
    views = [{"azimuth_deg": 0.0, "elevation_deg": 0.0}, {"azimuth_deg": 90.0,
             "elevation_deg": 0.0}, {"azimuth_deg": 90.0, "elevation_deg": 90.0}]
    assert travel_deg(views) == pytest.approx(180.0)
    assert travel_deg(views[:1]) == 0.0


def test_antipodal_weighs_the_gain_more_under_the_executable_criterion():
    from services.planner.strategies import AntipodalParams

    d = AntipodalParams()
    ex = make_strategy("antipodal", LoopParams(criterion="executable"))
    rep = make_strategy("antipodal", LoopParams(criterion="report", quality_threshold=0.9))
    assert ex.params.ig_weight == d.executable_ig_weight != d.ig_weight
    assert rep.params.ig_weight == d.ig_weight
    assert (rep.params.quality_threshold, ex.params.quality_threshold) == (0.9, 0.75)


def test_make_strategy_names():
    for name in ("seed", "random", "ig", "antipodal"):
        assert make_strategy(name, LoopParams()) is not None
    with pytest.raises(ValueError, match="expected one of"):
        make_strategy("nope", LoopParams())


@pytest.fixture(scope="module")
def block():
    from services.scanner.objects import load_object
    from services.scanner.scanner import Scanner

    return Scanner(load_object("block"), seed=0)


def _strip_timings(doc):
    doc = json.loads(json.dumps(doc))
    for r in doc["runs"]:
        r.pop("decision_ms", None)
    doc["summary"].pop("mean_decision_ms", None)
    doc["summary"].pop("max_decision_ms", None)
    return doc


@pytest.mark.parametrize("strategy", ["seed", "random", "ig", "antipodal"])
def test_same_seed_same_json_every_strategy(block, strategy):
    from common.params import PerceptionParams
    from services.commands.evaluate import evaluate

    loop = LoopParams(quality_threshold=0.9, max_views=3)
    a = evaluate(block, strategy, "0", loop, PerceptionParams(), seed=2)
    b = evaluate(block, strategy, "0", loop, PerceptionParams(), seed=2)
    assert json.dumps(a) == json.dumps(b)
    assert "mean_decision_ms" not in a["summary"]
    assert a["summary"]["mean_travel_deg"] == a["runs"][0]["travel_deg"]
    t = evaluate(block, strategy, "0", loop, PerceptionParams(), seed=2, timings=True)
    assert t["summary"]["mean_decision_ms"] >= 0.0
    assert len(t["runs"][0]["decision_ms"]) == t["runs"][0]["n_views"] - (
        1 if t["runs"][0]["success"] or t["runs"][0]["n_views"] == loop.max_views else 0)
    assert json.dumps(_strip_timings(t)) == json.dumps(a)


def _antipodal_after_the_first_view(scanner):
    """``antipodal`` after the planner has seen the scanner's view 0 (patches, grasps, cloud)."""
    from common.params import PerceptionParams
    from services.perception.pipeline import perceive_messages
    from services.planner.planner import Planner, ScanOutcome

    sphere = scanner.view_sphere
    scan = scanner.capture(int(sphere.ids[0]))
    step, patches, grasps = perceive_messages(None, scan, PerceptionParams(), "t")
    planner = Planner(sphere, make_strategy("antipodal", LoopParams()), LoopParams())
    planner.step(ScanOutcome(0, step.report, patches, grasps, cloud=step.state))
    return planner.strategy


def test_antipodal_discounts_views_unlikely_to_register(block):
    # issue 11, session 6 (opt-in): a view whose scan would share little with the model
    # (below registration's n/30 gate) counts for less; the facing cut is registration's.
    import dataclasses

    from common.params import RegistrationParams
    from services.planner.strategies import AntipodalParams

    reg, d = RegistrationParams(), AntipodalParams()
    assert d.registrable_share == 0.0  # off by default (measured: docs/results_suite_notes.md)
    assert d.registrable_facing == reg.min_facing
    gate = 1.0 / reg.min_overlap_divisor

    sphere = block.view_sphere
    s = _antipodal_after_the_first_view(block)
    D = sphere.directions
    front = s.grid.front_images(D)
    share = s.registrable(D, front)
    assert share.shape == (len(D),) and ((share >= 0) & (share <= 1)).all()
    # the view already taken sees what the model holds far more than the opposite one
    opposite = int(np.argmin(D @ D[0]))
    assert share[0] > 3 * share[opposite]
    travel, pairs = s._travel(sphere), s.pairs()
    off = s._scores(D, travel, pairs)[0]
    s.params = dataclasses.replace(s.params, registrable_share=gate)
    on = s._scores(D, travel, pairs)[0]
    base = off + s.params.travel_weight * travel / np.pi  # the grasp terms alone
    factor = np.minimum(1.0, share / gate)
    np.testing.assert_allclose(on, base * factor - s.params.travel_weight * travel / np.pi)
    assert (factor < 1).any(), "the block's first view leaves no candidate below the gate"


def test_front_share_sees_the_held_surface_from_the_side_seen_and_none_from_behind():
    # issue 11, session 7: what a view would meet first, held surface or never-seen surface
    d = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    P = _box_seen_from(d)
    grid = OccupancyGrid.around(P, OccupancyParams(voxel_m=0.003))
    grid.integrate(P, d)
    dirs = np.array([d, [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    share = grid.front_share(dirs)
    assert share.shape == (4,) and ((share >= 0) & (share <= 1)).all()
    # the view taken meets mostly the seen top and side; the top view the top (and beside it
    # the shadow behind the box); the far side only the shadow nobody saw; the flank little
    assert share[0] > 0.6 and share[1] > 0.4
    assert share[2] < 0.05
    assert share[3] < 0.5 * share[1]
    # nothing non-free in the box: an empty image shares nothing
    empty = OccupancyGrid.around(P, OccupancyParams(voxel_m=0.003))
    empty.free[:] = True
    assert (empty.front_share(dirs) == 0).all()


def test_antipodal_scales_the_score_by_the_front_share(block):
    import dataclasses

    from services.planner.strategies import AntipodalParams

    # set for the strict registration: docs/registration.md, "A planner set for the strict rule"
    assert AntipodalParams().front_share_scale == 0.2
    sphere = block.view_sphere
    s = _antipodal_after_the_first_view(block)
    D = sphere.directions
    travel, pairs = s._travel(sphere), s.pairs()
    s.params = dataclasses.replace(s.params, front_share_scale=0.0)
    off = s._scores(D, travel, pairs)[0]
    base = off + s.params.travel_weight * travel / np.pi
    for scale in (0.05, 0.2):
        s.params = dataclasses.replace(s.params, front_share_scale=scale)
        on = s._scores(D, travel, pairs)[0]
        factor = np.minimum(1.0, s.grid.front_share(D) / scale)
        np.testing.assert_allclose(on, base * factor - s.params.travel_weight * travel / np.pi)
        assert (factor < 1).any() and (factor == 1).any()
