"""Registration on hand-built geometry whose answers are known: offsets, a box, planes, strips."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.geometry import (
    direction_from_azel,
    invert_T,
    make_T,
    sensor_pose_from_direction,
    transform_points,
)
from common.params import RegistrationParams
from services.fusion.degeneracy import AXES, information_matrix
from services.fusion.registration import estimate_normals, pose_errors, register

SPACING = 1e-3
UP = np.array([0.0, 0.0, 1.0])
BLOCK = (0.067, 0.044, 0.043)  # the report's wooden block, metres


def _height(x, y):
    """A smooth bumpy surface that fixes all six pose directions, metres."""
    return (4e-3 * np.sin(x / 11e-3) * np.cos(y / 7e-3)
            + 6e-3 * np.exp(-((x - 0.01) ** 2 + (y + 0.005) ** 2) / (2 * 0.012 ** 2)))


def _surface(half_m, shift_m=0.0, flat=False):
    u = np.arange(-half_m, half_m + 1e-12, SPACING) + shift_m
    X, Y = np.meshgrid(u, u)
    Z = np.zeros_like(X) if flat else _height(X, Y)
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def _box_view(azimuth_deg, elevation_deg, size=BLOCK):
    """World points of a box on the table (z = 0) seen by an orthographic ray caster."""
    d = direction_from_azel(azimuth_deg, elevation_deg, degrees=True)
    half = np.asarray(size) / 2
    centre = np.array([0.0, 0.0, half[2]])
    R = sensor_pose_from_direction(d, target=centre)[:3, :3]
    u = np.arange(-np.linalg.norm(size), np.linalg.norm(size), SPACING)
    U, V = np.meshgrid(u, u)
    origins = centre + 0.3 * d + U.reshape(-1, 1) * R[:, 0] + V.reshape(-1, 1) * R[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (centre - half - origins) / -d, (centre + half - origins) / -d
    t_in = np.nanmax(np.minimum(t1, t2), axis=1)
    hit = t_in <= np.nanmin(np.maximum(t1, t2), axis=1)
    points = origins[hit] - t_in[hit, None] * d
    rel = (points - centre) / half
    face = np.argmax(np.abs(rel), axis=1)
    normal = np.zeros_like(points)
    normal[np.arange(len(points)), face] = np.sign(rel[np.arange(len(points)), face])
    return points[normal @ d > 0.2], d  # grazing faces return nothing


def _normals_at(P, Q, NQ):
    """Model normals at the model points nearest to ``P``."""
    from scipy.spatial import cKDTree

    return NQ[cKDTree(Q).query(P)[1]]


def _rotvec_deg(T):
    return np.degrees(Rotation.from_matrix(np.asarray(T)[:3, :3]).as_rotvec())


def test_known_offset_is_recovered():
    Q = _surface(0.04)
    P = _surface(0.03, shift_m=SPACING / 2)  # sampled between the model's points
    E = make_T(Rotation.from_rotvec(np.radians(1.0) * np.array([1, 2, 3]) / np.sqrt(14))
               .as_matrix(), [1.5e-3, -1e-3, 0.8e-3])
    result = register(transform_points(E, P), Q, estimate_normals(Q, 3 * SPACING, towards=UP),
                      RegistrationParams(), 1e-3, np.radians(0.6), SPACING, view_direction=UP)
    assert result.accepted and result.rule == "accepted", result.reason
    assert result.frozen_axes == ()
    residual = result.T_correction @ E  # identity when the offset is undone exactly
    err_mm, err_deg = pose_errors(P, residual, np.eye(4))
    assert err_mm < 0.02 and err_deg < 0.03
    assert result.correction_m * 1e3 == pytest.approx(pose_errors(P[:1] * 0 + P.mean(0), E,
                                                                  np.eye(4))[0], abs=0.02)
    assert np.degrees(result.correction_rad) == pytest.approx(1.0, abs=0.03)
    assert result.correspondences == len(P)  # every point lies on the model surface
    assert result.eigenvalues.min() >= RegistrationParams().min_eigen_ratio


def test_point_to_plane_beats_point_to_point_on_offset_sampling():
    # Scan and model sample the surface half a spacing apart, as two real scans do.
    Q, P = _surface(0.04), _surface(0.03, shift_m=SPACING / 2)
    E = make_T(Rotation.from_rotvec([0.0, 0.01, 0.0]).as_matrix(), [1e-3, 0.0, 0.5e-3])
    errors = {}
    for method in ("point_to_plane", "point_to_point"):
        result = register(transform_points(E, P), Q, None, RegistrationParams(method=method),
                          1e-3, 0.01, SPACING)
        assert result.accepted, result.reason
        errors[method] = pose_errors(P, result.T_correction @ E, np.eye(4))[0]
    start = pose_errors(P, E, np.eye(4))[0]
    assert errors["point_to_plane"] < 0.02 < start
    assert errors["point_to_plane"] < errors["point_to_point"] < start


def test_block_views_sharing_only_the_top_face_keep_the_nominal_slide():
    # az 0 / el 45 sees the top and +x faces, az 180 / el 45 the top and -x faces: only the
    # top face is shared, so x, y and yaw are free (report Figure 3.1).
    model, d_model = _box_view(0, 45)
    scan, d_scan = _box_view(180, 45)
    E = make_T(Rotation.from_rotvec([0.01, -0.008, 0.015]).as_matrix(), [2e-3, -1.5e-3, 1.8e-3])
    nominal = transform_points(E, scan)
    result = register(nominal, model, estimate_normals(model, 3 * SPACING, towards=d_model),
                      RegistrationParams(), 2e-3, np.radians(1.0), SPACING,
                      view_direction=E[:3, :3] @ d_scan,
                      scan_normals=estimate_normals(nominal, 3 * SPACING))
    assert result.accepted and result.rule == "accepted-degenerate", result.reason
    assert set(result.frozen_axes) == {"tx", "ty", "rz"}
    top = np.array([0.0, 0.0, BLOCK[2]])
    # Constrained: the scan's top face is put back on the true top face.
    residual = result.T_correction @ E
    assert np.abs(_rotvec_deg(residual)[:2]).max() < 0.1
    assert abs(transform_points(residual, top[None])[0, 2] - top[2]) < 0.05e-3
    # Frozen: the correction neither slides the top face nor turns it about z ...
    top_nominal = transform_points(E, top[None])[0]
    moved = transform_points(result.T_correction, top_nominal[None])[0] - top_nominal
    assert np.abs(moved[:2]).max() < 0.1e-3
    assert abs(_rotvec_deg(result.T_correction)[2]) < 0.02
    # ... so the nominal error stays there, as it must: nothing in the data says otherwise.
    assert _rotvec_deg(residual)[2] == pytest.approx(np.degrees(0.015), abs=0.02)


def test_block_views_sharing_two_faces_freeze_only_the_slide_along_their_edge():
    model, d_model = _box_view(0, 45)  # top and +x
    scan, d_scan = _box_view(45, 45)  # top, +x and +y
    E = make_T(Rotation.from_rotvec([0.004, -0.006, 0.008]).as_matrix(), [1e-3, -1.5e-3, 1e-3])
    nominal = transform_points(E, scan)
    result = register(nominal, model, estimate_normals(model, 3 * SPACING, towards=d_model),
                      RegistrationParams(), 2e-3, np.radians(1.0), SPACING,
                      view_direction=E[:3, :3] @ d_scan,
                      scan_normals=estimate_normals(nominal, 3 * SPACING))
    assert result.rule == "accepted-degenerate", result.reason
    assert result.frozen_axes == ("ty",)
    residual = result.T_correction @ E
    assert np.abs(_rotvec_deg(residual)).max() < 0.1  # all three rotations recovered


def test_a_narrow_strip_is_ill_conditioned():
    plane = _surface(0.04, flat=True)
    u = np.arange(-0.035, 0.035, SPACING) + SPACING / 2
    strip = np.column_stack([np.tile(u, 2), np.repeat([0.0, SPACING], len(u)),
                             np.zeros(2 * len(u))])
    result = register(strip + [0.0, 0.0, 0.3e-3], plane, np.tile(UP, (len(plane), 1)),
                      RegistrationParams(), 1e-3, np.radians(0.5), SPACING)
    # A strip along x fixes z and the tilt about y; the tilt about x rests on 1 mm of width.
    assert not result.accepted and result.rule == "ill-conditioned", result.reason
    assert "only 2 of 6" in result.reason


def test_disjoint_clouds_are_distinct():
    Q = _surface(0.02)
    result = register(Q + [0.2, 0.0, 0.0], Q, None, RegistrationParams(), 1e-3, 0.01, SPACING)
    assert not result.accepted and result.rule == "distinct"
    assert result.correspondences == 0


@pytest.mark.parametrize(("shared", "distinct"), [(99, True), (100, False)])
def test_overlap_gate_is_n_over_30(shared, distinct):
    Q = _surface(0.02)  # 41 x 41 points on the model surface
    far = _surface(0.03, flat=True)[: 3000 - shared] + [0.0, 0.0, 0.05]  # 5 cm above
    P = np.vstack([Q[:shared], far])
    assert len(P) == 3000  # so n / 30 = 100
    # coarse_points above n: the first look at the overlap counts every point, not a subset
    params = RegistrationParams(coarse_points=10_000)
    result = register(P, Q, estimate_normals(Q, 3 * SPACING, towards=UP), params, 0.0, 0.0,
                      SPACING)
    assert (result.rule == "distinct") is distinct, result.reason
    assert not result.accepted  # 100 shared points on 2.4 rows are too thin to trust either
    assert result.correspondences == shared
    if distinct:
        assert "n/30 = 100.0" in result.reason


def test_correction_beyond_the_declared_error_is_refused():
    Q, P = _surface(0.04), _surface(0.03)
    # Declared exact pose, real error 2 mm: the bound is then the 1 mm tolerance.
    result = register(P + [0.0, 0.0, 2e-3], Q, None, RegistrationParams(), 0.0, 0.0, SPACING)
    assert not result.accepted and result.rule == "kinematic-bound", result.reason
    assert result.correction_m == pytest.approx(2e-3, abs=0.02e-3)  # found, then refused
    ok = register(P + [0.0, 0.0, 2e-3], Q, None, RegistrationParams(), 1e-3, 0.0, SPACING)
    assert ok.accepted, ok.reason


def test_a_weak_direction_cannot_overrule_the_kinematic_bound():
    Q, P = _surface(0.04), _surface(0.03, shift_m=SPACING / 2)
    NQ = estimate_normals(Q, 3 * SPACING, towards=UP)
    # Nominal error of 2.5 mm along the surface's least constrained direction (mostly x).
    c = P.mean(axis=0)
    r = np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))
    H = information_matrix(P, _normals_at(P, Q, NQ), c, r)
    weakest = np.linalg.eigh(H)[1][:, 0] * 2.5e-3
    R = Rotation.from_rotvec(weakest[:3] / r).as_matrix()
    E = make_T(R, c - R @ c + weakest[3:])
    # Declared 0.2 mm / 0.06 deg: the kinematic bound is 2.4 mm, below the 2.5 mm error.
    args = (transform_points(E, P), Q, NQ)
    kwargs = dict(pose_sigma_m=0.2e-3, pose_sigma_rad=1e-3, spacing_m=SPACING,
                  view_direction=UP)
    # Eigenvalue ratios are about 0.043, 0.053, 0.094, 0.49, 0.51, 1: with weak_factor 5 the
    # first (0.043 < 5 * 0.01) is weak, and no direction is weak with weak_factor 1.
    refused = register(*args, params=RegistrationParams(weak_factor=1.0), **kwargs)
    assert refused.rule == "kinematic-bound", refused.reason
    assert refused.correction_m > 2.4e-3  # the data alone would undo the whole error
    kept = register(*args, params=RegistrationParams(weak_factor=5.0), **kwargs)
    assert kept.accepted and kept.rule == "accepted-degenerate", kept.reason
    assert kept.frozen_axes == ("tx",) and "weak ones frozen" in kept.reason
    assert kept.correction_m < 0.5e-3  # the nominal pose kept along the weak direction


def test_normals_are_the_legacy_hybrid_search_normals():
    """The opt-in tensor normal estimation returns what open3d's legacy one (the default)
    does (same hybrid neighbourhoods): on a noisy bumpy surface and on a box's edges."""
    import open3d as o3d

    rng = np.random.default_rng(1)
    surface = _surface(0.02) + rng.normal(0.0, 1e-4, (1681, 3))
    box, d = _box_view(30.0, 40.0)
    for P, towards in ((surface, UP), (box, d)):
        radius = 3 * SPACING
        legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        legacy.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius, 30))
        reference = np.asarray(legacy.normals)
        N = estimate_normals(P, radius, 30, towards=towards, method="tensor")
        np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-9)
        assert (N @ towards >= 0).all()
        cos = np.abs(np.sum(N * reference, axis=1))
        assert np.degrees(np.arccos(np.clip(cos.min(), 0.0, 1.0))) < 1e-3


def test_normals_method_is_checked():
    with pytest.raises(ValueError, match="expected method in"):
        estimate_normals(np.zeros((5, 3)), 1e-3, method="knn")
    with pytest.raises(ValueError, match="normals_method"):
        RegistrationParams(normals_method="knn")


def test_pose_errors_hand_values():
    ring = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])
    T = make_T(None, [0.3, 0.2, 0.1])
    assert pose_errors(ring, make_T(None, [0.3, 0.2, 0.101]), T) == pytest.approx((1.0, 0.0))
    quarter = make_T(Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix())
    # a quarter turn moves each point of a 0.1 m ring by 0.1 * sqrt(2) m
    assert pose_errors(ring, T @ quarter, T) == pytest.approx((100 * np.sqrt(2), 90.0))


def test_information_matrix_of_a_plane_has_three_free_directions():
    plane = _surface(0.02, flat=True)
    H = information_matrix(plane, np.tile(UP, (len(plane), 1)), np.zeros(3), 0.02)
    # rows: ((p - c) x z) / r = (y, -x, 0) / r, then the normal (0, 0, 1)
    m2 = np.mean(plane[:, 0] ** 2) / 0.02 ** 2
    np.testing.assert_allclose(np.diag(H), [m2, m2, 0, 0, 0, 1], atol=1e-12)
    free = np.linalg.eigh(H)[1][:, :3]
    share = np.sum(free ** 2, axis=1)
    assert [a for a, s in zip(AXES, share, strict=True) if s > 0.5] == ["rz", "tx", "ty"]


def test_schedule_and_tolerance():
    params = RegistrationParams()
    assert params.tolerance(1e-3) == pytest.approx(1e-3)
    assert RegistrationParams(tolerance_m=2e-3).tolerance(1e-3) == 2e-3
    stages = params.schedule(1e-3, 5e-3)
    assert stages[0] == pytest.approx(10e-3) and stages[-1] == pytest.approx(1e-3)
    assert np.all(np.diff(stages) < 0)
    assert params.schedule(1e-3, 0.0)[0] == pytest.approx(3e-3)  # exact pose: 3 tolerances


@pytest.mark.parametrize("bad", [dict(method="icp"), dict(max_sigma=0.0), dict(n_stages=0),
                                 dict(tolerance_m=-1.0), dict(min_constrained=7),
                                 dict(min_eigen_ratio=float("nan")), dict(prior_weight=-0.01),
                                 dict(prior_weight=float("inf")), dict(prior_min_frozen=7),
                                 dict(prior_min_frozen=-1), dict(prior_min_frozen=1.5)])
def test_bad_params_are_refused(bad):
    with pytest.raises(ValueError, match="RegistrationParams"):
        RegistrationParams(**bad)


def test_bad_inputs():
    Q = _surface(0.01)
    with pytest.raises(ValueError, match="NaN"):
        register(np.vstack([Q[:10], [np.nan, 0, 0]]), Q)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        register(Q[:, :2], Q)
    with pytest.raises(ValueError, match="at least 3"):
        register(Q, Q[:2])
    with pytest.raises(ValueError, match="model_normals"):
        register(Q, Q, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="oriented model_normals"):
        register(Q, Q, view_direction=UP)
    with pytest.raises(ValueError, match="spacing_m"):
        register(Q, Q, spacing_m=0.0)
    with pytest.raises(ValueError, match="pose_sigma_m"):
        register(Q, Q, pose_sigma_m=-1.0)


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.ones((1, 3)), np.ones((50, 3))])
def test_empty_single_and_coincident_scans_are_rejected(points):
    result = register(points, _surface(0.01))
    assert not result.accepted and result.rule == "insufficient-data"
    assert "expected at least 3" in result.reason


def test_pose_inverse_is_consistent_with_correction():
    # The recovered pose is T_correction @ T_nominal: check against a sensor-frame scan.
    Q = _surface(0.04)
    T_true = sensor_pose_from_direction(UP, standoff=0.3)
    scan_sensor = transform_points(invert_T(T_true), _surface(0.03, shift_m=SPACING / 2))
    T_nominal = make_T(Rotation.from_rotvec([0.0, 0.008, -0.01]).as_matrix(),
                       [-1e-3, 1e-3, 0.5e-3]) @ T_true
    result = register(transform_points(T_nominal, scan_sensor), Q, None, RegistrationParams(),
                      1e-3, np.radians(0.6), SPACING)
    assert result.accepted, result.reason
    err_mm, err_deg = pose_errors(scan_sensor, result.T_correction @ T_nominal, T_true)
    assert err_mm < 0.02 and err_deg < 0.03


def _curved_overlap():
    """A curved surface seen twice, the second scan about 1 deg / 2 mm off: every direction
    fixed. Returns ``(P, E, args, kw)``: the scan, its nominal error, and the arguments of
    :func:`register`."""
    Q = _surface(0.04)
    P = _surface(0.03, shift_m=SPACING / 2)
    E = make_T(Rotation.from_rotvec(np.radians(1.0) * np.array([1, 2, 3]) / np.sqrt(14))
               .as_matrix(), [1.5e-3, -1e-3, 0.8e-3])
    NQ = estimate_normals(Q, 3 * SPACING, towards=UP)
    kw = dict(pose_sigma_m=1e-3, pose_sigma_rad=np.radians(0.6), spacing_m=SPACING,
              view_direction=UP)
    return P, E, (transform_points(E, P), Q, NQ), kw


def test_a_negligible_pose_prior_solves_as_open3d_does():
    # prior_weight > 0 moves the six-direction solve from open3d's ICP to the Gauss-Newton
    # solver; with a vanishing prior both land on the same pose.
    P, E, args, kw = _curved_overlap()
    a = register(*args, RegistrationParams(prior_weight=0.0), **kw)
    b = register(*args, RegistrationParams(prior_weight=1e-9, prior_min_frozen=0), **kw)
    assert a.accepted and b.accepted, (a.reason, b.reason)
    mm, deg = pose_errors(P, b.T_correction @ E, a.T_correction @ E)
    assert mm < 0.01 and deg < 0.01


def test_the_pose_prior_holds_a_sliding_rotation_near_the_nominal_pose():
    # The pebble's view 4 onto view 9 (scanner seed 0, 2 mm / 1 deg pose error): without a
    # prior ICP turns the scan ~9 deg along the smooth surface, past the 1 deg it was off;
    # the declared error as a prior keeps it within a few degrees (docs/registration.md).
    # Under the lenient rule, which accepts the slid registration; the strict default rejects
    # it as ``unresolved`` (checked at the end).
    from common.params import LENIENT_REGISTRATION
    from services.fusion.fusion import fuse_scan
    from services.scanner.scanner import Scanner

    scanner = Scanner("stone", pose_sigma_m=2e-3, pose_sigma_deg=1.0, seed=0)
    first, second = scanner.capture(9), scanner.capture(4)
    errors = {}
    for w in (0.0, 0.01):
        params = dataclasses.replace(LENIENT_REGISTRATION, prior_weight=w)
        state, _ = fuse_scan(None, first, params)
        _, report = fuse_scan(state, second, params)
        assert report.accepted, report.reason
        errors[w] = report.pose_error_deg
    assert errors[0.0] > 7.0
    assert errors[0.01] < 0.5 * errors[0.0]
    state, _ = fuse_scan(None, first, RegistrationParams())
    _, report = fuse_scan(state, second, RegistrationParams())
    assert not report.accepted and report.rule == "unresolved", report.reason


def test_the_default_prior_holds_degenerate_solves_only():
    # Since session 12 the declared pose error is a prior (0.001) on the solves that keep
    # directions at the nominal pose; a solve in all six directions is open3d's ICP as
    # before (to rounding: open3d's multithreaded sums differ by ~1e-17 between calls).
    _, _, args, kw = _curved_overlap()
    a = register(*args, RegistrationParams(), **kw)
    b = register(*args, RegistrationParams(prior_weight=0.0), **kw)
    assert RegistrationParams().prior_weight == 1e-3 and a.accepted and not a.frozen_axes
    np.testing.assert_allclose(a.T_correction, b.T_correction, rtol=0, atol=1e-12)
    # The pebble's view 8 onto view 1 (scanner seed 0): without the prior the degenerate
    # solve slides 175 deg and is turned down (kinematic-bound); with it the scan registers
    # within 1 mm / 1 deg of the truth.
    from services.fusion.fusion import fuse_scan
    from services.scanner.scanner import Scanner

    scanner = Scanner("stone", pose_sigma_m=2e-3, pose_sigma_deg=1.0, seed=0)
    first, second = scanner.capture(1), scanner.capture(8)
    outcome = {}
    for w in (0.0, 1e-3):
        params = dataclasses.replace(RegistrationParams(), prior_weight=w)
        state, _ = fuse_scan(None, first, params)
        outcome[w] = fuse_scan(state, second, params)[1]
    assert outcome[0.0].rule == "kinematic-bound", outcome[0.0].reason
    assert outcome[1e-3].rule == "accepted-degenerate", outcome[1e-3].reason
    assert outcome[1e-3].pose_error_mm < 1.0 and outcome[1e-3].pose_error_deg < 1.0
