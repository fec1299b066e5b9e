"""The executable criterion's weight rule (``LoopParams.weight_safety``, issue 10).

Hand-built: one executable grasp, judged on a light and on a heavy (estimated) object; the
same grasp ends the search on the light one and is refused on the heavy one, the run saying
that the weight is why. And the grasp stage's side: the weight estimate (volume estimate x the
assumed density) and ``q_gravity_design`` (``q_gravity`` at the design friction).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common import messages as m
from common.codec import decode, encode
from common.params import GRAVITY_M_S2, ExecutableParams, LoopParams
from services.planner.planner import (
    FixedStrategy,
    Planner,
    best_so_far,
    holds_weight,
    meets_criterion,
    weight_ratio,
)


def _grasp(q, q_design):
    # Opposed horizontal contacts 60 mm apart, as the executable search reports them.
    return m.Grasp(p1=np.array([-0.03, 0, 0.02]), p2=np.array([0.03, 0, 0.02]),
                   n1=np.array([-1.0, 0, 0]), n2=np.array([1.0, 0, 0]), width=0.06,
                   q_friction=0.9, q_distance=0.9, quality=0.9, mu_min=0.05,
                   approach=np.array([0, 0, -1.0]), T_world_gripper=np.eye(4),
                   clearance_m=0.005, opening_m=0.08, q_gravity=q, q_gravity_design=q_design,
                   pad_offset_m=0.0)


def _set(mass_kg, grasps):
    return m.GraspSet(run_id="r", n_views=1, n_points=1000, n_patches=10, grasps_considered=10,
                      pairs_scored=10, force_closure=len(grasps), grasps=list(grasps),
                      centroid=np.zeros(3), max_radius_m=0.05, executable=list(grasps),
                      executable_searched=True, mu=0.5, min_width_m=0.0, max_width_m=0.14,
                      mass_kg=mass_kg, grip_force_n=15.0, design_mu=0.3)


def _run(grasp_set, loop):
    sphere_rows = 3
    from common.viewsphere import make_view_sphere

    sphere = make_view_sphere("report17")
    planner = Planner(sphere, FixedStrategy(list(range(1, sphere_rows + 1))), loop)
    ok = m.RegistrationReport(view_id=1, accepted=True, reason="", rule="first", n_points=1000,
                              correspondences=0, mean_error_mm=None, fitness=0.0,
                              T_world_sensor=np.eye(4))
    return planner.observe(0, ok, np.tile([1.0, 0, 0], (5, 1)), grasp_set)


def test_a_light_object_is_held_and_the_same_grasp_on_a_heavy_one_is_refused():
    g = _grasp(q=0.80, q_design=0.48)   # holds 0.48 x 15 N = 7.2 N at the design mu: 734 g
    loop = LoopParams(criterion="executable", weight_safety=1.5, max_views=1)
    light = _set(0.200, [g])            # W/G = 0.131: needs 0.196 at mu 0.3
    heavy = _set(0.800, [g])            # W/G = 0.523: needs 0.785
    assert weight_ratio(light) == pytest.approx(0.2 * GRAVITY_M_S2 / 15.0)
    d = _run(light, loop)
    assert d.stop and d.success, d.reason
    assert "q_gravity 0.800 >= 0.35" in d.reason
    assert "q_gravity at mu 0.3 0.480 >= 1.5 x W/G 0.131 (estimated 200 g, 15 N a pad)" \
        in d.reason, d.reason
    d = _run(heavy, loop)
    assert d.stop and not d.success
    assert ("no executable grasp for this gripper holds the estimated weight: 800 g "
            "(W/G 0.52 at 15 N a pad) needs q_gravity at mu 0.3 >= 1.5 x 0.52 = 0.78, "
            "best 0.48 of 1 executable grasps") in d.reason, d.reason
    # Off (weight_safety 0) or the report's criterion: the weight does not count.
    assert _run(heavy, dataclasses.replace(loop, weight_safety=0.0)).success
    assert not LoopParams(criterion="report", weight_safety=1.5).weight_rule


def test_the_best_grasp_is_one_that_holds_the_weight():
    strong_q, holds = _grasp(q=0.90, q_design=0.30), _grasp(q=0.60, q_design=0.55)
    gs = _set(0.700, [strong_q, holds])                 # W/G 0.458: 1.1 x = 0.50
    loop = LoopParams(criterion="executable", weight_safety=1.1)
    assert not holds_weight(strong_q, weight_ratio(gs), 1.1)
    best = best_so_far(None, gs, "rescore", "q_gravity", 1.1)
    assert best is holds and meets_criterion(best, gs, loop)
    assert best_so_far(None, gs, "rescore", "q_gravity", 0.0) is strong_q   # rule off
    # None of them holds it: the best by q_gravity, which the criterion refuses.
    heavy = _set(2.0, [strong_q, holds])
    best = best_so_far(None, heavy, "rescore", "q_gravity", 1.1)
    assert best is strong_q and not meets_criterion(best, heavy, loop)
    # A set without the estimate (no weight known) is judged by the threshold alone.
    unknown = dataclasses.replace(gs, mass_kg=None)
    assert weight_ratio(unknown) is None and meets_criterion(strong_q, unknown, loop)


def test_weight_fields_round_trip_and_validate():
    gs = _set(0.75, [_grasp(0.8, 0.48)])
    back = decode(encode(gs))
    assert (back.mass_kg, back.grip_force_n, back.design_mu) == (0.75, 15.0, 0.3)
    assert back.executable[0].q_gravity_design == 0.48
    assert back.executable[0].as_dict()["q_gravity_design"] == 0.48
    with pytest.raises(ValueError, match="weight_safety: expected a finite factor >= 0"):
        LoopParams(weight_safety=-1.0)
    with pytest.raises(ValueError, match="design_mu: expected a finite value > 0"):
        ExecutableParams(design_mu=0.0)
    with pytest.raises(ValueError, match="density_kg_m3: expected a finite value > 0"):
        ExecutableParams(density_kg_m3=float("nan"))


def test_the_grasp_stage_estimates_the_weight_and_the_design_quality():
    # The block (44 x 67 x 43 mm, 127 cm^3) seen from two opposite sides, exact poses.
    from helpers_clouds import block_seen_from_two_sides

    from services.grasp.executable import executable_grasps
    from services.grasp.wrench import gravity_resistance

    st, patches, ev = block_seen_from_two_sides()
    ex = executable_grasps(ev, st.points, st.view_dirs)
    assert len(ex) > 0
    true_volume = 0.044 * 0.067 * 0.043
    assert ex.volume_m3 == pytest.approx(true_volume, rel=0.15)
    assert ex.mass_kg == pytest.approx(ex.volume_m3 * 1000.0)
    # The default design friction is the search's (chosen by measurement): the same values.
    assert (ex.grip_force_n, ex.design_mu) == (15.0, 0.5)
    np.testing.assert_array_equal(ex.q_gravity_design, ex.q_gravity)
    low = executable_grasps(ev, st.points, st.view_dirs, params=ExecutableParams(design_mu=0.3))
    np.testing.assert_array_equal(low.rows, ex.rows)
    np.testing.assert_allclose(low.q_gravity_design, gravity_resistance(
        ev.p1[ex.rows], ev.p2[ex.rows], ev.n1[ex.rows], ev.n2[ex.rows], ex.com, 0.3,
        ex.torsion_lever_m))
    assert (low.q_gravity_design < ex.q_gravity).all()
    dense = executable_grasps(ev, st.points, st.view_dirs,
                              params=ExecutableParams(density_kg_m3=2500.0))
    assert dense.mass_kg == pytest.approx(2.5 * ex.mass_kg)
    np.testing.assert_array_equal(dense.q_gravity, ex.q_gravity)   # the ranking is unchanged


def test_a_run_whose_last_cloud_has_no_executable_grasp_still_names_the_weight():
    # View 1: one executable grasp, refused for the weight; view 2: none executable at all.
    from common.viewsphere import make_view_sphere

    loop = LoopParams(criterion="executable", weight_safety=1.5, max_views=2)
    sphere = make_view_sphere("report17")
    planner = Planner(sphere, FixedStrategy([1, 2, 3]), loop)
    ok = m.RegistrationReport(view_id=1, accepted=True, reason="", rule="first", n_points=1000,
                              correspondences=0, mean_error_mm=None, fitness=0.0,
                              T_world_sensor=np.eye(4))
    normals = np.tile([1.0, 0, 0], (5, 1))
    d = planner.observe(0, ok, normals, _set(0.800, [_grasp(0.8, 0.48)]))
    assert not d.stop
    none = dataclasses.replace(_set(0.800, []), n_views=2, force_closure=40)
    d = planner.observe(d.next_row, ok, normals, none)
    assert d.stop and not d.success
    assert ("no executable grasp for this gripper: 40 force-closure grasps on the last cloud, "
            "none it can execute; those of an earlier cloud (1 views) did not hold the "
            "estimated weight: 800 g (W/G 0.52 at 15 N a pad)") in d.reason, d.reason
