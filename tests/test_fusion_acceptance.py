"""The acceptance evidence on real bunny scan pairs (issue 12): a weakly constrained small
overlap is resolved when six-direction solves from several starts agree, rejected as
``unresolved`` when they do not, and as ``weak`` when it fixes every direction only barely;
multi-view refinement pulls a displaced view back."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.geometry import make_T, perturb_pose, transform_points
from common.params import STRICT_REGISTRATION, RegistrationParams
from services.bench.acceptance import SIGMA_M, SIGMA_RAD, VOXEL_M, _scan, bunny_scans
from services.fusion.evidence import DepthImage, free_space_violations, pose_spread
from services.fusion.fusion import fuse_scan, refine
from services.fusion.registration import pose_errors

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def scans(data_dir):
    return bunny_scans()


def _pair(scans, a, b, seed, params=None):
    (Pa, Ta), (Pb, Tb) = scans[a], scans[b]
    state, _ = fuse_scan(None, _scan(a, Pa, Ta, Ta, 0, VOXEL_M, SIGMA_M, SIGMA_RAD), params)
    Tn = perturb_pose(Tb, np.random.default_rng(seed), SIGMA_M, SIGMA_RAD)
    return fuse_scan(state, _scan(b, Pb, Tn, Tb, 1, VOXEL_M, SIGMA_M, SIGMA_RAD), params)[1]


def test_weak_overlap_resolved_by_agreeing_solves(scans):
    # Before issue 12 this start was accepted-degenerate 2.06 mm / 3.42 deg off the pose file.
    report = _pair(scans, "bun180", "top3", 3, STRICT_REGISTRATION)
    assert report.accepted and report.rule == "accepted", report.reason
    assert "resolved" in report.reason
    assert report.pose_error_mm < 1.0 and report.pose_error_deg < 1.0
    # without the resolution the same scan keeps its wrong degenerate answer or is refused
    off = _pair(scans, "bun180", "top3", 3, replace(STRICT_REGISTRATION, resolve_starts=0))
    assert not (off.accepted and off.pose_error_mm < 1.0 and off.pose_error_deg < 1.0)


def test_unresolved_weak_overlap_is_rejected(scans):
    # Before issue 12: accepted-degenerate at 3.79 mm / 3.19 deg.
    report = _pair(scans, "chin", "ear_back", 3, STRICT_REGISTRATION)
    assert not report.accepted
    assert report.rule == "unresolved", report.reason


def test_a_barely_fixed_small_overlap_is_weak(scans):
    # chin + top3 share 7 % of the scan; every start converges 0.98-1.05 mm / 0.6-0.7 deg off
    # the pose file, and seed 1 was the strict rule's one wrong acceptance (1.05 mm).
    report = _pair(scans, "chin", "top3", 1, STRICT_REGISTRATION)
    assert report.rule == "weak" and not report.accepted, report.reason
    assert "per scan point" in report.reason and "5.00e-04" in report.reason
    off = _pair(scans, "chin", "top3", 1, replace(STRICT_REGISTRATION,
                                                  min_weakest_information=0.0))
    assert off.accepted and off.pose_error_mm > 1.0, off.reason
    # a small overlap that fixes its directions well is still accepted (0.72-0.78 mm off)
    kept = _pair(scans, "bun315", "top2", 1, STRICT_REGISTRATION)
    assert kept.accepted and kept.pose_error_mm < 1.0, kept.reason


def test_free_space_flags_a_scan_pushed_in_front_of_the_model(scans):
    P, T = scans["bun000"]
    image = DepthImage.from_points(P, T, 2e-3)
    X = transform_points(T, P)
    front, _ = free_space_violations(X, None, image, 2e-3)
    assert front.mean() < 0.01  # a view does not contradict itself
    moved = X + 5e-3 * T[:3, 2]  # 5 mm towards the sensor: in space it saw as empty
    front, _ = free_space_violations(moved, None, image, 2e-3)
    assert front.mean() > 0.4  # measured 0.53: on steep slopes a 3 x 3 neighbour is nearer


def test_pose_spread_is_the_rms_displacement():
    P = np.random.default_rng(0).normal(size=(100, 3))
    assert pose_spread(P, [np.eye(4), make_T(np.eye(3), [3e-3, 0, 0])]) == pytest.approx(3e-3)


@pytest.mark.parametrize("robust_k", [1.0, 0.0])
def test_multiview_refinement_pulls_a_displaced_view_back(scans, robust_k):
    # with the robust edges (the default) and with plain least squares: a 1.5 mm error is
    # beyond the Tukey k of one tolerance, so the plain coarse pass must absorb it first
    names = ("bun000", "bun045", "bun315")
    state = None
    for k, name in enumerate(names):
        P, T = scans[name]
        state, report = fuse_scan(state, _scan(name, P, T, T, k, VOXEL_M, SIGMA_M, SIGMA_RAD))
        assert report.accepted
    # displace the last view by 1.5 mm along x, as a bad chain would
    bad = state.records[2]
    shifted = replace(bad, T_model_sensor=make_T(np.eye(3), [1.5e-3, 0, 0]) @ bad.T_model_sensor)
    state = replace(state, records=(*state.records[:2], shifted))
    before = pose_errors(bad.points_sensor, shifted.T_model_sensor, scans["bun315"][1])[0]
    refined = refine(state, replace(RegistrationParams(), multiview_robust_k=robust_k))
    after = pose_errors(bad.points_sensor, refined.records[2].T_model_sensor,
                        scans["bun315"][1])[0]
    assert before == pytest.approx(1.5, abs=0.1)
    assert after < 0.5, after
    np.testing.assert_allclose(refined.records[0].T_model_sensor,
                               state.records[0].T_model_sensor, atol=1e-9)  # anchored
    assert abs(len(refined) - len(state)) < 0.1 * len(state)


def test_robust_edges_refuse_a_negative_or_infinite_k():
    for bad in (-1.0, float("inf"), float("nan"), True):
        with pytest.raises(ValueError, match="multiview_robust_k"):
            RegistrationParams(multiview_robust_k=bad)
    from services.fusion.multiview import ViewRecord, refine_poses

    view = ViewRecord(0, np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)), np.eye(4),
                      np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="robust_k >= 0"):
        refine_poses([view, view], 1e-3, robust_k=-0.5)
