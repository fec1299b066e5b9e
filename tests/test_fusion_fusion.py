"""Fusion R = Q u T P: summed viewing directions, point counts, pose-error anchoring, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from common.codec import decode, encode
from common.geometry import (
    direction_from_azel,
    invert_T,
    make_T,
    sensor_pose_from_direction,
    transform_points,
)
from common.messages import FusedCloud, RegistrationReport, Scan
from common.params import RegistrationParams
from services.fusion.fusion import FusionState, fuse_scan

SPACING = 1e-3
# Neighbouring grid points are exactly one spacing apart; half a spacing keeps them unpaired.
PARAMS = RegistrationParams(tolerance_factor=0.5)
A = direction_from_azel(0.0, 90.0, degrees=True)
B = direction_from_azel(0.0, 60.0, degrees=True)
C = direction_from_azel(120.0, 60.0, degrees=True)


def _height(x, y):
    return (4e-3 * np.sin(x / 11e-3) * np.cos(y / 7e-3)
            + 6e-3 * np.exp(-((x - 0.01) ** 2 + (y + 0.005) ** 2) / (2 * 0.012 ** 2)))


def _grid(x0, x1, y0=-0.03, y1=0.03):
    """World points of the surface on the integer-millimetre grid [x0, x1) x [y0, y1)."""
    X, Y = np.meshgrid(np.arange(round(x0 * 1e3), round(x1 * 1e3)) * SPACING,
                       np.arange(round(y0 * 1e3), round(y1 * 1e3)) * SPACING)
    return np.column_stack([X.ravel(), Y.ravel(), _height(X, Y).ravel()])


def _scan(world_points, direction, view_id, error=None, sigma_m=0.0, sigma_rad=0.0):
    """A Scan seeing ``world_points`` from ``direction``; ``error`` (4, 4) spoils its pose."""
    T_true = sensor_pose_from_direction(direction, standoff=0.3)
    T_nominal = T_true if error is None else error @ T_true
    return Scan(run_id="t", object="surface", view_id=view_id, azimuth_deg=0.0,
                elevation_deg=0.0, points=transform_points(invert_T(T_true), world_points),
                T_world_sensor=T_nominal, view_direction=T_nominal[:3, 2].copy(),
                spacing_m=SPACING, pose_sigma_m=sigma_m, pose_sigma_rad=sigma_rad,
                T_world_sensor_true=T_true)


def test_first_scan_starts_the_model():
    world = _grid(-0.03, 0.03)
    state, report = fuse_scan(None, _scan(world, A, 7), PARAMS)
    assert report.accepted and report.rule == "first"
    assert report.view_id == 7 and report.n_points == len(world)
    np.testing.assert_allclose(state.points, world, atol=1e-12)
    np.testing.assert_allclose(state.view_dirs, np.tile(A, (len(world), 1)), atol=1e-12)
    assert state.views == [7] and len(state) == len(world)
    np.testing.assert_allclose(np.linalg.norm(state.normals, axis=1), 1.0, atol=1e-9)
    assert (state.normals @ A > 0).all()  # oriented towards the sensor
    assert report.pose_error_mm == pytest.approx(0.0, abs=1e-9)


def test_view_dirs_are_summed_not_averaged():
    world = _grid(-0.03, 0.03)
    state, _ = fuse_scan(None, _scan(world, A, 1), PARAMS)
    for view_id, d in ((2, B), (3, C)):
        state, report = fuse_scan(state, _scan(world, d, view_id), PARAMS)
        assert report.accepted, report.reason
        assert report.correspondences == len(world)  # every point seen again
    assert len(state) == len(world) and state.views == [1, 2, 3]
    np.testing.assert_allclose(state.view_dirs, np.tile(A + B + C, (len(world), 1)), atol=1e-9)
    # An average would have norm <= 1 and weigh C twice as much as A and B.
    assert np.linalg.norm(A + B + C) > 2.5


def test_fused_count_is_q_plus_p_minus_pairs():
    q_world, p_world = _grid(-0.03, 0.03), _grid(0.0, 0.06)  # 30 of 60 columns shared
    state, _ = fuse_scan(None, _scan(q_world, A, 1), PARAMS)
    state, report = fuse_scan(state, _scan(p_world, B, 2), PARAMS)
    shared = 30 * 60
    assert report.accepted and report.correspondences == shared, report.reason
    assert len(state) == len(q_world) + len(p_world) - shared == 5400
    assert report.reason.endswith("5400 points fused")
    q = len(q_world)
    shared_rows = q_world[:, 0] > -1e-9  # the columns x = 0 .. 29 mm
    assert shared_rows.sum() == shared
    np.testing.assert_allclose(state.view_dirs[:q][shared_rows], np.tile(A + B, (shared, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(state.view_dirs[:q][~shared_rows], np.tile(A, (q - shared, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(state.view_dirs[q:], np.tile(B, (len(p_world) - shared, 1)),
                               atol=1e-9)
    assert state.points[q:, 0].min() == pytest.approx(0.03)  # only the unseen columns added
    assert (state.normals[q:] @ B > 0).all()  # their normals come from the new scan


def test_pose_errors_are_measured_in_the_anchored_model_frame():
    world = _grid(-0.03, 0.03)
    # Both scans carry the same pose error: consistent with each other, both wrong in the world.
    E = make_T(Rotation.from_rotvec([0.01, -0.005, 0.008]).as_matrix(), [2e-3, -1e-3, 1e-3])
    first = _scan(world, A, 1, E, 2e-3, 0.01)
    state, _ = fuse_scan(None, first, PARAMS)
    np.testing.assert_allclose(state.T_truth_model, invert_T(E), atol=1e-12)
    state, report = fuse_scan(state, _scan(world, B, 2, E, 2e-3, 0.01), PARAMS)
    assert report.accepted, report.reason
    assert report.correction_mm < 0.01 and report.pose_error_mm < 0.01
    assert report.pose_error_deg < 0.01
    # With its own, different error the second scan is corrected onto the anchored model.
    E2 = make_T(Rotation.from_rotvec([-0.006, 0.004, 0.0]).as_matrix(), [0.0, 1e-3, -1e-3])
    _, report = fuse_scan(state, _scan(world, C, 3, E2 @ E, 2e-3, 0.01), PARAMS)
    assert report.accepted, report.reason
    assert report.pose_error_mm < 0.02 and report.correction_mm > 1.0


def test_rejected_scan_leaves_the_state_unchanged():
    state, _ = fuse_scan(None, _scan(_grid(-0.03, 0.0), A, 1), PARAMS)
    new, report = fuse_scan(state, _scan(_grid(0.05, 0.08), A, 2), PARAMS)
    assert new is state
    assert not report.accepted and report.rule == "distinct", report.reason
    assert report.reason.endswith(f"model unchanged at {len(state)} points")


def test_reports_and_clouds_survive_the_codec():
    world = _grid(-0.03, 0.03)
    state, first = fuse_scan(None, _scan(world, A, 1), PARAMS)
    state, second = fuse_scan(state, _scan(world, B, 2), PARAMS)
    for report in (first, second):
        back = decode(encode(report), RegistrationReport)
        assert back.rule == report.rule and back.correspondences == report.correspondences
    assert first.condition_number is None  # nothing to condition on the first scan
    cloud = decode(encode(state.to_message("t", "surface", second)), FusedCloud)
    assert cloud.views == [1, 2] and cloud.points.shape == state.points.shape


def _replace(scan, **changes):
    fields = {f: getattr(scan, f) for f in scan.__dataclass_fields__}
    fields.update(changes)
    return Scan(**fields)


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.ones((1, 3)) * 0.01,
                                    np.tile([0.01, 0.02, 0.3], (40, 1))])
def test_unusable_later_scans_are_rejected_not_raised(points):
    good = _scan(_grid(-0.01, 0.01), A, 1)
    state, _ = fuse_scan(None, good, PARAMS)
    new, report = fuse_scan(state, _replace(good, view_id=2, points=points), PARAMS)
    assert new is state
    assert not report.accepted and report.rule == "insufficient-data", report.reason


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.ones((1, 3))])
def test_unusable_first_scan_raises(points):
    with pytest.raises(ValueError, match="first scan"):
        fuse_scan(None, _replace(_scan(_grid(-0.01, 0.01), A, 1), points=points), PARAMS)


@pytest.mark.parametrize(("changes", "match"), [
    (dict(points=np.array([[0.0, 0.0, np.nan], [0.0, 0.001, 0.0], [0.001, 0.0, 0.0]])), "NaN"),
    (dict(points=np.zeros((5, 2))), r"\(n, 3\)"),
    (dict(T_world_sensor=np.eye(3)), "T_world_sensor"),
    (dict(T_world_sensor=np.diag([2.0, 1.0, 1.0, 1.0])), "rigid"),
    (dict(view_direction=np.zeros(3)), "view_direction"),
    (dict(spacing_m=0.0), "spacing_m"),
    (dict(pose_sigma_m=-1.0), "pose_sigma_m"),
])
def test_malformed_scans_raise_value_error(changes, match):
    good = _scan(_grid(-0.01, 0.01), A, 1)
    state, _ = fuse_scan(None, good, PARAMS)
    for current in (None, state):
        with pytest.raises(ValueError, match=match):
            fuse_scan(current, _replace(good, **changes), PARAMS)


def test_wrong_argument_types_raise_value_error():
    good = _scan(_grid(-0.01, 0.01), A, 1)
    with pytest.raises(ValueError, match="Scan"):
        fuse_scan(None, {"points": good.points}, PARAMS)
    with pytest.raises(ValueError, match="FusionState"):
        fuse_scan("model", good, PARAMS)
    assert isinstance(fuse_scan(None, good)[0], FusionState)  # params are optional


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 400), st.integers(0, 60), st.integers(0, 2**32 - 1),
       st.floats(1e-4, 0.05))
def test_random_later_scans_never_crash(n_model, n_random, seed, extent):
    """Any mix of true surface points and clutter gives a report, never an exception."""
    good = _scan(_grid(-0.01, 0.01, -0.01, 0.01), A, 1)
    state, _ = fuse_scan(None, good, PARAMS)
    rng = np.random.default_rng(seed)
    surface = good.points[rng.permutation(len(good.points))[:n_model]]
    clutter = rng.uniform(-extent, extent, (n_random, 3)) + [0.0, 0.0, -0.3]  # near the object
    points = np.vstack([surface, clutter])
    new, report = fuse_scan(state, _replace(good, view_id=2, points=points), PARAMS)
    assert report.rule in ("accepted", "accepted-degenerate", "distinct", "ill-conditioned",
                           "kinematic-bound", "unresolved", "weak", "insufficient-data")
    if report.accepted:
        assert len(new) == len(state) + len(points) - report.correspondences
    else:
        assert new is state
    decode(encode(report), RegistrationReport)
