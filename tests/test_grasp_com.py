"""The centre-of-mass estimate ``q_gravity`` uses (services/grasp/com.py).

Hand-built clouds: a box seen from one side only (the surface centroid is pulled towards the
seen faces, the volume estimates are right), a U whose gap the view looks into (the hull fills
the gap, the unseen-volume estimate does not); and the grasp stage: ``q_gravity`` about the
estimate, ``Qd`` about the report's centroid as before.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers_clouds import block_seen_from_two_sides

from common.params import ExecutableParams
from services.grasp.com import estimate_com, hull_volume_centroid, inside_hull
from services.grasp.executable import executable_grasps
from services.grasp.grasps import evaluate_grasps
from services.grasp.visibility import VisibilityParams, unknown_space
from services.grasp.wrench import gravity_resistance


def _face(origin, u, v, nu, nv, step=1e-3):
    """Grid points ``origin + i step u + j step v`` on a rectangle of nu x nv steps."""
    i, j = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    return (np.asarray(origin, float) + step * (i.reshape(-1, 1) * np.asarray(u, float)
                                                + j.reshape(-1, 1) * np.asarray(v, float)))


def _estimates(P, d):
    dirs = np.atleast_2d(np.asarray(d, float))
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    unknown = unknown_space(P, dirs, VisibilityParams())
    return {m: estimate_com(P, m, unknown) for m in ("surface", "hull", "volume")}


def test_a_box_seen_from_one_side_only():
    # A 40 x 60 x 40 mm box on the table, centred on the z axis; one view from +x, 45 deg
    # up: it returns the top face and the +x face, nothing else.
    top = _face([-0.020, -0.030, 0.040], [1, 0, 0], [0, 1, 0], 40, 60)
    side = _face([0.020, -0.030, 0.0], [0, 1, 0], [0, 0, 1], 60, 40)
    P = np.vstack([top, side])
    truth = np.array([0.0, 0.0, 0.020])
    est = _estimates(P, [1.0, 0.0, 1.0])
    err = {m: float(np.linalg.norm(c - truth)) for m, c in est.items()}
    # The seen surface's centroid: half top (z 40 mm), half side (x 20 mm): (10, 0, 30) mm.
    assert err["surface"] == pytest.approx(np.hypot(0.010, 0.010), abs=1e-3)
    # The hull down to the table is the box itself; the unknown voxels in it are the box
    # (3 mm voxels: within a voxel).
    assert err["hull"] < 0.5e-3
    assert err["volume"] < 1.5e-3


def test_the_unseen_volume_is_carved_where_a_view_looked_in():
    # A U: an 80 x 40 x 10 mm base and two 20 x 40 x 50 mm towers on its ends, seen from
    # straight above: the tower tops (z 60 mm) and the base between them (z 10 mm).
    tops = [_face([x0, -0.020, 0.060], [1, 0, 0], [0, 1, 0], 20, 40) for x0 in (-0.040, 0.020)]
    floor = _face([-0.019, -0.020, 0.010], [1, 0, 0], [0, 1, 0], 38, 40)
    P = np.vstack([*tops, floor])
    towers, base = 2 * 0.020 * 0.040 * 0.050, 0.080 * 0.040 * 0.010
    truth = np.array([0.0, 0.0, (towers * 0.035 + base * 0.005) / (towers + base)])  # 26.4 mm
    est = _estimates(P, [0.0, 0.0, 1.0])
    err = {m: float(np.linalg.norm(c - truth)) for m, c in est.items()}
    assert err["surface"] > 8e-3                  # half the points at 60 mm, half at 10 mm
    assert err["hull"] == pytest.approx(0.030 - truth[2], abs=0.5e-3)   # the full 80x40x60 box
    assert err["volume"] < 1.5e-3                  # the gap was seen empty: carved away


def test_hull_helpers_and_validation():
    cube = np.array([[x, y, z] for x in (0, 1.0) for y in (0, 2.0) for z in (0, 3.0)])
    c, vol = hull_volume_centroid(cube)
    np.testing.assert_allclose(c, [0.5, 1.0, 1.5])
    assert vol == pytest.approx(6.0)
    assert inside_hull(cube, [[0.5, 1, 1], [1.5, 1, 1], [1.0, 2.0, 3.0]]).tolist() == \
        [True, False, True]
    flat = _face([0, 0, 0.01], [1, 0, 0], [0, 1, 0], 10, 10)
    # A flat cloud high above the table has a hull with the table; one on the table has none.
    on_table = flat.copy()
    on_table[:, 2] = 0.0
    np.testing.assert_allclose(estimate_com(on_table, "hull"), on_table.mean(axis=0))
    np.testing.assert_allclose(estimate_com(flat, "hull"), [0.005, 0.005, 0.005], atol=1e-9)
    with pytest.raises(ValueError, match="expected one of surface, hull, volume, got 'mean'"):
        estimate_com(flat, "mean")
    with pytest.raises(ValueError, match="expected the cloud's unknown space"):
        estimate_com(flat, "volume")
    with pytest.raises(ValueError, match="com_estimate: expected 'surface', 'hull' or"):
        ExecutableParams(com_estimate="centroid")


def test_q_gravity_is_about_the_volume_estimate_and_qd_about_the_centroid():
    st, patches, ev = block_seen_from_two_sides()
    np.testing.assert_array_equal(ev.centroid, st.points.mean(axis=0))   # Qd's, unchanged
    truth = np.array([0.0, 0.0, 0.0215])      # the 44 x 67 x 43 mm block resting on z = 0
    runs = {m: executable_grasps(ev, st.points, st.view_dirs,
                                 params=ExecutableParams(com_estimate=m))
            for m in ("surface", "volume")}
    np.testing.assert_array_equal(runs["surface"].com, ev.centroid)
    ex = runs["volume"]
    assert len(ex) > 0
    # The two views see the top and two opposite faces; the bottom half of the block is
    # under-sampled, so the surface centroid sits high; the unseen volume does not.
    err_surface = np.linalg.norm(runs["surface"].com - truth)
    err_volume = np.linalg.norm(ex.com - truth)
    assert err_volume < 2e-3 < err_surface, (err_volume, err_surface)
    np.testing.assert_allclose(ex.q_gravity, gravity_resistance(
        ev.p1[ex.rows], ev.p2[ex.rows], ev.n1[ex.rows], ev.n2[ex.rows], ex.com, ev.params.mu,
        ex.torsion_lever_m))
    # The report's measures are the evaluation's, whatever the centre of mass of q_gravity.
    np.testing.assert_array_equal(ev.q_distance, evaluate_grasps(
        patches.centres, patches.normals, st.points).q_distance)
