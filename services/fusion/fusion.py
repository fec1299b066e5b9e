"""Fuse registered scans into one model, ``R = Q u T P`` (report section 3.3).

The first scan starts the model; its nominal world frame is the model frame. Each later scan
is registered onto the model from its nominal pose (:func:`register`); on acceptance its
points that pair with model points within the tolerance are dropped and the rest appended.
Every point carries the viewing direction it was seen from; a model point that a new scan
sees again adds that scan's direction to its own. Summing rather than averaging keeps every
view's weight equal (report Figure 3.2): the grasp planner only needs the sign of
``normal . view_dir``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from common.geometry import as_points, invert_T, max_extent, transform_points
from common.messages import FusedCloud, RegistrationReport, Scan
from common.params import RegistrationParams
from services.fusion.degeneracy import MIN_POINTS
from services.fusion.multiview import ViewRecord, refine_poses
from services.fusion.registration import (
    RegistrationResult,
    estimate_normals,
    pose_errors,
    register,
)

__all__ = ["FusionState", "fuse_scan", "refine", "rebuild", "to_report"]


@dataclass(frozen=True)
class FusionState:
    """The fused model after some scans. Arrays are not copied; do not modify them.

    Attributes
    ----------
    points : (n, 3) float64
        Model points in the model frame (the first scan's nominal world frame), metres.
    view_dirs : (n, 3) float64
        Sum of the unit viewing directions (object -> sensor) of the scans that saw each point.
    normals : (n, 3) float64
        Unit normals, oriented towards the sensor of the scan that added the point; estimated
        once from that scan's own neighbourhood.
    views : list of int
        View ids fused so far, in order.
    spacing_m : float
        Sampling spacing of the first scan, metres.
    T_truth_model : (4, 4) float64 or None
        Model frame -> true world frame, ``T_true_first @ inv(T_nominal_first)``; ``None``
        when the first scan carried no true pose. Used only to evaluate pose errors.
    records : tuple of services.fusion.multiview.ViewRecord
        Every fused view's scan, normals and current pose, for multi-view refinement.
    """

    points: np.ndarray
    view_dirs: np.ndarray
    normals: np.ndarray
    views: list[int]
    spacing_m: float
    T_truth_model: np.ndarray | None = None
    records: tuple = ()

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to_message(self, run_id: str, object_name: str,
                   registration: RegistrationReport | None = None,
                   stamp: float = 0.0) -> FusedCloud:
        """The :class:`common.messages.FusedCloud` of this state."""
        return FusedCloud(run_id=run_id, object=object_name, views=list(self.views),
                          points=self.points, view_dirs=self.view_dirs,
                          registration=registration, stamp=stamp)


def _check_pose(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"Scan.{name}: expected a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError(f"Scan.{name}: expected a rigid transform (orthonormal R, det +1, last "
                         f"row 0 0 0 1), got |R^T R - I| = {off:.2e}, det {np.linalg.det(R):.3f}")
    return T


def _check_scan(scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(scan, Scan):
        raise ValueError(f"fuse_scan: expected a common.messages.Scan, got "
                         f"{type(scan).__name__}")
    P = as_points(scan.points, "Scan.points")
    T = _check_pose(scan.T_world_sensor, "T_world_sensor")
    d = np.asarray(scan.view_direction, dtype=np.float64).reshape(-1)
    if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
        raise ValueError(f"Scan.view_direction: expected a finite non-zero (3,) vector, "
                         f"got {scan.view_direction!r}")
    for name in ("spacing_m", "pose_sigma_m", "pose_sigma_rad"):
        value = getattr(scan, name)
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
            raise ValueError(f"Scan.{name}: expected a finite number >= 0, got {value!r}")
    if scan.spacing_m <= 0:
        raise ValueError(f"Scan.spacing_m: expected metres > 0, got {scan.spacing_m!r}")
    if scan.T_world_sensor_true is not None:
        _check_pose(scan.T_world_sensor_true, "T_world_sensor_true")
    return P, T, d / np.linalg.norm(d)


def to_report(scan: Scan, result: RegistrationResult, T_nominal, T_truth_model=None,
              n_fused: int | None = None) -> RegistrationReport:
    """Turn a :class:`RegistrationResult` into the :class:`RegistrationReport` message.

    ``T_world_sensor`` is the recovered pose ``T_correction @ T_nominal`` (the estimate that
    was turned down when rejected). Pose errors are filled when the scan carries its true pose
    and ``T_truth_model`` anchors the model frame to the truth.
    """
    T_rec = result.T_correction @ T_nominal
    err_mm = err_deg = None
    if scan.T_world_sensor_true is not None and T_truth_model is not None \
            and np.asarray(scan.points).shape[0] > 0:
        err_mm, err_deg = pose_errors(scan.points, T_truth_model @ T_rec,
                                      scan.T_world_sensor_true)
    reason = result.reason
    if n_fused is not None:
        reason += (f"; {n_fused} points fused" if result.accepted
                   else f"; model unchanged at {n_fused} points")
    cond = result.condition_number
    return RegistrationReport(
        view_id=int(scan.view_id), accepted=bool(result.accepted), reason=reason,
        rule=result.rule, n_points=int(result.n_points),
        correspondences=int(result.correspondences),
        mean_error_mm=None if result.mean_error_m is None else result.mean_error_m * 1e3,
        fitness=float(result.fitness), T_world_sensor=T_rec,
        correction_mm=result.correction_m * 1e3,
        correction_deg=float(np.degrees(result.correction_rad)),
        condition_number=float(cond) if np.isfinite(cond) else None,
        pose_error_mm=err_mm, pose_error_deg=err_deg, elapsed_s=float(result.elapsed_s),
        n_fused=int(n_fused or 0), frozen_axes=[str(a) for a in (result.frozen_axes or ())])


def _first(scan: Scan, P, T, d, params: RegistrationParams, t0) -> tuple[FusionState,
                                                                          RegistrationReport]:
    tol = params.tolerance(scan.spacing_m)
    extent = max_extent(P)
    if len(P) < MIN_POINTS or extent <= tol:
        raise ValueError(f"fuse_scan: the first scan starts the model; expected at least "
                         f"{MIN_POINTS} points spanning more than {tol * 1e3:.3g} mm, got "
                         f"{len(P)} spanning {extent * 1e3:.3g} mm")
    X = transform_points(T, P)
    normals = estimate_normals(X, params.normal_radius_factor * scan.spacing_m,
                               params.normal_max_nn, towards=d, method=params.normals_method)
    T_truth = None
    if scan.T_world_sensor_true is not None:
        T_truth = np.asarray(scan.T_world_sensor_true, dtype=np.float64) @ invert_T(T)
    record = ViewRecord(int(scan.view_id), P, normals @ T[:3, :3], T, T[:3, :3].T @ d)
    state = FusionState(points=X, view_dirs=np.tile(d, (len(X), 1)), normals=normals,
                        views=[int(scan.view_id)], spacing_m=float(scan.spacing_m),
                        T_truth_model=T_truth, records=(record,))
    result = RegistrationResult(
        T_correction=np.eye(4), accepted=True, rule="first",
        reason=f"first scan starts the model ({len(X)} points)", n_points=len(X),
        correspondences=0, mean_error_m=None, fitness=0.0, correction_m=0.0,
        correction_rad=0.0, condition_number=float("inf"), eigenvalues=np.zeros(6),
        frozen_axes=(), corr_source_idx=np.zeros(0, np.int64),
        corr_target_idx=np.zeros(0, np.int64), tolerance_m=tol,
        elapsed_s=time.perf_counter() - t0)
    return state, to_report(scan, result, T, T_truth)


def fuse_scan(state: FusionState | None, scan: Scan, params: RegistrationParams | None = None
              ) -> tuple[FusionState, RegistrationReport]:
    """Register ``scan`` onto the model and fuse it: ``R = Q u T P`` minus paired points.

    Parameters
    ----------
    state : FusionState or None
        The model so far; ``None`` for the first scan, which starts the model (rule
        ``"first"``).
    scan : common.messages.Scan
        Points in the sensor frame with the nominal ``T_world_sensor``; its declared
        ``pose_sigma_m``/``pose_sigma_rad`` set the coarse search and the kinematic bound.
    params : RegistrationParams, optional

    Returns
    -------
    state : FusionState
        The new model, or ``state`` itself when the scan was rejected.
    report : common.messages.RegistrationReport
        Registration figures; its reason ends with the fused point count (report Table A.3),
        or the unchanged model size when rejected.

    Raises
    ------
    ValueError
        A malformed scan (not a Scan, wrong shapes, NaN, a non-rigid pose) or a first scan
        too small to start a model. A later scan that is empty, a single point or all one
        point is rejected with rule ``"insufficient-data"`` instead.
    """
    t0 = time.perf_counter()
    params = params or RegistrationParams()
    if state is not None and not isinstance(state, FusionState):
        raise ValueError(f"fuse_scan: expected a FusionState or None, got "
                         f"{type(state).__name__}")
    P, T, d = _check_scan(scan)
    if state is None:
        return _first(scan, P, T, d, params, t0)

    X = transform_points(T, P)
    scan_normals = (estimate_normals(X, params.normal_radius_factor * scan.spacing_m,
                                     params.normal_max_nn, towards=d,
                                     method=params.normals_method)
                    if len(X) >= MIN_POINTS else None)
    result = register(X, state.points, state.normals, params, float(scan.pose_sigma_m),
                      float(scan.pose_sigma_rad), float(scan.spacing_m), view_direction=d,
                      scan_normals=scan_normals)
    if not result.accepted:
        result = _with_elapsed(result, t0)
        return state, to_report(scan, result, T, state.T_truth_model, n_fused=len(state))

    R = result.T_correction[:3, :3]
    new_dir = R @ d
    keep = np.ones(len(X), dtype=bool)
    keep[result.corr_source_idx] = False
    view_dirs = state.view_dirs.copy()
    # Several scan points may pair with one model point; the scan saw it once.
    view_dirs[np.unique(result.corr_target_idx)] += new_dir
    added = transform_points(result.T_correction, X[keep])
    new_state = FusionState(
        points=np.vstack([state.points, added]),
        view_dirs=np.vstack([view_dirs, np.tile(new_dir, (len(added), 1))]),
        normals=np.vstack([state.normals, scan_normals[keep] @ R.T]),
        views=[*state.views, int(scan.view_id)], spacing_m=state.spacing_m,
        T_truth_model=state.T_truth_model,
        records=(*state.records, ViewRecord(int(scan.view_id), P, scan_normals @ T[:3, :3],
                                            result.T_correction @ T, T[:3, :3].T @ d)))
    if params.multiview_min_views and len(new_state.records) >= params.multiview_min_views:
        new_state = refine(new_state, params)
    result = _with_elapsed(result, t0)
    return new_state, to_report(scan, result, T, state.T_truth_model, n_fused=len(new_state))


def _with_elapsed(result: RegistrationResult, t0: float) -> RegistrationResult:
    """The result with ``elapsed_s`` covering normal estimation and fusion too."""
    return replace(result, elapsed_s=time.perf_counter() - t0)


def rebuild(state: FusionState, poses, tolerance_m: float) -> FusionState:
    """The model fused again from every view at ``poses`` (``T_model_sensor``, in the order
    of ``state.records``): the same ``R = Q u T P`` as :func:`fuse_scan`, with each view's
    points that lie within the tolerance of the model so far dropped and its direction added
    to those model points."""
    from scipy.spatial import cKDTree

    tol = float(tolerance_m)
    records = [replace(r, T_model_sensor=np.asarray(T, dtype=np.float64))
               for r, T in zip(state.records, poses, strict=True)]
    points, dirs, normals = [], [], []
    tree = None
    for r in records:
        R = r.T_model_sensor[:3, :3]
        X = transform_points(r.T_model_sensor, r.points_sensor)
        d = R @ r.direction_sensor
        keep = np.ones(len(X), dtype=bool)
        if tree is not None:
            dist, j = tree.query(X, distance_upper_bound=tol)
            paired = np.isfinite(dist)
            keep = ~paired
            all_dirs = np.vstack(dirs)
            all_dirs[np.unique(j[paired])] += d
            dirs = [all_dirs]
        points.append(X[keep])
        dirs.append(np.tile(d, (int(keep.sum()), 1)))
        normals.append(r.normals_sensor[keep] @ R.T)
        tree = cKDTree(np.vstack(points))
    return replace(state, points=np.vstack(points), view_dirs=np.vstack(dirs),
                   normals=np.vstack(normals), records=tuple(records))


def refine(state: FusionState, params: RegistrationParams | None = None) -> FusionState:
    """All views' poses refined together (:func:`services.fusion.multiview.refine_poses`),
    the model rebuilt from them (:func:`rebuild`). The first view stays where it is."""
    params = params or RegistrationParams()
    if len(state.records) < 2:
        return state
    tol = params.tolerance(state.spacing_m)
    poses, _ = refine_poses(state.records, tol, 1.0 / params.min_overlap_divisor,
                            params.max_iterations, params.min_eigen_ratio,
                            robust_k=params.multiview_robust_k)
    return rebuild(state, poses, tol)
