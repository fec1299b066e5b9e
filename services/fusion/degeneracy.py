"""Degeneracy analysis of a scan-to-model overlap, and ICP that moves only where it is fixed.

Which of the six pose directions (:data:`AXES`) a set of point-to-plane pairs constrains is
read from the eigen-decomposition of their scaled information matrix
(:func:`information_matrix`): a single shared plane fixes only its two tilts and the offset
along its normal, and lets the scan slide in the other three. The directions whose
eigenvalue ratio is too small are kept at the nominal pose by a Gauss-Newton ICP whose every
update is projected onto the constrained eigen-directions (degeneracy-aware ICP, Zhang, Kaess
& Singh 2016, "solution remapping"). :mod:`services.fusion.registration` decides with these
when a scan is ill-conditioned or accepted as degenerate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from common.geometry import cross_rows, make_T, transform_points

__all__ = ["AXES", "MIN_POINTS", "information_matrix"]

#: The six pose directions: rotations about, then translations along, world x, y, z.
AXES = ("rx", "ry", "rz", "tx", "ty", "tz")
#: Fewest points a scan needs to be registered at all (three fix a rigid pose).
MIN_POINTS = 3
#: Gauss-Newton stops when pair count and RMS distance change by less than this fraction.
_GN_SETTLED = 1e-4


def information_matrix(points, normals, centre, radius_m: float) -> np.ndarray:
    """Scaled point-to-plane information matrix of a set of pairs, per pair.

    The pose is parameterised as ``(radius * rotation vector about centre, translation)``,
    so all six coordinates are lengths and rotations compare with translations.

    Parameters
    ----------
    points : (k, 3) float64
        Paired scan points, metres.
    normals : (k, 3) float64
        Model normals of the pairs.
    centre : (3,) float64
        Centre of rotation, metres.
    radius_m : float
        Lever arm turning rotation into displacement, metres.

    Returns
    -------
    (6, 6) float64
        ``J.T @ J / k`` with rows ``J_i = [((p_i - c) x n_i) / r, n_i]``.
    """
    J = _jacobian(points, normals, centre, radius_m)
    return J.T @ J / max(len(J), 1)


def _jacobian(points, normals, centre, radius_m) -> np.ndarray:
    """Point-to-plane rows ``[((p - c) x n) / r, n]``, (k, 6)."""
    J = np.empty((len(points), 6))
    J[:, :3] = cross_rows(points - centre, normals) / radius_m
    J[:, 3:] = normals
    return J



# --- conditioning ----------------------------------------------------------------------


@dataclass(frozen=True)
class Conditioning:
    rel: np.ndarray  # (6,) ascending eigenvalues over the largest
    vectors: np.ndarray  # (6, 6) eigenvectors as columns
    condition_number: float
    centre: np.ndarray  # (3,) centroid of the paired scan points
    radius: float
    largest: float  # the largest eigenvalue (per pair)
    n_pairs: int

    def constrained(self, min_ratio: float) -> np.ndarray:
        return self.rel >= min_ratio

    def weakest_information(self, n_points: int) -> float:
        """Information of the least constrained direction per scan point: the smallest
        eigenvalue of ``J.T @ J`` over ``n_points`` (pairs x the per-pair eigenvalue)."""
        return float(self.rel[0] * self.largest * self.n_pairs / max(n_points, 1))


def conditioning(X, pairs, normals, tol) -> Conditioning:
    overlap = X[pairs[:, 0]]
    c = overlap.mean(axis=0)
    # The lever is the whole scan's radius: a tilt the overlap hardly feels can still swing
    # the far side of the scan by millimetres.
    radius = max(float(np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1)))), tol)
    w, V = np.linalg.eigh(information_matrix(overlap, normals[pairs[:, 1]], c, radius))
    w = np.clip(w, 0.0, None)
    rel = w / w[-1] if w[-1] > 0 else np.zeros(6)
    cond = float(w[-1] / w[0]) if w[0] > 0 else float("inf")
    return Conditioning(rel, V, cond, c, radius, float(w[-1]), len(pairs))


def frozen_axes(frozen_basis) -> tuple[str, ...]:
    """World axes lying mostly (> 50 %) in the frozen subspace (``mixedK`` if none does)."""
    if frozen_basis.shape[1] == 0:
        return ()
    share = np.sum(frozen_basis ** 2, axis=1)  # squared norm of each axis' projection
    names = tuple(a for a, s in zip(AXES, share, strict=True) if s > 0.5)
    return names or tuple(f"mixed{i}" for i in range(frozen_basis.shape[1]))


# --- constrained Gauss-Newton ICP ------------------------------------------------------


def _gauss_newton_step(x, q, n, c, radius, method):
    """Normal equations ``(H, g)`` of one ICP step in ``(r * rotvec about c, t)``."""
    if method == "point_to_plane":
        J = _jacobian(x, n, c, radius)
        return J.T @ J, J.T @ np.sum((x - q) * n, axis=1)
    a = (x - c) / radius
    # The residual x - q moves by w x a + t, so its Jacobian is [-[a]_x, I].
    skew = np.zeros((len(a), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    J = np.concatenate([-skew, np.broadcast_to(np.eye(3), skew.shape)], axis=2)
    return np.einsum("nij,nik->jk", J, J), np.einsum("nij,ni->j", J, x - q)


def constrained_icp(P, Q, normals, stages, basis, centre0, radius, tol, params, strides,
                    prior=None):
    """Gauss-Newton ICP whose every update lies in ``span(basis)`` (solution remapping).

    ``basis`` (6, k) spans the constrained directions in the coordinates of
    :func:`information_matrix` about ``centre0`` (a point of the uncorrected scan). Coarse
    stages use every ``strides = (sp, sq)``-th scan and model point. Returns the correction
    and a KD-tree of ``Q``. ``params`` is a
    :class:`~common.params.RegistrationParams` (``max_iterations``, ``method``).
    ``prior`` (6,), optional: the diagonal information, per pair, of a Gaussian prior on the
    correction in those coordinates (``(H + n diag(prior)) delta = -(g + n diag(prior) x)``
    with ``x`` the correction so far and ``n`` the pairs): the nominal pose's own error
    model, which holds the pose where the pairs constrain it only weakly.
    """
    T = np.eye(4)
    sp, sq = strides
    full_tree = cKDTree(Q)
    coarse_tree = full_tree if sq == 1 else cKDTree(Q[::sq])
    for i, d in enumerate(stages):
        last = i == len(stages) - 1
        X0, Qs, Ns = (P, Q, normals) if last else (P[::sp], Q[::sq], normals[::sq])
        tree = full_tree if last else coarse_tree
        before = (0, np.inf)
        for _ in range(params.max_iterations):
            X = transform_points(T, X0)
            dist, j = tree.query(X, distance_upper_bound=float(d))
            ok = np.isfinite(dist)
            if ok.sum() < MIN_POINTS:
                break
            now = (int(ok.sum()), float(np.sqrt(np.mean(dist[ok] ** 2))))
            if (abs(now[0] - before[0]) <= _GN_SETTLED * now[0]
                    and abs(now[1] - before[1]) <= _GN_SETTLED * now[1]):
                break
            before = now
            c = transform_points(T, centre0[None])[0]
            H, g = _gauss_newton_step(X[ok], Qs[j[ok]], Ns[j[ok]], c, radius, params.method)
            if prior is not None:
                L = np.diag(int(ok.sum()) * np.asarray(prior, dtype=np.float64))
                x = np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec() * radius,
                                    c - centre0])
                H, g = H + L, g + L @ x
            # lstsq, not solve: a coarse stage's few pairs may not fix every kept direction
            delta = basis @ -np.linalg.lstsq(basis.T @ H @ basis, basis.T @ g, rcond=None)[0]
            # Trust region: the pairs say nothing about poses beyond their own reach.
            delta *= min(1.0, float(d) / max(float(np.linalg.norm(delta)), 1e-300))
            R = Rotation.from_rotvec(delta[:3] / radius).as_matrix()
            T = make_T(R, c - R @ c + delta[3:]) @ T
            if np.linalg.norm(delta) < 1e-3 * tol:
                break
    return T, full_tree


def pairs_at(T, P, tree, tolerance):
    dist, j = tree.query(transform_points(T, P), distance_upper_bound=tolerance)
    ok = np.isfinite(dist)
    return np.column_stack([np.flatnonzero(ok), j[ok]]).astype(np.int64)
