"""Space the scanner has seen empty, from the fused cloud and the views' directions.

The scanner is orthographic (services/scanner/sensor.py): view ``v`` casts parallel rays along
``-d_v`` (``d_v`` the unit direction object -> sensor) and returns each ray's first hit. A
point ``x`` is **seen free** by view ``v`` when nothing lies on the ray through ``x`` between
``x`` and the sensor: the ray passed ``x`` and either reached a surface beyond it or missed
the object. It is **unknown** when no view saw it free (inside the object, or in the shadow of
everything seen so far).

Blockers are the fused points themselves: a fused point within ``ray_radius_m`` of the ray
through ``x`` and closer to the sensor than ``x`` (by more than ``depth_tol_m``) is a surface
the ray met before ``x``. Points of *other* views block too (a real surface is a real surface);
what the test cannot see is surface no view returned (grazing faces, dark spots): the space
behind such a hole counts as seen.

Per view the cloud becomes a depth map (largest ``x . d`` per ``cell_m`` cell of the image
plane, dilated by a disc of radius ``ray_radius_m``), so a query costs one lookup per view.
Views from below the table (``d_z < 0``) see nothing above it: the table blocks their rays
(``VisibilityParams.below_table_tolerance_rad`` lets a view registered slightly low count).

:func:`unknown_space` evaluates the test on a voxel grid around the cloud and returns the
centres of the unknown voxels on the boundary of the unknown region, which is what a gripper
box moving in from free space meets first (see docs/grasping.md, "Executable grasps").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.geometry import as_points
from common.params import VisibilityParams  # noqa: F401  (defined in the one tree)

__all__ = ["VisibilityParams", "view_directions_from_sums", "DepthMaps", "UnknownSpace",
           "unknown_space"]


def view_directions_from_sums(view_dirs, atol: float = 1e-6) -> np.ndarray:
    """The views' unit directions recovered from the fusion stage's per-point sums.

    Fusion gives every point the *sum* of the unit directions of the views that saw it; a
    point seen by one view only carries that view's direction exactly (the scan's nominal
    direction rotated by its registration correction). The unit-length rows, deduplicated,
    are therefore the views' directions -- except a view every one of whose points was seen
    again later: its direction is lost and the space only it saw counts as unknown (the safe
    side). Pass the directions explicitly where they are known.

    Returns
    -------
    (v, 3) float64
        Distinct unit directions (rows within 1e-6 of each other merged), in order of
        first appearance.
    """
    D = as_points(view_dirs, "view_dirs")
    n = np.linalg.norm(D, axis=1)
    single = D[np.abs(n - 1.0) <= atol]
    if single.shape[0] == 0:
        return np.zeros((0, 3))
    # Rows within 1e-6 are one view (views differ by degrees); 21 bits per coordinate.
    key = np.round(single * 1e6).astype(np.int64) + (1 << 20)
    _, first = np.unique((key[:, 0] << 42) | (key[:, 1] << 21) | key[:, 2], return_index=True)
    out = single[np.sort(first)]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, ref)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


class DepthMaps:
    """One dilated depth map per usable view: ``blocked`` / ``seen_free`` queries.

    Parameters
    ----------
    points : (n, 3) float64
        Fused cloud, metres, world frame.
    view_directions : (v, 3) float64
        Unit directions object -> sensor of the views (normalised here).
    params : VisibilityParams
    """

    def __init__(self, points, view_directions, params: VisibilityParams = VisibilityParams()):
        P = as_points(points, "points")
        V = as_points(view_directions, "view_directions")
        norms = np.linalg.norm(V, axis=1)
        if (norms <= 0).any():
            raise ValueError("view_directions: expected non-zero directions, got a zero row")
        V = V / norms[:, None]
        self.params = params
        #: (u, 3) directions of the views that can see above the table (d_z >= 0, or
        #: within ``params.below_table_tolerance_rad`` below it).
        floor = max(1e-12, math.sin(params.below_table_tolerance_rad))
        self.directions = V[V[:, 2] >= -floor]
        cell = params.cell_m
        r_cells = params.ray_radius_m / cell
        R = int(math.ceil(r_cells))
        ii, jj = np.mgrid[-R:R + 1, -R:R + 1]
        # A cell is in the footprint when its centre is within the radius plus half a cell
        # diagonal: every point within ray_radius_m of a query's cell centre is covered.
        footprint = ii * ii + jj * jj <= (r_cells + 0.7072) ** 2
        self._maps = []
        for d in self.directions:
            e1, e2 = _basis(d)
            if P.shape[0] == 0:
                self._maps.append(None)
                continue
            uv = np.stack([P @ e1, P @ e2], axis=1)
            t = P @ d
            lo = uv.min(axis=0) - (R + 1) * cell
            shape = (np.floor((uv.max(axis=0) - lo) / cell).astype(np.int64) + R + 2)
            idx = np.floor((uv - lo) / cell).astype(np.int64)
            img = np.full(int(shape[0] * shape[1]), -np.inf)
            np.maximum.at(img, idx[:, 0] * shape[1] + idx[:, 1], t)
            img = ndimage.maximum_filter(img.reshape(shape), footprint=footprint,
                                         mode="constant", cval=-np.inf)
            self._maps.append((e1, e2, d, lo, shape, img))

    def _blocked(self, k: int, proj) -> np.ndarray:
        """Bool per sample: view ``k`` meets a fused point before it; ``proj(vec)`` -> x . vec."""
        e1, e2, d, lo, shape, img = self._maps[k]
        iu = np.floor((proj(e1) - lo[0]) / self.params.cell_m).astype(np.int64)
        iv = np.floor((proj(e2) - lo[1]) / self.params.cell_m).astype(np.int64)
        inside = (iu >= 0) & (iu < shape[0]) & (iv >= 0) & (iv < shape[1])
        depth = np.full(iu.shape, -np.inf)
        depth[inside] = img[iu[inside], iv[inside]]
        return depth > proj(d) + self.params.depth_tol_m

    def blocked(self, samples) -> np.ndarray:
        """``(m, u)`` bool: a fused point lies between each sample and each view's sensor."""
        X = as_points(samples, "samples")
        out = np.zeros((X.shape[0], len(self._maps)), dtype=bool)
        for k, entry in enumerate(self._maps):
            if entry is not None:
                out[:, k] = self._blocked(k, lambda vec: X @ vec)
        return out

    def seen_free(self, samples) -> np.ndarray:
        """``(m,)`` bool: some view saw the sample empty (samples below the table: False)."""
        X = as_points(samples, "samples")
        free = (~self.blocked(X)).any(axis=1) if self._maps else np.zeros(X.shape[0], bool)
        return free & (X[:, 2] > self.params.table_z)

    def seen_free_grid(self, axes) -> np.ndarray:
        """``(nx, ny, nz)`` bool :meth:`seen_free` on the grid ``axes = (x (nx,), y, z)``.

        Projections of a regular grid are sums of three 1-D terms (no ``(m, 3)`` array).
        """
        ax, ay, az = (np.asarray(a, dtype=np.float64) for a in axes)

        def proj(vec):
            return ((ax * vec[0])[:, None, None] + (ay * vec[1])[None, :, None]
                    + (az * vec[2])[None, None, :])

        free = np.zeros((ax.size, ay.size, az.size), dtype=bool)
        for k, entry in enumerate(self._maps):
            if entry is not None:
                free |= ~self._blocked(k, proj)
        return free & (az > self.params.table_z)[None, None, :]


@dataclass(frozen=True, eq=False)
class UnknownSpace:
    """Unknown space around a cloud on a voxel grid.

    Attributes
    ----------
    boundary : (b, 3) float64
        Centres of unknown voxels with a 6-neighbour seen free, metres (the obstacles a
        gripper moving in from free space meets).
    voxel_m : float
        Voxel size actually used, metres.
    origin : (3,) float64
        Centre of voxel ``(0, 0, 0)``.
    unknown : (nx, ny, nz) bool
        The grid; outside it everything above the table counts as seen free.
    n_views : int
        Views that carved free space (those with ``d_z >= 0``).
    """

    boundary: np.ndarray
    voxel_m: float
    origin: np.ndarray
    unknown: np.ndarray
    n_views: int

    def is_unknown(self, samples) -> np.ndarray:
        """``(m,)`` bool for arbitrary points (by the voxel containing them)."""
        X = as_points(samples, "samples")
        idx = np.floor((X - self.origin) / self.voxel_m + 0.5).astype(np.int64)
        shape = np.array(self.unknown.shape)
        inside = ((idx >= 0) & (idx < shape)).all(axis=1)
        out = np.zeros(X.shape[0], dtype=bool)
        i = idx[inside]
        out[inside] = self.unknown[i[:, 0], i[:, 1], i[:, 2]]
        return out


def unknown_space(points, view_directions, params: VisibilityParams = VisibilityParams()
                  ) -> UnknownSpace:
    """Voxelise the space around the cloud into seen-free / unknown (module docstring).

    The grid spans the cloud's bounding box widened in x and y by the shadow length of the
    most vertical usable view (``z_extent * cot(elevation)``, at most ``max_shadow_m``), from
    the table up to the cloud's top. Above the top, and beyond the widened box, every point
    is seen free by that view (its ray passes over the cloud); below the table nothing is.

    Parameters
    ----------
    points : (n, 3) float64
        Fused cloud, metres.
    view_directions : (v, 3) float64
        Unit directions object -> sensor of the fused views.
    params : VisibilityParams

    Returns
    -------
    UnknownSpace
    """
    P = as_points(points, "points", allow_empty=False)
    maps = DepthMaps(P, view_directions, params)
    h = params.voxel_m
    top = float(P[:, 2].max())
    height = max(top - params.table_z, 0.0)
    if maps.directions.shape[0]:
        d = maps.directions
        horiz = np.linalg.norm(d[:, :2], axis=1)
        with np.errstate(divide="ignore"):
            shadow = float(np.min(np.where(d[:, 2] > 0, height * horiz / d[:, 2], np.inf)))
    else:
        shadow = np.inf
    reach = min(shadow, params.max_shadow_m) + h
    lo = np.array([P[:, 0].min() - reach, P[:, 1].min() - reach, params.table_z])
    hi = np.array([P[:, 0].max() + reach, P[:, 1].max() + reach, top + h])
    while True:
        shape = np.maximum(np.ceil((hi - lo) / h).astype(np.int64), 1)
        if int(np.prod(shape)) <= params.max_voxels:
            break
        h *= 1.25
    origin = lo + 0.5 * h
    axes = [origin[k] + h * np.arange(shape[k]) for k in range(3)]
    unknown = ~maps.seen_free_grid(axes)
    # Boundary: unknown voxels with a free 6-neighbour. Outside the grid is free, except below
    # the table (the bottom pad layer), which is not space a gripper can come from.
    padded = np.pad(unknown, 1, constant_values=False)
    padded[:, :, 0] = True
    core = ndimage.binary_erosion(padded, structure=ndimage.generate_binary_structure(3, 1),
                                  border_value=0)[1:-1, 1:-1, 1:-1]
    edge = unknown & ~core
    return UnknownSpace(boundary=origin + h * np.argwhere(edge), voxel_m=float(h),
                        origin=origin, unknown=unknown, n_views=int(maps.directions.shape[0]))
