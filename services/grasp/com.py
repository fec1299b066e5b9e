"""The object's centre of mass as the robot can estimate it from what it has seen.

``q_gravity`` (:func:`services.grasp.wrench.gravity_resistance`) needs the centre of mass. The
mean of the fused cloud's points (the report's centroid, which ``Qd`` keeps) is the centroid of
the *seen surface*: a partial scan pulls it towards the faces that were seen, and a surface
sampled unevenly towards the densely sampled parts. Two volume estimates, from the fused cloud,
the views' directions and the table plane only (never the true mesh):

* ``"hull"``: the volume centroid of the convex hull of the cloud and its projection onto the
  table (the object rests on the table, so what lies between its seen surface and the table is
  object or unseen). Right for convex objects; a concave one (the bunny's ears) pulls it into
  the hull's empty pockets.
* ``"volume"``: the centroid of the voxels of that hull that no view has seen free
  (:func:`services.grasp.visibility.unknown_space`: the object's inside and whatever is still
  hidden; the pockets the views looked into are carved away). The default, chosen by
  measurement (``scripts/com_estimates.py``, docs/physics.md).

``"surface"`` is the cloud's mean, what ``q_gravity`` used before.

:func:`estimate_com_volume` also returns the volume the estimate stands for (the weight rule of
the executable criterion multiplies it by an assumed density, ``ExecutableParams.density_kg_m3``):
``"volume"``: the number of those voxels times the voxel's volume; ``"hull"`` and ``"surface"``:
the hull's volume. Both include what is still unseen inside the hull, so before the views have
carved the hull's pockets the volume errs high (a heavier object assumed: the safe side).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from common.geometry import as_points

__all__ = ["COM_ESTIMATES", "hull_with_table", "hull_volume_centroid", "inside_hull",
           "estimate_com", "estimate_com_volume"]

COM_ESTIMATES = ("surface", "hull", "volume")


def hull_with_table(points, table_z: float = 0.0) -> np.ndarray:
    """The cloud's hull vertices and their projections onto the table plane ``z = table_z``.

    Their convex hull is the hull of the whole cloud and its whole projection (a projection is
    linear), with far fewer input points. ``(h, 3)``; points below the table are kept as they
    are (their projection lies above them).
    """
    P = as_points(points, "points", allow_empty=False)
    try:
        V = P[ConvexHull(P).vertices]
    except QhullError:      # a flat cloud (one face seen): its hull with the table has volume
        V = P
    F = V.copy()
    F[:, 2] = float(table_z)
    return np.vstack([V, F])


def hull_volume_centroid(points, hull=None) -> tuple[np.ndarray, float]:
    """Volume centroid and volume of the convex hull of ``points`` (tetrahedra from an
    interior point), metres and cubic metres. ``hull``: their ``ConvexHull`` if at hand."""
    X = as_points(points, "points", allow_empty=False)
    h = ConvexHull(X) if hull is None else hull
    o = X[h.vertices].mean(axis=0)
    T = X[h.simplices]
    vol = np.abs(np.einsum("ij,ij->i", T[:, 0] - o, np.cross(T[:, 1] - o, T[:, 2] - o))) / 6.0
    total = float(vol.sum())
    return ((T.sum(axis=1) + o) / 4.0 * vol[:, None]).sum(axis=0) / total, total


def inside_hull(hull_points, queries, tol: float = 1e-6, chunk: int = 8192,
                hull=None) -> np.ndarray:
    """``(m,)`` bool: the ``queries`` inside (or within ``tol`` metres of) the convex hull of
    ``hull_points``, by its facet planes (float32 products about the hull's mean, a block of
    ``chunk`` at a time). ``hull``: their ``ConvexHull`` if at hand."""
    Q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    H = as_points(hull_points, "hull_points", allow_empty=False)
    E = (ConvexHull(H) if hull is None else hull).equations
    o = H.mean(axis=0)                        # about the hull: float32 keeps micrometres
    A = np.ascontiguousarray(E[:, :3].T, dtype=np.float32)
    b = (-(E[:, 3] + E[:, :3] @ o) + tol).astype(np.float32)
    out = np.empty(Q.shape[0], dtype=bool)
    for s in range(0, Q.shape[0], chunk):
        out[s:s + chunk] = (((Q[s:s + chunk] - o).astype(np.float32) @ A) <= b).all(axis=1)
    return out


def estimate_com(points, method: str = "volume", unknown=None, table_z: float = 0.0
                 ) -> np.ndarray:
    """The centre-of-mass estimate ``q_gravity`` uses (module docstring), metres: the first
    element of :func:`estimate_com_volume`."""
    return estimate_com_volume(points, method, unknown, table_z)[0]


def estimate_com_volume(points, method: str = "volume", unknown=None, table_z: float = 0.0
                        ) -> tuple[np.ndarray, float]:
    """The centre-of-mass estimate and the object's volume estimate (module docstring).

    Parameters
    ----------
    points : (n, 3) float64
        The fused cloud, metres, world (model) frame.
    method : str
        ``"surface"``, ``"hull"`` or ``"volume"`` (:data:`COM_ESTIMATES`).
    unknown : services.grasp.visibility.UnknownSpace, optional
        The unknown-space grid of this cloud and its views; required for ``"volume"``.
    table_z : float
        The table plane.

    Returns
    -------
    com : (3,) float64
        Metres. Falls back to the next simpler estimate where one is undefined: ``"volume"``
        to ``"hull"`` when no unknown voxel lies in the hull, ``"hull"`` to ``"surface"`` when
        the cloud is flat (no hull volume: qhull fails).
    volume_m3 : float
        Cubic metres: the unknown voxels in the hull times ``voxel_m ** 3`` (``"volume"``),
        else the hull's volume; 0 for a flat cloud.
    """
    if method not in COM_ESTIMATES:
        raise ValueError(f"com estimate: expected one of {', '.join(COM_ESTIMATES)}, "
                         f"got {method!r}")
    P = as_points(points, "points", allow_empty=False)
    surface = P.mean(axis=0)
    if method == "volume" and unknown is None:
        raise ValueError("com estimate 'volume': expected the cloud's unknown space "
                         "(services.grasp.visibility.unknown_space), got None")
    try:
        H = hull_with_table(P, table_z)
        hull = ConvexHull(H)
        hull_com, vol = hull_volume_centroid(H, hull)
    except QhullError:
        return surface, 0.0
    if method == "surface":
        return surface, vol
    if method == "hull" or not vol > 0:
        return hull_com, vol
    # The unknown voxels in the hull's bounding box, then in the hull.
    h, shape = unknown.voxel_m, np.array(unknown.unknown.shape)
    i0 = np.clip(np.floor((H.min(axis=0) - unknown.origin) / h).astype(np.int64), 0, shape)
    i1 = np.clip(np.ceil((H.max(axis=0) - unknown.origin) / h).astype(np.int64) + 1, 0, shape)
    sub = unknown.unknown[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
    C = unknown.origin + h * (np.argwhere(sub) + i0)
    C = C[inside_hull(H, C, hull=hull)] if C.shape[0] else C
    if not C.shape[0]:
        return hull_com, vol
    return C.mean(axis=0), float(C.shape[0]) * h ** 3
