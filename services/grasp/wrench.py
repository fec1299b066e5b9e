"""Grasp qualities that model holding the object against gravity with two soft pads.

The report's ``Q = (Qf + Qd) / 2`` (services.grasp.grasps) rates the friction-cone margin
and the distance of the grasp axis from the centre of mass, but not *which way* gravity
pulls: an object hanging below the axis is stable, one beside it swings about the axis
unless the pads resist the twist. Two measures here:

* :func:`gravity_resistance` (``q_gravity``): the largest object weight per unit grip force,
  ``W_max / G``, that two soft contacts hold in the grasp pose against world gravity, with
  an elliptic soft-finger limit ``|f_t|^2 / mu^2 + tau^2 / gamma^2 <= f_n^2`` at each
  contact (``gamma = mu * rho``, ``rho`` the contact's torsion lever, metres). Closed form,
  vectorised over grasps. The force distribution is fixed (equal squeeze ``G`` along the
  closing axis, the axial part of the weight split evenly, the tangential load by the lever
  rule, the twist split evenly), so ``q_gravity`` is a *lower bound* on the holdable weight.
* :func:`ferrari_canny_soft` (``epsilon``): the Ferrari-Canny epsilon (radius of the largest
  origin-centred ball in the convex hull of unit contact wrenches), soft fingers linearised
  with ``n_edges`` friction-cone edges and two torsion wrenches per contact, torques divided
  by a length ``scale_m``. One ``scipy.spatial.ConvexHull`` per grasp (a loop: qhull does not
  vectorise).

Units: metres, newtons per newton. Gravity is world ``-z`` unless given.
"""

from __future__ import annotations

import numpy as np

from common.geometry import contact_axes

__all__ = ["gravity_resistance", "ferrari_canny_soft", "disc_torsion_lever", "Q_GRAVITY_CAP"]

#: ``q_gravity`` is reported at most this (a grasp that holds any weight, e.g. resting on a pad).
Q_GRAVITY_CAP = 100.0


def disc_torsion_lever(radius_m: float) -> float:
    """Mean distance from the centre of a uniformly pressed disc of ``radius_m``: ``2 r / 3``.

    Torsional friction of such a contact is ``mu * N * (2 r / 3)``.
    """
    return 2.0 * float(radius_m) / 3.0


def _unit(v, name):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if (n <= 0).any():
        raise ValueError(f"{name}: expected non-zero vectors, got {int((n <= 0).sum())} "
                         f"zero row(s)")
    return v / n


def _rows(x, name, g):
    a = np.asarray(x, dtype=np.float64)
    a = np.broadcast_to(a, (g, 3)) if a.shape == (3,) else a
    if a.shape != (g, 3) or not np.isfinite(a).all():
        raise ValueError(f"{name}: expected a finite ({g}, 3) array or one (3,) vector, "
                         f"got shape {np.shape(x)}")
    return a


def _smallest_positive_root(A, B, C):
    """Smallest ``W > 0`` with ``A W^2 + B W + C = 0`` for ``C < 0`` (inf when none)."""
    out = np.full(A.shape, np.inf)
    disc = B * B - 4.0 * A * C
    pos = A > 0                      # C / A < 0: exactly one positive root
    s = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        # (-B + s) / (2A) written without cancellation: 2C / (-B - s)
        out[pos] = (2.0 * C[pos]) / (-B[pos] - s[pos])
        lin = (A == 0) & (B > 0)
        out[lin] = -C[lin] / B[lin]
        neg = (A < 0) & (B > 0) & (disc >= 0)   # two positive roots: the smaller one
        out[neg] = (B[neg] - s[neg]) / (-2.0 * A[neg])
    return out


def gravity_resistance(p1, p2, n1, n2, com, mu: float, torsion_lever_m,
                       gravity=(0.0, 0.0, -1.0), cap: float = Q_GRAVITY_CAP) -> np.ndarray:
    """Largest weight per unit grip force the two soft contacts hold: ``W_max / G``.

    Parameters
    ----------
    p1, p2 : (g, 3) float64
        Contacts, metres, world frame; the closing axis is ``a = unit(p2 - p1)``.
    n1, n2 : (g, 3) float64
        Outward surface normals at the contacts (normalised here).
    com : (g, 3) or (3,) float64
        Centre of mass (its estimate), metres.
    mu : float
        Friction coefficient.
    torsion_lever_m : float or (g,) or (g, 2) float64
        Torsion lever ``rho`` of each contact, metres: the torsional friction limit is
        ``mu * f_n * rho`` (``2 r / 3`` for a uniformly pressed disc of radius ``r``).
    gravity : (3,) float64
        Direction of gravity (normalised here), world frame.
    cap : float
        Upper limit of the result (a grasp whose lower pad carries the weight holds any).

    Returns
    -------
    (g,) float64
        ``W_max / G`` in ``[0, cap]``: 0 when the grasp is not force-closure with these
        normals or cannot resist any twist about its axis (``rho = 0`` and the centre of
        mass is not below, above or on the axis).

    Notes
    -----
    Forces on the object, per unit grip force ``G = 1``, for weight ``W`` along ``g``: with
    ``g_a = g . a``, ``g_perp = g - g_a a``, ``r = com - (p1 + p2) / 2``,
    ``k = r x g``, ``k_a = k . a``, ``k_perp = k - k_a a`` and ``D = (2 / w) a x k_perp``::

        f1 = a (1 - W g_a / 2) - W (g_perp + D) / 2       (contact 1, pad pushes along +a)
        f2 = -a (1 + W g_a / 2) - W (g_perp - D) / 2
        tau1 = tau2 = -W k_a / 2                          (twist about the axis)

    balance the weight and its moment about the midpoint. Each contact then needs
    ``|f_t|^2 / mu^2 + tau^2 / (mu rho)^2 - f_n^2 <= 0`` (``f_n = f . (-n)``), a quadratic in
    ``W`` negative at ``W = 0`` for a force-closure grasp; ``W_max`` is the smallest positive
    root over both contacts (and the weight at which a normal force would reach zero).

    Hand cases (tests): opposed horizontal contacts through the centre of mass hold
    ``2 mu``; a centre of mass ``l`` beside the axis ``2 / sqrt(1/mu^2 + l^2/(mu rho)^2)``;
    one ``d`` below the axis ``2 mu`` again; one ``s`` along the axis from the midpoint
    towards ``p2`` ``mu / (1/2 + s/w)``.
    """
    p1 = np.atleast_2d(np.asarray(p1, dtype=np.float64))
    g = p1.shape[0]
    p1 = _rows(p1, "p1", g)
    p2 = _rows(p2, "p2", g)
    nu = np.stack([-_unit(_rows(n1, "n1", g), "n1"), -_unit(_rows(n2, "n2", g), "n2")])
    com = _rows(com, "com", g)
    if not (np.isfinite(mu) and mu > 0):
        raise ValueError(f"mu: expected a finite value > 0, got {mu!r}")
    rho = np.asarray(torsion_lever_m, dtype=np.float64)
    rho = np.broadcast_to(rho[..., None] if rho.ndim == 1 else rho, (g, 2))
    if not (np.isfinite(rho).all() and (rho >= 0).all()):
        raise ValueError("torsion_lever_m: expected finite levers >= 0 in metres")
    gv = np.asarray(gravity, dtype=np.float64)
    if gv.shape != (3,) or not np.linalg.norm(gv) > 0:
        raise ValueError(f"gravity: expected a non-zero (3,) vector, got {gravity!r}")
    gv = gv / np.linalg.norm(gv)
    a, w = contact_axes(p1, p2, "p1, p2")
    g_a = a @ gv
    g_perp = gv[None, :] - g_a[:, None] * a
    r = com - 0.5 * (p1 + p2)
    k = np.cross(r, np.broadcast_to(gv, r.shape))
    k_a = np.einsum("ij,ij->i", k, a)
    k_perp = k - k_a[:, None] * a
    D = (2.0 / w)[:, None] * np.cross(a, k_perp)
    u = np.stack([a, -a])                                          # (2, g, 3)
    v = np.stack([-0.5 * g_a[:, None] * a - 0.5 * (g_perp + D),
                  -0.5 * g_a[:, None] * a - 0.5 * (g_perp - D)])
    m_t = -0.5 * k_a                                                # twist per unit W
    alpha = np.einsum("cgk,cgk->cg", nu, u)
    beta = np.einsum("cgk,cgk->cg", nu, v)
    Pu = u - alpha[..., None] * nu
    Pv = v - beta[..., None] * nu
    inv_mu2 = 1.0 / (mu * mu)
    gamma = mu * rho.T                                              # (2, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        twist = np.where(m_t[None, :] == 0.0, 0.0, (m_t[None, :] / gamma) ** 2)
    A = np.einsum("cgk,cgk->cg", Pv, Pv) * inv_mu2 + twist - beta * beta
    B = 2.0 * np.einsum("cgk,cgk->cg", Pu, Pv) * inv_mu2 - 2.0 * alpha * beta
    C = np.einsum("cgk,cgk->cg", Pu, Pu) * inv_mu2 - alpha * alpha
    closure = (C < 0) & (alpha > 0)
    A_f = np.where(np.isfinite(A), A, 0.0)
    W = _smallest_positive_root(A_f, B, np.where(closure, C, -1.0))
    W = np.where(np.isfinite(A), W, 0.0)          # infinite twist term: no weight at all
    with np.errstate(divide="ignore", invalid="ignore"):
        W = np.where(beta < 0, np.minimum(W, -alpha / beta), W)   # normal force stays >= 0
    W = np.where(closure, W, 0.0)
    return np.minimum(W.min(axis=0), cap)


def ferrari_canny_soft(p1, p2, n1, n2, com, mu: float, torsion_lever_m, scale_m: float,
                       n_edges: int = 8) -> np.ndarray:
    """Ferrari-Canny epsilon of two soft contacts (L1: unit total normal force).

    Parameters
    ----------
    p1, p2, n1, n2 : (g, 3) float64
        Contacts and outward normals, metres, world frame.
    com : (g, 3) or (3,) float64
        Torque reference point (centre of mass estimate), metres.
    mu : float
        Friction coefficient.
    torsion_lever_m : float or (g,) or (g, 2) float64
        Torsion lever ``rho`` per contact (torsion limit ``mu * f_n * rho``), metres.
    scale_m : float
        Length that turns torques into forces (e.g. the object's radius ``m``).
    n_edges : int
        Friction-cone edges per contact.

    Returns
    -------
    (g,) float64
        Epsilon >= 0 (0 when the origin is not strictly inside the wrench hull).
    """
    from scipy.spatial import ConvexHull, QhullError

    p1 = np.atleast_2d(np.asarray(p1, dtype=np.float64))
    g = p1.shape[0]
    P = np.stack([p1, _rows(p2, "p2", g)], axis=1)                        # (g, 2, 3)
    nu = -_unit(np.stack([_rows(n1, "n1", g), _rows(n2, "n2", g)], axis=1), "normals")
    com = _rows(com, "com", g)
    rho = np.asarray(torsion_lever_m, dtype=np.float64)
    rho = np.broadcast_to(rho[..., None] if rho.ndim == 1 else rho, (g, 2))
    if not (scale_m > 0):
        raise ValueError(f"scale_m: expected a length > 0, got {scale_m!r}")
    ref = np.where(np.abs(nu[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    t1 = _unit(np.cross(nu, ref), "tangent")
    t2 = np.cross(nu, t1)
    ang = 2.0 * np.pi * np.arange(n_edges) / n_edges
    # (g, 2, e, 3) cone edges with unit normal component
    F = (nu[:, :, None, :] + mu * (np.cos(ang)[None, None, :, None] * t1[:, :, None, :]
                                   + np.sin(ang)[None, None, :, None] * t2[:, :, None, :]))
    lever = (P - com[:, None, :])[:, :, None, :]
    Tq = np.cross(lever, F) / scale_m
    edge_w = np.concatenate([F, Tq], axis=-1).reshape(g, 2 * n_edges, 6)
    spin = (mu * rho)[..., None] * nu / scale_m                         # (g, 2, 3)
    base_t = np.cross(P - com[:, None, :], nu) / scale_m
    spin_w = np.concatenate([np.concatenate([nu, base_t + spin], -1),
                             np.concatenate([nu, base_t - spin], -1)], axis=1)
    W = np.concatenate([edge_w, spin_w], axis=1)                        # (g, 2e + 4, 6)
    out = np.zeros(g)
    for i in range(g):
        try:
            hull = ConvexHull(W[i])
        except QhullError:
            continue   # not full-dimensional: the origin is not an interior point
        offsets = hull.equations[:, -1]   # n . x + offset <= 0 inside, |n| = 1
        out[i] = max(0.0, float(np.min(-offsets)))
    return out
