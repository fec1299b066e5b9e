"""A voxel occupancy grid (free / occupied / unknown) of the workspace around the object.

The grid is what a volumetric next-best-view planner knows (Breyer et al. 2022,
ethz-asl/active_grasp; Isler et al. 2016; Delmerico et al. 2018): every voxel is

* **occupied** when a fused model point lies in it;
* **free** when some registered scan's ray passed through it: the sensor is orthographic
  along the view direction ``d`` (object -> sensor), so a ray is a line parallel to ``d``
  and it sees the first surface from the sensor's side; a voxel in front of that surface
  (``x . d`` larger) is free, and a ray with no return at all (it missed the object and
  met the black table) frees its whole column;
* **unknown** otherwise: behind what was seen, or never in a scan.

Each registered scan is carved in with :meth:`OccupancyGrid.integrate`: the fused cloud's
points are projected along ``d`` onto a pixel grid (pixel = voxel size); a pixel's depth is
its front-most point, widened to the 3 x 3 neighbourhood so that the no-returns beside a
surface (grazing angles beyond the sensor's limit, dropouts) carve nothing. The whole
fused cloud is projected, not just the new scan's points: every fused point is a surface
point lying at or behind the scan's first hit in its pixel, so the front-most depth is the
scan's own wherever the scan returned, and a pixel where only other views returned carves
nothing (conservative). No per-scan bookkeeping of the fusion is needed.

The gain of a candidate view (:meth:`OccupancyGrid.gain`) is the unknown volume its rays
would reveal: unknown voxels in front of the front-most occupied voxel of their pixel
(active_grasp's information gain: unknown voxels a ray traverses before it hits the
surface). ``weighting="occlusion"`` instead weights the k-th unknown voxel along a ray by
``p_free ** k`` (Isler et al.'s occlusion-aware gain; unknown space may hide surface).

Everything is vectorised numpy (``np.maximum.at`` into per-candidate depth images and one
``scipy.ndimage.maximum_filter``); no KD-tree. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

from common.geometry import as_points

__all__ = ["OccupancyParams", "OccupancyGrid", "UNKNOWN", "FREE", "OCCUPIED", "view_basis"]

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


@dataclass(frozen=True)
class OccupancyParams:
    """How the workspace grid is laid out (defaults written once, here).

    Attributes
    ----------
    voxel_m : float
        Voxel edge, metres (the smallest used; grown when the grid would exceed
        ``max_voxels``).
    margin_fraction : float
        The grid is the first scan's bounding box grown by this fraction of its largest
        extent on every side (the unseen part of the object lies beyond what one view saw).
    min_margin_m : float
        Smallest such margin, metres.
    table_z : float or None
        Height of the table in the model frame (the scanner's world frame: objects rest on
        ``z = 0``); the grid starts there. ``None``: the lowest seen point minus the margin.
    max_voxels : int
        Largest number of voxels.
    chunk_elements : int
        Voxel x candidate products per vectorised block in :meth:`OccupancyGrid.gain`
        (bounds memory: about 6 float64 temporaries each).
    """

    voxel_m: float = 0.003
    margin_fraction: float = 0.5
    min_margin_m: float = 0.01
    table_z: float | None = 0.0
    max_voxels: int = 120_000
    chunk_elements: int = 4_000_000

    def __post_init__(self):
        for name in ("voxel_m", "margin_fraction", "min_margin_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0) or (name == "voxel_m" and v <= 0):
                raise ValueError(f"OccupancyParams.{name}: expected a finite value "
                                 f"{'> 0' if name == 'voxel_m' else '>= 0'}, got {v!r}")
        if self.max_voxels < 8 or self.chunk_elements < 1:
            raise ValueError(f"OccupancyParams: expected max_voxels >= 8 and chunk_elements "
                             f">= 1, got {self.max_voxels!r} and {self.chunk_elements!r}")


def view_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(e1, e2)`` completing unit ``d`` (m, 3) or (3,) to a right-handed
    frame: the image axes of an orthographic view along ``d``."""
    d = np.asarray(d, dtype=np.float64)
    one = d.ndim == 1
    D = d.reshape(-1, 3)
    helper = np.zeros_like(D)
    helper[np.arange(len(D)), np.argmin(np.abs(D), axis=1)] = 1.0
    e1 = np.cross(D, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(D, e1)
    return (e1[0], e2[0]) if one else (e1, e2)


class OccupancyGrid:
    """Free / occupied / unknown voxels of an axis-aligned box in the model frame.

    Parameters
    ----------
    lo, hi : (3,) float64
        Box corners, metres.
    voxel_m : float
        Voxel edge, metres.
    params : OccupancyParams
    """

    def __init__(self, lo, hi, voxel_m: float, params: OccupancyParams = OccupancyParams()):
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
            raise ValueError(f"OccupancyGrid: expected (3,) corners with hi > lo, got {lo} "
                             f"and {hi}")
        self.params = params
        self.voxel_m = float(voxel_m)
        self.shape = tuple(int(x) for x in np.maximum(np.ceil((hi - lo) / voxel_m), 1))
        self.lo = lo
        self.hi = lo + np.array(self.shape) * voxel_m
        self.centre = 0.5 * (self.lo + self.hi)
        n = int(np.prod(self.shape))
        self.free = np.zeros(n, dtype=bool)
        self.occupied = np.zeros(n, dtype=bool)
        ii, jj, kk = np.meshgrid(*(np.arange(s) for s in self.shape), indexing="ij")
        #: (n, 3) voxel centres relative to :attr:`centre`, metres (C order of ``shape``).
        self.centres = (np.column_stack([ii.ravel(), jj.ravel(), kk.ravel()]) + 0.5) \
            * voxel_m + self.lo - self.centre
        #: Image half-width in pixels: every voxel of the box projects inside it.
        self.half_px = int(np.ceil(0.5 * np.linalg.norm(self.hi - self.lo) / voxel_m)) + 1
        self.n_integrated = 0

    # -- construction -------------------------------------------------------------------
    @classmethod
    def around(cls, points, params: OccupancyParams = OccupancyParams()) -> OccupancyGrid:
        """The workspace box around a first scan's points ``(n, 3)`` (model frame, metres)."""
        P = as_points(points, "points", allow_empty=False)
        lo, hi = P.min(axis=0), P.max(axis=0)
        margin = max(params.min_margin_m, params.margin_fraction * float((hi - lo).max()))
        lo = lo - margin
        hi = hi + margin
        if params.table_z is not None:
            lo[2] = min(float(params.table_z), float(P[:, 2].min()) - params.voxel_m)
        voxel = params.voxel_m
        n = float(np.prod((hi - lo) / voxel))
        if n > params.max_voxels:
            voxel *= (n / params.max_voxels) ** (1.0 / 3.0)
        return cls(lo, hi, voxel, params)

    # -- state --------------------------------------------------------------------------
    @property
    def n_voxels(self) -> int:
        return int(self.free.shape[0])

    def state(self) -> np.ndarray:
        """``(n,) int8`` per voxel: :data:`OCCUPIED` > :data:`FREE` > :data:`UNKNOWN`."""
        s = np.full(self.n_voxels, UNKNOWN, dtype=np.int8)
        s[self.free] = FREE
        s[self.occupied] = OCCUPIED
        return s

    def counts(self) -> dict:
        s = self.state()
        return {"unknown": int((s == UNKNOWN).sum()), "free": int((s == FREE).sum()),
                "occupied": int((s == OCCUPIED).sum()), "voxel_m": self.voxel_m,
                "shape": list(self.shape)}

    def voxel_index(self, points) -> tuple[np.ndarray, np.ndarray]:
        """``(flat index (n,), inside (n,) bool)`` of points (model frame); index is 0 where
        outside."""
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ijk = np.floor((P - self.lo) * (1.0 / self.voxel_m)).astype(np.int64)
        nx, ny, nz = self.shape
        i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (k >= 0) & (k < nz)
        flat = np.where(inside, (i * ny + j) * nz + k, 0)
        return flat, inside

    def state_at(self, points, state: np.ndarray | None = None) -> np.ndarray:
        """``(n,) int8`` state of the voxels holding ``points``; -1 outside the box.
        ``state``: :meth:`state`, when the caller has it already."""
        flat, inside = self.voxel_index(points)
        s = (self.state() if state is None else state)[flat]
        s[~inside] = -1
        return s

    def set_points(self, points) -> None:
        """Mark the voxels holding model points ``(n, 3)`` occupied (the fused cloud)."""
        flat, inside = self.voxel_index(as_points(points, "points"))
        self.occupied[:] = False
        self.occupied[flat[inside]] = True

    # -- carving ------------------------------------------------------------------------
    def _pixels(self, X_rel: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
        """Flat pixel index of relative points on the (2h+1)^2 image of axes e1, e2 (-1
        outside the image)."""
        h = self.half_px
        w = 2 * h + 1
        u = np.floor(X_rel @ e1 / self.voxel_m + 0.5).astype(np.int64) + h
        v = np.floor(X_rel @ e2 / self.voxel_m + 0.5).astype(np.int64) + h
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < w)
        return np.where(ok, u * w + v, -1)

    def integrate(self, points, direction) -> int:
        """Carve one registered view into the grid.

        Parameters
        ----------
        points : (n, 3) float64
            The fused cloud after the view (model frame, metres).
        direction : (3,) float64
            The view's registered direction ``d`` (object -> sensor; the z axis of its
            recovered ``T_world_sensor``).

        Returns
        -------
        int
            Voxels newly marked free.
        """
        P = as_points(points, "points")
        d = np.asarray(direction, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
            raise ValueError(f"direction: expected a finite non-zero (3,) vector, got {d!r}")
        d = d / np.linalg.norm(d)
        e1, e2 = view_basis(d)
        w = 2 * self.half_px + 1
        depth = np.full(w * w, -np.inf)
        Prel = P - self.centre
        pix = self._pixels(Prel, e1, e2)
        ok = pix >= 0
        np.maximum.at(depth, pix[ok], Prel[ok] @ d)
        front = maximum_filter(depth.reshape(w, w), size=3, mode="constant",
                               cval=-np.inf).ravel()
        cand = np.flatnonzero(~self.free & ~self.occupied)
        X = self.centres[cand]
        vpix = self._pixels(X, e1, e2)
        s = X @ d
        newly = s - 0.5 * self.voxel_m > front[vpix]
        self.free[cand[newly]] = True
        self.set_points(P)
        self.n_integrated += 1
        return int(newly.sum())

    # -- what a candidate view would see ------------------------------------------------
    def _project(self, X, D, E1, E2) -> tuple[np.ndarray, np.ndarray]:
        """``(depth, pixel)``, each (k, m), of centred points ``X`` (k, 3) in the orthographic
        images along ``D`` (m, 3) with image axes ``E1``, ``E2`` (:func:`view_basis`)."""
        w = 2 * self.half_px + 1
        U = np.floor(X @ E1.T / self.voxel_m + 0.5).astype(np.int64) + self.half_px
        V = np.floor(X @ E2.T / self.voxel_m + 0.5).astype(np.int64) + self.half_px
        return X @ D.T, U * w + V

    def front_images(self, directions) -> np.ndarray:
        """Per candidate direction, the depth image of the front-most occupied voxel.

        Parameters
        ----------
        directions : (m, 3) float64
            Unit candidate directions (object -> sensor).

        Returns
        -------
        (m, w * w) float64
            ``x . d`` (relative to :attr:`centre`) of the front-most occupied voxel centre
            per pixel, widened by one pixel (the voxels are a thin shell); ``-inf`` where a
            ray meets nothing occupied.
        """
        D = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        w = 2 * self.half_px + 1
        Xo = self.centres[self.occupied]
        E1, E2 = view_basis(D)
        img = np.full((len(D), w * w), -np.inf)
        if len(Xo) == 0:
            return img
        step = max(1, self.params.chunk_elements // max(len(Xo), 1))
        for a in range(0, len(D), step):
            b = min(len(D), a + step)
            S, pix = self._project(Xo, D[a:b], E1[a:b], E2[a:b])
            flat = (np.arange(a, b) * (w * w))[None, :] + pix
            np.maximum.at(img.reshape(-1), flat.ravel(), S.ravel())
        img = maximum_filter(img.reshape(len(D), w, w), size=(1, 3, 3), mode="constant",
                             cval=-np.inf).reshape(len(D), w * w)
        return img

    def front_share(self, directions) -> np.ndarray:
        """Per candidate direction, the share of its image of the non-free region (one pixel
        a voxel, orthographic) whose front-most non-free voxel is occupied: how much of what
        a scan from there would meet is surface the model already holds (what registration
        pairs with), against surface nobody has seen. 0 where the image is empty.

        Parameters
        ----------
        directions : (m, 3) float64
            Unit candidate directions (object -> sensor).

        Returns
        -------
        (m,) float64 in [0, 1]
        """
        D = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        solid = ~self.free | self.occupied
        X = self.centres[solid]
        occ = self.occupied[solid]
        out = np.zeros(len(D))
        if len(X) == 0 or len(D) == 0:
            return out
        w = 2 * self.half_px + 1
        E1, E2 = view_basis(D)
        step = max(1, self.params.chunk_elements // len(X))
        for a in range(0, len(D), step):
            b = min(len(D), a + step)
            S, pix = self._project(X, D[a:b], E1[a:b], E2[a:b])
            flat = (np.arange(b - a) * (w * w))[None, :] + pix
            front = np.full((b - a) * w * w, -np.inf)
            np.maximum.at(front, flat.ravel(), S.ravel())
            front_occ = np.full((b - a) * w * w, -np.inf)
            np.maximum.at(front_occ, flat[occ].ravel(), S[occ].ravel())
            front, front_occ = front.reshape(b - a, -1), front_occ.reshape(b - a, -1)
            hit = np.isfinite(front)
            # Carving stops short of a surface: a skin of unknown voxels up to a voxel
            # thick (sqrt(3) along a diagonal) lies on what the views saw.
            held = hit & (front_occ >= front - 2.0 * self.voxel_m)
            out[a:b] = held.sum(axis=1) / np.maximum(hit.sum(axis=1), 1)
        return out

    def gain(self, directions, weighting: str = "unknown", p_free: float = 0.5,
             mask: np.ndarray | None = None, front: np.ndarray | None = None) -> np.ndarray:
        """Unknown volume each candidate view would reveal, m^3.

        Parameters
        ----------
        directions : (m, 3) float64
            Unit candidate directions (object -> sensor).
        weighting : {"unknown", "occlusion"}
            ``"unknown"``: every unknown voxel in front of its pixel's front-most occupied
            voxel counts fully. ``"occlusion"``: the k-th unknown voxel along the ray (k = 0
            nearest the sensor) counts ``p_free ** k``.
        p_free : float
            Probability that an unknown voxel is empty (``"occlusion"`` only).
        mask : (n,) bool, optional
            Count only these voxels (e.g. a region of interest).
        front : (m, w*w) float64, optional
            :meth:`front_images` of ``directions``, when the caller has it already.

        Returns
        -------
        (m,) float64
        """
        if weighting not in ("unknown", "occlusion"):
            raise ValueError(f"weighting: expected 'unknown' or 'occlusion', got {weighting!r}")
        D = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        unknown = ~self.free & ~self.occupied
        if mask is not None:
            unknown &= np.asarray(mask, dtype=bool)
        Xu = self.centres[unknown]
        out = np.zeros(len(D))
        if len(Xu) == 0 or len(D) == 0:
            return out
        if front is None:
            front = self.front_images(D)
        E1, E2 = view_basis(D)
        step = max(1, self.params.chunk_elements // len(Xu))
        vol = self.voxel_m ** 3
        for a in range(0, len(D), step):
            b = min(len(D), a + step)
            S, pix = self._project(Xu, D[a:b], E1[a:b], E2[a:b])
            vis = S > np.take_along_axis(front[a:b].T, pix, axis=0)
            if weighting == "unknown":
                out[a:b] = vis.sum(axis=0) * vol
                continue
            for c in range(b - a):  # rank of each visible voxel along its ray
                idx = np.flatnonzero(vis[:, c])
                if idx.size == 0:
                    continue
                order = np.lexsort((-S[idx, c], pix[idx, c]))
                p = pix[idx, c][order]
                start = np.r_[0, np.flatnonzero(p[1:] != p[:-1]) + 1]
                rank = np.arange(p.size) - np.repeat(start, np.diff(np.r_[start, p.size]))
                out[a + c] = float((p_free ** rank).sum()) * vol
        return out

    def visible(self, points, directions, front: np.ndarray | None = None,
                tol_m: float | None = None) -> np.ndarray:
        """Whether each point would be in view of each candidate: nothing occupied in front.

        Parameters
        ----------
        points : (k, 3) float64
            Model-frame points, metres.
        directions : (m, 3) float64
        front : (m, w*w) float64, optional
            :meth:`front_images` of ``directions``.
        tol_m : float, optional
            A point this far behind the front-most occupied voxel still counts (default one
            voxel: the point's own surface).

        Returns
        -------
        (k, m) bool
        """
        D = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        Q = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.centre
        if front is None:
            front = self.front_images(D)
        tol = self.voxel_m if tol_m is None else tol_m
        w = 2 * self.half_px + 1
        E1, E2 = view_basis(D)
        U = np.floor(Q @ E1.T / self.voxel_m + 0.5).astype(np.int64) + self.half_px
        V = np.floor(Q @ E2.T / self.voxel_m + 0.5).astype(np.int64) + self.half_px
        inside = (U >= 0) & (U < w) & (V >= 0) & (V < w)
        pix = np.clip(U, 0, w - 1) * w + np.clip(V, 0, w - 1)
        f = np.take_along_axis(front.T, pix, axis=0)
        return ~inside | (Q @ D.T >= f - tol)
