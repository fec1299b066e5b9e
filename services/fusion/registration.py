"""Register one range scan onto the fused model: partial-overlap ICP with rejection rules.

The report (sections 3.2 and 3.4) registers a new scan ``P`` onto the model ``Q`` with ICP
from a good initial pose, pairs only points closer than a tolerance equal to the sampling
spacing, and treats a scan that shares fewer than ``n / 30`` points with the model as
*distinct*. Here the initial pose is the robot's nominal sensor pose, so ICP runs
coarse-to-fine: the first maximum pair distance covers the declared pose error, the last is
the tolerance.

Point-to-plane is used, chosen by measurement (``docs/registration.md``): on bun000 + bun045
it lands 0.09 mm / 0.09 deg from the recorded pose where point-to-point stops 0.3-0.4 mm /
0.26-0.39 deg away, on block views that share two faces its rotation error is 0.03-0.08 deg
against 0.08-0.55 deg, and it converges in fewer iterations (a third of the time). Its
information matrix also tells when the overlap cannot fix the pose (a single shared plane
lets the scan slide), which point-to-point hides behind nearest-neighbour artefacts.

Rules, each named in :attr:`RegistrationResult.rule`:

``"distinct"`` (rejected)
    fewer than ``n / min_overlap_divisor`` pairs within the tolerance, the report's rule.
    Given the scan's viewing direction, only model surface facing the new sensor is matched,
    so front and back views of an object are distinct however far ICP could drag them.
``"ill-conditioned"`` (rejected)
    fewer than ``min_constrained`` (3) of the six pose directions are constrained.
``"kinematic-bound"`` (rejected)
    the correction moves the scan centroid, or turns the scan, further than ``max_sigma``
    declared standard deviations of the pose error allow: the robot knows roughly where its
    sensor was.
``"accepted-degenerate"``
    some directions are unconstrained (two box views that share only the top face leave x, y
    and yaw free). The scan is registered from its nominal pose with every update projected
    onto the constrained eigen-directions (degeneracy-aware ICP, Zhang, Kaess & Singh 2016,
    "solution remapping"), so the nominal pose is kept where the data say nothing;
    ``frozen_axes`` names those directions. Weakly constrained directions (eigenvalue
    ratio below ``weak_factor * min_eigen_ratio``) may refine the nominal pose, but if the
    result breaks the kinematic bound they are frozen too and the scan registered again.
``"accepted"``, and ``"insufficient-data"`` (rejected) for scans of under 3 distinct points.

The degeneracy analysis behind ``"ill-conditioned"`` and ``"accepted-degenerate"`` (the
information matrix, its eigen-directions and the constrained Gauss-Newton solver) lives in
:mod:`services.fusion.degeneracy` (:data:`~services.fusion.degeneracy.AXES`,
:func:`~services.fusion.degeneracy.information_matrix`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from common.geometry import (
    as_points,
    invert_T,
    make_T,
    max_extent,
    rotation_angle,
    transform_points,
)
from common.params import NORMALS_METHODS, RegistrationParams
from services.fusion.degeneracy import (
    MIN_POINTS,
    Conditioning,
    conditioning,
    constrained_icp,
    frozen_axes,
    pairs_at,
)
from services.fusion.evidence import pose_spread

__all__ = [
    "RULES",
    "RegistrationResult",
    "register",
    "estimate_normals",
    "pose_errors",
]

RULES = ("accepted", "accepted-degenerate", "distinct", "ill-conditioned", "kinematic-bound",
         "unresolved", "weak", "insufficient-data")
#: Pairs whose normals differ by more than 45 deg are not the same surface (cos 45 deg).
_NORMALS_AGREE = np.sqrt(0.5)

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)




@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of :func:`register`.

    Attributes
    ----------
    T_correction : (4, 4) float64
        World -> world correction of the nominally placed scan: the recovered pose is
        ``T_correction @ T_world_sensor_nominal``. When rejected it is the estimate that was
        turned down (identity if ICP never ran); apply it only if ``accepted``.
    accepted : bool
    rule : str
        One of :data:`RULES`.
    reason : str
        The decision with the figures behind it.
    n_points : int
        Points in the scan.
    correspondences : int
        Scan points within the tolerance of a model point at the final pose.
    mean_error_m : float or None
        Mean distance of those pairs, metres (report Table A.2, there in mm).
    fitness : float
        ``correspondences / n_points``.
    correction_m : float
        Displacement of the scan centroid by ``T_correction``, metres.
    correction_rad : float
        Rotation angle of ``T_correction``, radians.
    condition_number : float
        Largest over smallest eigenvalue of the scaled information matrix (inf if singular).
    eigenvalues : (6,) float64
        Its eigenvalues, ascending, over the largest (zeros when not computed).
    frozen_axes : tuple of str
        Directions of :data:`AXES` kept at the nominal pose (mostly inside the frozen
        subspace); empty unless degenerate.
    corr_source_idx, corr_target_idx : (k,) int64
        Final pairs at the tolerance: scan row -> model row.
    tolerance_m : float
    elapsed_s : float
    stages_m : (s,) float64
        Maximum pair distance of each stage, metres.
    """

    T_correction: np.ndarray
    accepted: bool
    rule: str
    reason: str
    n_points: int
    correspondences: int
    mean_error_m: float | None
    fitness: float
    correction_m: float
    correction_rad: float
    condition_number: float
    eigenvalues: np.ndarray
    frozen_axes: tuple[str, ...]
    corr_source_idx: np.ndarray
    corr_target_idx: np.ndarray
    tolerance_m: float
    elapsed_s: float
    stages_m: np.ndarray = field(default_factory=lambda: np.zeros(0))


def estimate_normals(points, radius_m: float, max_nn: int = 30, towards=None,
                     method: str = "tensor") -> np.ndarray:
    """Unit surface normals from local plane fits (open3d).

    Each normal is the least-variance direction of the point's ``max_nn`` nearest neighbours
    within ``radius_m`` (open3d's hybrid search). ``method``: ``"tensor"`` (the default, as
    ``RegistrationParams.normals_method``'s since session 10,
    ``open3d.t.geometry.PointCloud.estimate_normals``) or ``"legacy"``
    (``open3d.geometry.PointCloud.estimate_normals``): the same neighbourhoods and normals to
    1e-10, the tensor code in two thirds of the time on the bunny scans (``docs/registration.md``,
    "Normals"); the last bits differ, and with them borderline decisions downstream, so the
    figures of sessions 1-9 reproduce with ``legacy``. A k-nearest search without the
    radius (small_gicp) was measured and rejected: its normals differ at silhouettes and
    depth jumps, and the strict acceptance then took 9 wrong bunny registrations instead of 1.

    Parameters
    ----------
    points : (n, 3) float64
        Metres.
    radius_m : float
        Neighbourhood radius, metres.
    max_nn : int
        Most neighbours per fit.
    towards : (3,) float64, optional
        Flip normals to a positive dot product with this direction (object -> sensor).
    method : str
        One of :data:`common.params.NORMALS_METHODS`.

    Returns
    -------
    (n, 3) float64
    """
    if method not in NORMALS_METHODS:
        raise ValueError(f"estimate_normals: expected method in {NORMALS_METHODS}, "
                         f"got {method!r}")
    P = as_points(points)
    if P.shape[0] == 0:
        return np.zeros((0, 3))
    if method == "tensor":
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(P))
        cloud.estimate_normals(max_nn=int(max_nn), radius=float(radius_m))
        N = cloud.point.normals.numpy().astype(np.float64, copy=True)
    else:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_m),
                                                                  max_nn=int(max_nn)))
        N = np.asarray(pcd.normals).copy()
    if towards is not None:
        N[N @ np.asarray(towards, dtype=np.float64) < 0] *= -1.0
    return N


def pose_errors(points_sensor, T_recovered, T_true) -> tuple[float, float]:
    """RMS point displacement (mm) and rotation angle (deg) between two sensor poses.

    Parameters
    ----------
    points_sensor : (n, 3) float64
        The scan in its sensor frame, metres.
    T_recovered, T_true : (4, 4) float64
        ``T_world_sensor`` as registered and as it really was.

    Returns
    -------
    pose_error_mm : float
        RMS over the points of ``|T_recovered p - T_true p|``, millimetres.
    pose_error_deg : float
        Angle of ``R_recovered R_true^T``, degrees.
    """
    P = as_points(points_sensor, "points_sensor", allow_empty=False)
    Ta, Tb = np.asarray(T_recovered, dtype=np.float64), np.asarray(T_true, dtype=np.float64)
    d = transform_points(Ta, P) - transform_points(Tb, P)
    rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return rms * 1e3, float(np.degrees(rotation_angle(Ta[:3, :3] @ Tb[:3, :3].T)))


# --- ICP -------------------------------------------------------------------------------


def _cloud(points, normals=None):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _icp_open3d(coarse, full, stages, params: RegistrationParams, init=None):
    """Coarse-to-fine open3d ICP on (source, target) cloud pairs; returns (T, final pairs).

    The coarse stages only bring the scan within the next stage's reach, so they run on the
    thinned ``coarse`` clouds; the last stage, at the tolerance, on the ``full`` ones.
    ``init`` (4, 4) is the starting correction (identity: the nominal pose).
    """
    reg = o3d.pipelines.registration
    if params.method == "point_to_plane":
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint()
    criteria = reg.ICPConvergenceCriteria(params.convergence, params.convergence,
                                          params.max_iterations)
    T = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    for d in stages[:-1]:
        T = np.asarray(reg.registration_icp(*coarse, float(d), T, estimation,
                                            criteria).transformation).copy()
    result = reg.registration_icp(*full, float(stages[-1]), T, estimation, criteria)
    # open3d reports the pairs of the last stage at the final pose
    return (np.asarray(result.transformation).copy(),
            np.asarray(result.correspondence_set, dtype=np.int64).reshape(-1, 2))


# --- the steps of register() ---------------------------------------------------------
#
# register() reads like the report's rules: check the inputs and set up the problem, take a
# first look at the overlap, solve, settle, hold the correction to the kinematic bound,
# decide. Every step takes the one :class:`_Problem` record; a rule that rejects the scan
# raises :class:`_Rejected` with the figures behind it, which register() turns into the
# result.


class _Rejected(Exception):
    """A rule turned the scan down: ``values`` are the result's fields but ``elapsed_s``."""

    def __init__(self, rule: str, reason: str, n: int, tol: float, **extra):
        super().__init__(reason)
        empty = np.zeros(0, dtype=np.int64)
        self.values = dict(T_correction=np.eye(4), accepted=False, rule=rule, reason=reason,
                           n_points=n, correspondences=0, mean_error_m=None, fitness=0.0,
                           correction_m=0.0, correction_rad=0.0,
                           condition_number=float("inf"), eigenvalues=np.zeros(6),
                           frozen_axes=(), corr_source_idx=empty, corr_target_idx=empty,
                           tolerance_m=tol)
        self.values.update(extra)


@dataclass(frozen=True)
class _Problem:
    """One registration's checked inputs and settings, passed to every step.

    Attributes
    ----------
    P : (n, 3) float64
        The scan placed by its nominal pose, metres.
    Q, normals : (m', 3) float64
        The model points that can be matched (facing the new sensor when its viewing
        direction is known) and their unit normals.
    index : (m',) int64
        Their rows in the full model.
    scan_normals : (n, 3) float64 or None
    params : RegistrationParams
    tol : float
        Pair tolerance, metres.
    stages : (s,) float64
        Maximum pair distance of each coarse-to-fine stage, metres.
    need : float
        Fewest pairs not to be ``distinct``: ``max(n / min_overlap_divisor, 3)``.
    centroid : (3,) float64
        Centroid of the scan, metres.
    pose_sigma_m, pose_sigma_rad : float
        The declared pose error.
    strides : (2,) int
        Stride of the thinned scan and model of the coarse stages.
    coarse, full : (2,) tuple of open3d.geometry.PointCloud
        (scan, model) clouds, thinned and complete.
    """

    P: np.ndarray
    Q: np.ndarray
    normals: np.ndarray
    index: np.ndarray
    scan_normals: np.ndarray | None
    params: RegistrationParams
    tol: float
    stages: np.ndarray
    need: float
    centroid: np.ndarray
    pose_sigma_m: float
    pose_sigma_rad: float
    strides: tuple[int, int]
    coarse: tuple
    full: tuple

    @property
    def n(self) -> int:
        return int(self.P.shape[0])

    def distinct(self, k: int, T, where: str) -> _Rejected:
        """The report's rule: fewer than n/30 pairs ``where``."""
        return _Rejected("distinct", f"{k} pairs within {where}, fewer than "
                         f"n/{self.params.min_overlap_divisor:g} = {self.need:.1f} (n = "
                         f"{self.n}): the scan shares too little with the model", self.n,
                         self.tol, correspondences=k, fitness=k / self.n, T_correction=T,
                         stages_m=self.stages)

    def ill_conditioned(self, cond: Conditioning, mask, k: int, T) -> _Rejected:
        """Fewer than ``min_constrained`` pose directions are constrained."""
        p = self.params
        return _Rejected("ill-conditioned",
                         f"only {int(mask.sum())} of 6 pose directions constrained (eigenvalue "
                         f"ratios {np.array2string(cond.rel, precision=3)}; need "
                         f"{p.min_constrained} >= {p.min_eigen_ratio:g})", self.n, self.tol,
                         correspondences=k, fitness=k / self.n, T_correction=T,
                         condition_number=cond.condition_number, eigenvalues=cond.rel,
                         frozen_axes=frozen_axes(cond.vectors[:, ~mask]),
                         stages_m=self.stages)


@dataclass(frozen=True)
class _Fit:
    """A settled registration: the correction, its pairs and what they constrain.

    Attributes
    ----------
    T : (4, 4) float64
        The correction.
    pairs : (k, 2) int64
        Scan row -> row of ``_Problem.Q`` within the tolerance at ``T``.
    cond : Conditioning
        Of those pairs.
    free : (6, f) float64
        Directions kept at the nominal pose.
    moved, turned : float
        Centroid displacement (metres) and rotation angle (radians) of ``T``.
    within : bool
        Whether both lie within the kinematic bound.
    bound : str
        The bound, as text.
    """

    T: np.ndarray
    pairs: np.ndarray
    cond: Conditioning
    free: np.ndarray
    moved: float
    turned: float
    within: bool
    bound: str


def _checked(name, value, shape):
    arr = as_points(value, name)
    if arr.shape != shape:
        raise ValueError(f"register: expected {name} of shape {shape}, got {arr.shape}")
    return arr


def _set_up(points_world_nominal, model_points, model_normals, params: RegistrationParams,
            pose_sigma_m, pose_sigma_rad, spacing_m, view_direction, scan_normals) -> _Problem:
    """Check the inputs (ValueError) and the scan (``insufficient-data``), keep the model
    surface the new sensor can have seen (``distinct`` if none), build the schedule."""
    P = as_points(points_world_nominal, "points_world_nominal")
    Q = as_points(model_points, "model_points")
    for name, value in (("pose_sigma_m", pose_sigma_m), ("pose_sigma_rad", pose_sigma_rad)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"register: expected {name} finite and >= 0, got {value!r}")
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"register: expected spacing_m > 0 metres, got {spacing_m!r}")
    if Q.shape[0] < MIN_POINTS:
        raise ValueError(f"register: expected a model of at least {MIN_POINTS} points, "
                         f"got {Q.shape[0]}")
    normals = (None if model_normals is None
               else _checked("model_normals", model_normals, Q.shape))
    Ns = None if scan_normals is None else _checked("scan_normals", scan_normals, P.shape)
    if view_direction is not None:
        if normals is None:
            raise ValueError("register: view_direction needs oriented model_normals, got None")
        d = np.asarray(view_direction, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
            raise ValueError(f"register: expected view_direction as a finite non-zero (3,) "
                             f"vector, got {view_direction!r}")
    tol = params.tolerance(spacing_m)
    n = P.shape[0]
    extent = max_extent(P)
    if n < MIN_POINTS or extent <= tol:
        raise _Rejected("insufficient-data",
                        f"scan has {n} point(s) spanning {extent * 1e3:.3g} mm; expected at "
                        f"least {MIN_POINTS} spanning more than the {tol * 1e3:.3g} mm "
                        f"tolerance", n, tol)
    if normals is None:
        normals = estimate_normals(Q, params.normal_radius_factor * spacing_m,
                                   params.normal_max_nn, method=params.normals_method)

    index = np.arange(Q.shape[0])
    if view_direction is not None:
        index = np.flatnonzero(normals @ (d / np.linalg.norm(d)) >= params.min_facing)
        if index.size < MIN_POINTS:
            raise _Rejected("distinct", f"only {index.size} model point(s) face the new "
                            f"sensor (cosine >= {params.min_facing:g}): the views share no "
                            f"surface", n, tol)
        Q, normals = Q[index], normals[index]

    lever = float(np.sqrt(np.mean(np.sum(P * P, axis=1))))
    stages = params.schedule(tol, np.sqrt(3.0) * (pose_sigma_m + pose_sigma_rad * lever))
    # Scans are stored in raster order, so a stride thins them evenly.
    sp, sq = (max(1, -(-len(X) // params.coarse_points)) for X in (P, Q))
    full = (_cloud(P), _cloud(Q, normals))
    coarse = full if sp == sq == 1 else (_cloud(P[::sp]), _cloud(Q[::sq], normals[::sq]))
    return _Problem(P=P, Q=Q, normals=normals, index=index, scan_normals=Ns, params=params,
                    tol=tol, stages=stages, need=max(n / params.min_overlap_divisor, MIN_POINTS),
                    centroid=P.mean(axis=0), pose_sigma_m=float(pose_sigma_m),
                    pose_sigma_rad=float(pose_sigma_rad), strides=(sp, sq), coarse=coarse,
                    full=full)


def _first_look(pb: _Problem) -> Conditioning:
    """Which directions can the overlap fix? Decided before ICP, at the nominal pose: an
    unconstrained point-to-plane solve on a degenerate overlap slides without bound.

    Rejects ``distinct`` (fewer than n/30 pairs within the first stage's distance, counted
    on the thinned clouds; with scan normals, only pairs whose normals agree within 45 deg)
    and ``ill-conditioned``.
    """
    sp, sq = pb.strides
    where = f"{pb.stages[0] * 1e3:.3g} mm at the nominal pose"
    pairs = np.asarray(o3d.pipelines.registration.evaluate_registration(
        *pb.coarse, float(pb.stages[0]), np.eye(4)).correspondence_set,
        dtype=np.int64).reshape(-1, 2) * [sp, sq]
    if len(pairs) * sp < pb.need:
        raise pb.distinct(len(pairs) * sp, np.eye(4), f"{where} (counted on a subset)")
    if pb.scan_normals is not None:
        agree = np.abs(np.sum(pb.scan_normals[pairs[:, 0]] * pb.normals[pairs[:, 1]], axis=1))
        pairs = pairs[agree >= _NORMALS_AGREE]
        if len(pairs) * sp < pb.need:
            raise pb.distinct(len(pairs) * sp, np.eye(4),
                              f"{where} with normals agreeing within 45 deg (counted on a "
                              f"subset)")
    cond = conditioning(pb.P, pairs, pb.normals, pb.tol)
    mask = cond.constrained(pb.params.min_eigen_ratio)
    if mask.sum() < pb.params.min_constrained:
        raise pb.ill_conditioned(cond, mask, len(pairs) * sp, np.eye(4))
    return cond


def _solve(pb: _Problem, basis, centre0, radius) -> tuple[np.ndarray, np.ndarray]:
    """Register from the nominal pose moving only in ``span(basis)``: (T, pairs).

    All six directions: open3d ICP. Fewer, or with the pose prior (``prior_weight``, on
    solves that keep at least ``prior_min_frozen`` directions at the nominal pose):
    degeneracy-aware Gauss-Newton ICP (:func:`~services.fusion.degeneracy.constrained_icp`)
    about ``centre0``.
    """
    prior = (_prior(pb, radius) if 6 - basis.shape[1] >= pb.params.prior_min_frozen
             else None)
    if basis.shape[1] == 6 and prior is None:
        return _icp_open3d(pb.coarse, pb.full, pb.stages, pb.params)
    T, tree = constrained_icp(pb.P, pb.Q, pb.normals, pb.stages, basis, centre0, radius,
                              pb.tol, pb.params, pb.strides, prior=prior)
    return T, pairs_at(T, pb.P, tree, pb.tol)


def _prior(pb: _Problem, radius: float) -> np.ndarray | None:
    """Per-pair information of the pose prior (``RegistrationParams.prior_weight``) in the
    solver's coordinates (``radius`` x rotation vector, translation), from the declared pose
    error: ``prior_weight * tol^2 / sigma^2`` with sigma ``pose_sigma_rad * radius`` for the
    rotations and ``pose_sigma_m + pose_sigma_rad * |centroid|`` (as the kinematic bound)
    for the translations. ``None``: no prior (off, or a declared exact pose)."""
    w = pb.params.prior_weight
    s_rot = pb.pose_sigma_rad * radius
    s_t = pb.pose_sigma_m + pb.pose_sigma_rad * float(np.linalg.norm(pb.centroid))
    if w <= 0 or s_rot <= 0 or s_t <= 0:
        return None
    return w * pb.tol ** 2 * np.array([1 / s_rot ** 2] * 3 + [1 / s_t ** 2] * 3)


def _correction(pb: _Problem, T, cond: Conditioning) -> tuple[float, float, bool, str]:
    """(moved, turned, within the kinematic bound, bound text) of a correction."""
    k = pb.params.max_sigma * np.sqrt(3.0)
    c = pb.centroid
    moved = float(np.linalg.norm(transform_points(T, c[None])[0] - c))
    turned = rotation_angle(T)
    # The tolerance terms are floors: ICP moves a scan that much even from an exact pose.
    max_moved = k * (pb.pose_sigma_m + pb.pose_sigma_rad * float(np.linalg.norm(c))) + pb.tol
    max_turned = k * pb.pose_sigma_rad + pb.tol / cond.radius
    bound = f"{max_moved * 1e3:.2f} mm / {np.degrees(max_turned):.2f} deg"
    return moved, turned, moved <= max_moved and turned <= max_turned, bound


def _settle(pb: _Problem, cond0: Conditioning, mask0) -> _Fit:
    """Solve in the directions ``mask0`` of ``cond0`` constrains, then check the converged
    pairs: ``distinct`` / ``ill-conditioned`` as at the first look; while they leave more
    directions free than were frozen (pairs across an edge can fake a constraint), freeze
    those too and solve again from the nominal pose (at most 3 times)."""
    p = pb.params
    T, pairs = _solve(pb, cond0.vectors[:, mask0], cond0.centre, cond0.radius)
    free = cond0.vectors[:, ~mask0]
    for attempt in range(4):
        if len(pairs) < pb.need:
            raise pb.distinct(len(pairs), T, f"the {pb.tol * 1e3:.3g} mm tolerance")
        cond = conditioning(transform_points(T, pb.P), pairs, pb.normals, pb.tol)
        mask = cond.constrained(p.min_eigen_ratio)
        if mask.sum() < p.min_constrained:
            raise pb.ill_conditioned(cond, mask, len(pairs), T)
        if (~mask).sum() <= free.shape[1] or attempt == 3:
            break
        free = cond.vectors[:, ~mask]
        T, pairs = _solve(pb, cond.vectors[:, mask],
                          transform_points(invert_T(T), cond.centre[None])[0], cond.radius)
    return _Fit(T, pairs, cond, free, *_correction(pb, T, cond))


def _freeze_weak(pb: _Problem, cond0: Conditioning, fit: _Fit) -> tuple[_Fit, str]:
    """A weak constraint may refine the nominal pose within the kinematic error but not
    overrule it (ICP escapes an edge's hold by losing the pairs that felt it): when the fit
    breaks the bound, settle again with the weak directions frozen too, and keep that if it
    is within. Returns the fit and a note for the reason ("" if unchanged)."""
    p = pb.params
    mask0 = cond0.constrained(p.min_eigen_ratio)
    strong = mask0 & (cond0.rel >= p.weak_factor * p.min_eigen_ratio)
    if fit.within or not (mask0 & ~strong).any() or strong.sum() < p.min_constrained:
        return fit, ""
    try:
        retry = _settle(pb, cond0, strong)
    except _Rejected:
        return fit, ""
    if not retry.within:
        return fit, ""
    return retry, (f" (weak ones frozen: with them the correction was "
                   f"{fit.moved * 1e3:.2f} mm / {np.degrees(fit.turned):.2f} deg, beyond the "
                   f"kinematic bound {fit.bound})")

def _start(rng, pb: _Problem) -> np.ndarray:
    """A start perturbed by the declared pose error (rotation about the scan centroid)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(0.0, pb.pose_sigma_rad, 3)).as_matrix()
    c = pb.centroid
    return make_T(R, c - R @ c + rng.normal(0.0, pb.pose_sigma_m, 3))


def _resolve(pb: _Problem, fit: _Fit) -> tuple[_Fit, str]:
    """Directions the overlap leaves free or weak: can the data fix them after all?

    Register in all six directions (open3d ICP) from the nominal pose and from
    ``resolve_starts`` starts perturbed by the declared pose error. A pose the data fix does
    not depend on the start: if every solve keeps ``n/30`` pairs, stays within the kinematic
    bound and lands within ``agree_factor`` tolerances (RMS over the scan) of the others,
    the nominal solve replaces ``fit`` with nothing frozen. Returns (fit, note for the
    reason).
    """
    p = pb.params
    if not fit.free.shape[1] or p.resolve_starts == 0:
        return fit, ""
    rng = np.random.default_rng(p.resolve_seed)
    starts = [np.eye(4)] + [_start(rng, pb) for _ in range(p.resolve_starts)]
    solves = [_icp_open3d(pb.coarse, pb.full, pb.stages, p, init=S) for S in starts]
    names = ", ".join(frozen_axes(fit.free))
    few = min(len(pairs) for _, pairs in solves)
    if few < pb.need:
        return fit, f"; six-direction solves lose the overlap ({few} pairs), {names} not resolved"
    spread = pose_spread(pb.P, [T for T, _ in solves])
    if spread > p.agree_factor * pb.tol:
        return fit, (f"; six-direction solves from {len(starts)} starts disagree by "
                     f"{spread * 1e3:.2f} mm RMS (> {p.agree_factor * pb.tol * 1e3:.2f} mm), "
                     f"{names} not resolved")
    for T, pairs in solves:
        cond = conditioning(transform_points(T, pb.P), pairs, pb.normals, pb.tol)
        if not _correction(pb, T, cond)[2]:
            return fit, (f"; a six-direction solve breaks the kinematic bound, {names} not "
                         f"resolved")
        # Starts that all slide to the same end of an edge agree too: the pairs where they
        # stop must fix every direction.
        if not cond.constrained(p.free_eigen_ratio).all():
            return fit, (f"; six-direction solves agree but their pairs leave "
                         f"{int((~cond.constrained(p.free_eigen_ratio)).sum())} direction(s) "
                         f"free, {names} not resolved")
    T, pairs = solves[0]
    cond = conditioning(transform_points(T, pb.P), pairs, pb.normals, pb.tol)
    return (_Fit(T, pairs, cond, np.zeros((6, 0)), *_correction(pb, T, cond)),
            f"; {names} resolved: six-direction solves from {len(starts)} starts agree within "
            f"{spread * 1e3:.3f} mm RMS")


def _frozen_constraint(fit: _Fit) -> float:
    """Largest eigenvalue ratio the converged pairs give any frozen direction."""
    V, rel = fit.cond.vectors, fit.cond.rel
    H = (V * rel) @ V.T
    B = fit.free / np.linalg.norm(fit.free, axis=0)
    return float(np.max(np.einsum("ij,ik,kj->j", B, H, B)))


def _decide(pb: _Problem, fit: _Fit, weak_note: str, t0: float) -> RegistrationResult:
    """``kinematic-bound`` if the correction exceeds the bound, else ``accepted`` or
    ``accepted-degenerate`` (directions kept at the nominal pose named)."""
    P, Q, pairs, n = pb.P, pb.Q, fit.pairs, pb.n
    frozen = frozen_axes(fit.free)
    dist = np.linalg.norm(transform_points(fit.T, P[pairs[:, 0]]) - Q[pairs[:, 1]], axis=1)
    values = dict(T_correction=fit.T, n_points=n, correspondences=len(pairs),
                  mean_error_m=float(dist.mean()), fitness=len(pairs) / n,
                  correction_m=fit.moved, correction_rad=fit.turned,
                  condition_number=fit.cond.condition_number, eigenvalues=fit.cond.rel,
                  frozen_axes=frozen, corr_source_idx=pairs[:, 0],
                  corr_target_idx=pb.index[pairs[:, 1]], tolerance_m=pb.tol,
                  stages_m=pb.stages)
    summary = f"{len(pairs)} pairs ({len(pairs) / n:.1%}), mean error {dist.mean() * 1e3:.3f} mm"
    if not fit.within:
        values.update(accepted=False, rule="kinematic-bound", reason=(
            f"correction of {fit.moved * 1e3:.2f} mm / {np.degrees(fit.turned):.2f} deg "
            f"exceeds the kinematic bound {fit.bound} ({pb.params.max_sigma:g} sigma of the "
            f"declared pose error); {summary}"))
    elif (fit.free.shape[1] and len(pairs) / n < pb.params.min_degenerate_fitness
          and (held := _frozen_constraint(fit)) >= pb.params.free_eigen_ratio):
        values.update(accepted=False, rule="unresolved", reason=(
            f"{summary}; {fit.free.shape[1]} direction(s) ({', '.join(frozen)}) weakly "
            f"constrained (eigenvalue ratio up to {held:.2g} >= "
            f"{pb.params.free_eigen_ratio:g}) by an overlap of under "
            f"{pb.params.min_degenerate_fitness:.0%} of the scan: neither fixed by the data "
            f"nor free to keep at the nominal pose{weak_note}"))
    elif (not fit.free.shape[1] and (weakest := fit.cond.weakest_information(n))
          < pb.params.min_weakest_information):
        values.update(accepted=False, rule="weak", reason=(
            f"{summary}; its least constrained direction carries {weakest:.2e} per scan "
            f"point (smallest eigenvalue of the scaled information matrix x pairs / points), "
            f"below {pb.params.min_weakest_information:.2e}: an overlap this small fixes the "
            f"pose only barely{weak_note}"))
    elif fit.free.shape[1]:
        values.update(accepted=True, rule="accepted-degenerate", reason=(
            f"{summary}; {fit.free.shape[1]} direction(s) the overlap does not constrain "
            f"kept at the nominal pose: {', '.join(frozen)}{weak_note}"))
    else:
        values.update(accepted=True, rule="accepted", reason=(
            f"{summary}, correction {fit.moved * 1e3:.2f} mm / {np.degrees(fit.turned):.2f} deg"
            f"{weak_note}"))
    return RegistrationResult(**values, elapsed_s=time.perf_counter() - t0)


def register(points_world_nominal, model_points, model_normals=None,
             params: RegistrationParams | None = None, pose_sigma_m: float = 0.0,
             pose_sigma_rad: float = 0.0, spacing_m: float = 1e-3, *,
             view_direction=None, scan_normals=None) -> RegistrationResult:
    """Register a nominally placed scan onto the model and decide whether to trust it.

    Parameters
    ----------
    points_world_nominal : (n, 3) float64
        The new scan in the world frame through its nominal sensor pose, metres.
    model_points : (m, 3) float64
        The fused model, metres (at least 3 points).
    model_normals : (m, 3) float64, optional
        Unit model normals; estimated (unoriented) when omitted.
    params : RegistrationParams, optional
    pose_sigma_m : float
        Declared standard deviation of the sensor position error per axis, metres.
    pose_sigma_rad : float
        Declared standard deviation of the sensor rotation error per axis, radians, the
        rotation being about the world origin (:func:`common.geometry.perturb_pose`).
    spacing_m : float
        Sampling spacing, metres; sets the tolerance.
    view_direction : (3,) float64, optional
        Nominal unit direction object -> new sensor, world frame. Requires ``model_normals``
        oriented outwards (towards the sensors that saw them); only model points facing the
        new sensor are matched (``params.min_facing``).
    scan_normals : (n, 3) float64, optional
        Unit normals of the new scan, same frame, sign irrelevant. When given, the first look
        at the overlap ignores pairs whose normals differ by over 45 deg, which would fake a
        constraint across an edge (a side face paired with a top face).

    Returns
    -------
    RegistrationResult

    Raises
    ------
    ValueError
        Malformed arrays (shape, NaN/Inf), a model of under 3 points, negative sigmas or a
        non-positive spacing. A usable but uninformative scan is rejected, not raised.
    """
    t0 = time.perf_counter()
    params = params or RegistrationParams()
    try:
        pb = _set_up(points_world_nominal, model_points, model_normals, params, pose_sigma_m,
                     pose_sigma_rad, spacing_m, view_direction, scan_normals)
        cond0 = _first_look(pb)
        fit = _settle(pb, cond0, cond0.constrained(params.min_eigen_ratio))
        fit, weak_note = _freeze_weak(pb, cond0, fit)
        if fit.within:
            fit, note = _resolve(pb, fit)
            weak_note += note
    except _Rejected as rejected:
        return RegistrationResult(**rejected.values, elapsed_s=time.perf_counter() - t0)
    return _decide(pb, fit, weak_note, t0)
