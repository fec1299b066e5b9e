"""Model-based next-view strategies: volumetric information gain and predicted contacts.

The report's vote (``seed``) sees only the patch normals. The strategies here also take
the fused model through an observe hook, called by :class:`services.planner.planner.Planner`
once per scan, before ``choose``::

    strategy.observe(Observation(...))    # what the scan changed (see Observation)
    strategy.choose(normals, sphere, seen, excluded, feasible) -> VoteResult

A strategy without ``observe`` (``seed``, ``random``, ``fixed``) is called exactly as before.

``ig`` -- volumetric information gain, the baseline of active-perception grasping systems
(Breyer et al. 2022, ethz-asl/active_grasp; Isler et al. 2016; Delmerico et al. 2018): an
occupancy grid of the workspace above the table (:mod:`services.planner.occupancy`) is
carved by every registered scan from its recovered sensor pose; the next view is the
candidate whose rays would reveal the most unknown volume.

``antipodal`` -- antipodal coverage, two views ahead (this project). A two-finger grasp needs
two opposed contacts, each seen well enough to hold patches. The strategy predicts such pairs
from what the robot knows: the hull of the non-free region of the occupancy grid (its surface
voxels, outward normals from the smoothed solid indicator) and the seen patches; from every
element it walks the inward line ``p - t n`` through the grid to where it leaves into free
space, where the partner contact lies (an unseen partner is assumed ideally opposed). Each
pair is weighted by how close its predicted quality (the report's ``Q = (Qf + Qd) / 2``, the
grasp stage's friction cone and span, about the current centroid) comes to the threshold. A
candidate view ``v`` samples a contact of normal ``n`` by ``g(d_v . n)`` (0 beyond the
sensor's usable incidence, 1 when facing) if nothing occupied is in front of it; a pair
completes with a small chance per newly observed share of its worse-seen side, combined as a
noisy-or over the pairs: ``P(one view)``, and ``P(this view, then the best second)`` over a
shortlist. The score is ``(1 - l) P1 + l P2`` plus a share of the normalised information gain,
times ``min(1, front share / 0.2)`` (the part of the view's image of the non-free region the
model already holds: a view meeting only unseen surface would share nothing to register on;
opt-in beside it, the predicted chance that the view's scan registers, ``registrable_share``),
minus a small travel term; views near one that failed to register are discounted. No
object is special-cased; the parameters were set on the block, the stone and the YCB foam
brick only (docs/results_suite.md).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter

from common.params import DEFAULTS
from common.viewsphere import ViewSphere
from services.planner.occupancy import FREE, OccupancyGrid, OccupancyParams
from services.planner.voting import VoteResult

__all__ = ["Observation", "IgParams", "AntipodalParams", "IgStrategy", "AntipodalStrategy",
           "MODEL_STRATEGIES", "make_model_strategy", "travel_deg", "great_circle_deg"]

#: Strategies of this module (``make_strategy`` accepts these names).
MODEL_STRATEGIES = ("ig", "antipodal")


@dataclass(frozen=True)
class Observation:
    """What one scan changed, as a strategy's ``observe`` hook receives it.

    Attributes
    ----------
    row : int
        Row (of the view sphere) of the view just scanned; the sensor is there now.
    accepted : bool
        Whether the scan registered; when False only ``row`` is meaningful.
    direction : (3,) float64 or None
        Registered viewing direction (object -> sensor) in the model frame: the z axis of
        the ``RegistrationReport.T_world_sensor``.
    points : (n, 3) float64 or None
        The fused cloud after the scan (``FusedCloud.points``), model frame, metres.
    view_dirs : (n, 3) float64 or None
        ``FusedCloud.view_dirs``: per point, the sum of the directions that saw it.
    patch_centres, patch_normals : (k, 3) float64 or None
        The new cloud's grasping patches (``Patches.centres``, ``Patches.normals``).
    patch_points : (k,) float64 or None
        ``Patches.n_points``.
    mu, max_width_m : float or None
        The friction coefficient and gripper span the grasp stage scored the scan's grasps
        with (``GraspSet.mu``, ``GraspSet.max_width_m``: its ``GraspParams``), so a strategy
        predicts grasps with the gripper that will be judged, in process and over Zenoh.
    """

    row: int
    accepted: bool
    direction: np.ndarray | None = None
    points: np.ndarray | None = None
    view_dirs: np.ndarray | None = None
    patch_centres: np.ndarray | None = None
    patch_normals: np.ndarray | None = None
    patch_points: np.ndarray | None = None
    mu: float | None = None
    max_width_m: float | None = None


def great_circle_deg(a, b) -> float:
    """Angle between unit directions ``a`` and ``b`` (3,), degrees."""
    return float(np.degrees(np.arccos(np.clip(float(np.dot(a, b)), -1.0, 1.0))))


def travel_deg(views: list[dict]) -> float:
    """Sensor travel of a run: the sum of great-circle angles between consecutive views
    (every scan taken, registered or not), degrees. ``views``: dicts with
    ``azimuth_deg``/``elevation_deg`` (``RunResult.views``)."""
    from common.geometry import direction_from_azel

    if len(views) < 2:
        return 0.0
    d = direction_from_azel(np.array([v["azimuth_deg"] for v in views]),
                            np.array([v["elevation_deg"] for v in views]), degrees=True)
    cos = np.clip(np.einsum("ij,ij->i", d[1:], d[:-1]), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).sum())


def _candidates(sphere: ViewSphere, seen, excluded, feasible) -> np.ndarray:
    cand = np.ones(len(sphere), dtype=bool)
    cand[list(seen)] = False
    cand[list(excluded)] = False
    if feasible is not None and (cand & np.asarray(feasible, dtype=bool)).any():
        cand &= np.asarray(feasible, dtype=bool)
    return cand


def _farthest(sphere: ViewSphere, cand: np.ndarray, seen, excluded) -> int:
    visited = sorted(set(seen) | set(excluded))
    if not visited:
        return int(np.flatnonzero(cand)[0])
    near = (sphere.directions @ sphere.directions[visited].T).max(axis=1)
    near[~cand] = np.inf
    return int(np.argmin(near))


#: Spheres with more candidates than this are searched coarse to fine.
COARSE_LIMIT = 200


def _search_rows(sphere: ViewSphere, idx: np.ndarray, evaluate, top: int = 2,
                 radius_deg: float = 10.0):
    """Candidate rows to score and their scores: all of ``idx`` on small spheres; on large
    ones (> :data:`COARSE_LIMIT`) the candidates nearest a geodesic set of directions (about
    90 over the hemisphere), then also every candidate within ``radius_deg`` of the ``top``
    best of those, scored together. ``evaluate(rows) -> (len(rows),) scores``."""
    if len(idx) <= COARSE_LIMIT:
        return idx, evaluate(idx)
    from common.viewsphere import make_view_sphere

    ref = make_view_sphere("geodesic2").directions
    D = sphere.directions[idx]
    coarse = np.unique(idx[np.argmax(ref @ D.T, axis=1)])
    score = evaluate(coarse)
    best = coarse[np.argsort(-score, kind="stable")[:top]]
    near = idx[(D @ sphere.directions[best].T).max(axis=1) >= np.cos(np.radians(radius_deg))]
    rows = np.union1d(coarse, near)
    return rows, evaluate(rows)


class _GridStrategy:
    """Keeps the occupancy grid and the sensor's position up to date from observations."""

    def __init__(self, occupancy: OccupancyParams):
        self.occupancy = occupancy
        self.grid: OccupancyGrid | None = None
        self.current_row: int | None = None
        self.seen_dirs: list[np.ndarray] = []
        self.last: Observation | None = None
        self.observe_ms = 0.0

    def observe(self, obs: Observation) -> None:
        t0 = time.perf_counter()
        self.current_row = int(obs.row)
        if obs.accepted and obs.points is not None and len(obs.points):
            if obs.direction is None:
                raise ValueError("Observation.direction: expected the registered (3,) view "
                                 "direction of an accepted scan, got None")
            d = np.asarray(obs.direction, dtype=np.float64)
            if self.grid is None:
                self.grid = OccupancyGrid.around(obs.points, self.occupancy)
            self.grid.integrate(obs.points, d)
            self.seen_dirs.append(d / np.linalg.norm(d))
            self.last = obs
        self.observe_ms = 1e3 * (time.perf_counter() - t0)

    def _travel(self, sphere: ViewSphere) -> np.ndarray:
        """(m,) great-circle angle from the current view to each cell, radians."""
        if self.current_row is None:
            return np.zeros(len(sphere))
        c = sphere.directions[self.current_row]
        return np.arccos(np.clip(sphere.directions @ c, -1.0, 1.0))


@dataclass(frozen=True)
class IgParams:
    """``ig``: volumetric information gain (active_grasp's baseline).

    Attributes
    ----------
    occupancy : OccupancyParams
    weighting : {"unknown", "occlusion"}
        See :meth:`OccupancyGrid.gain`.
    travel_weight : float
        Utility = gain / max gain - travel_weight * travel / pi (active_grasp subtracts a
        motion cost; 0 is pure information gain).
    """

    occupancy: OccupancyParams = field(default_factory=OccupancyParams)
    weighting: str = "unknown"
    travel_weight: float = 0.0


class IgStrategy(_GridStrategy):
    """The unseen view whose rays would reveal the most unknown volume."""

    name = "ig"

    def __init__(self, params: IgParams = IgParams()):
        super().__init__(params.occupancy)
        self.params = params

    def choose(self, normals, sphere: ViewSphere, seen, excluded, feasible=None) -> VoteResult:
        cand = _candidates(sphere, seen, excluded, feasible)
        z = np.zeros(len(sphere))
        if not cand.any():
            return VoteResult(z, z, cand, None, 0.0, 0, "no unseen view left")
        if self.grid is None:
            r = _farthest(sphere, cand, seen, excluded)
            return VoteResult(z, z, cand, r, 0.0, 0, "no model yet: farthest unvisited view")
        idx = np.flatnonzero(cand)
        travel = self._travel(sphere)
        gains = {}

        def evaluate(rows):
            g = self.grid.gain(sphere.directions[rows], self.params.weighting) * 1e6  # cm^3
            gains.update(zip(rows.tolist(), g.tolist(), strict=True))
            sc = g / g.max() if g.max() > 0 else np.zeros(len(rows))
            return sc - self.params.travel_weight * travel[rows] / np.pi

        rows, sc = _search_rows(sphere, idx, evaluate)
        chosen = int(rows[np.argmax(sc)])  # ties: the lowest row
        gain = np.zeros(len(sphere))
        gain[rows] = [gains[r] for r in rows.tolist()]
        score = np.zeros(len(sphere))
        score[rows] = sc
        return VoteResult(gain, score, cand, chosen, float(gain.sum()), 0,
                          f"information gain {gain[chosen]:.2f} cm^3 (most of {len(rows)} "
                          f"scored of {int(cand.sum())} candidates)")


@dataclass(frozen=True)
class AntipodalParams:
    """``antipodal``: antipodal coverage, two views ahead (module docstring).

    Set on the block, the stone and the foam brick only.

    Attributes
    ----------
    occupancy : OccupancyParams
    quality_threshold : float
        The report-Q threshold predicted pairs are judged against (``LoopParams.threshold``
        under the ``"report"`` criterion, else the report's default 0.75).

    The friction coefficient (the cone half-angle of ``Qf``) and the gripper span are not
    parameters here: they are the grasp stage's, read from each accepted scan's
    ``GraspSet`` (:attr:`Observation.mu`, :attr:`Observation.max_width_m`).
    quality_band : float
        A predicted pair counts fully at ``Q >= threshold``, linearly less down to
        ``threshold - quality_band``, not below.
    facing_lo, facing_hi : float
        ``g(c)``: 0 at ``c = d . n <= facing_lo``, 1 at ``c >= facing_hi``, linear between.
    normal_sigma_vox : float
        Gaussian smoothing (voxels) of the solid indicator whose gradient gives the hull's
        normals.
    shortlist : int
        Candidates kept (by one-view score, and by half-pair coverage) for the two-view
        look-ahead.
    pair_rate : float
        Chance that one fully observed predicted pair (weight 1) yields the grasp; the
        chances combine as a noisy-or, ``P = 1 - prod(1 - rate * w * coverage gain)``.
    lookahead_weight : float
        ``score = (1 - l) P(one view) + l max_v2 P(this view, then v2)``. 0.25: set for the
        strict registration (the default since session 10) on the block, the stone and the
        foam brick over scanner seeds 0-8 (session 11, docs/results_suite_notes.md); the
        two-view term is what draws the stone's decisions to horizon views that the strict
        rule turns down (session 9's study). 0.5 before (``NBV_DEFAULTS=session10``).
    ig_weight : float
        Share of the normalised information gain added to the score.
    executable_ig_weight : float
        ``ig_weight`` under the executable criterion (:func:`make_model_strategy`): there the
        space a view reveals is itself part of what ends the loop (the gripper's path must
        have been seen free), so the gain counts for more. 0.3: set on the block, the stone
        and the foam brick (docs/results_suite_notes.md: brick 2.50 -> 2.25 views on the
        17-cell sphere, the stone 4.25 / 4.38 -> 4.12 at ``x80`` / ``xmu3``, no tuning cell
        worse; 1.0 made the block worse, 2.12 -> 2.50).
    overlap_weight : float
        Share of the normalised predicted overlap (:meth:`AntipodalStrategy.overlap`).
    travel_weight : float
        Subtracted per pi radians of travel from the current view.
    rejected_near_deg : float
        A candidate's score is divided by ``1 + n``, ``n`` the views within this angle that
        failed to register (0: off).
    registrable_share : float
        Opt-in (0: off, the default). The chance that a candidate's scan registers,
        predicted from the grid: of the hull elements the view would see facing it (cosine
        >= ``registrable_facing``), the share already occupied (seen), divided by this and
        capped at 1; the view's grasp terms (not its travel) are scaled by it. The setting
        measured is 1/30, registration's own overlap gate (``RegistrationParams.
        min_overlap_divisor``: fewer than n/30 pairs is ``distinct``): it helps the held-out
        cans and costs the tuning objects over nine scanner seeds, so it is off
        (docs/results_suite_notes.md, session 6).
    registrable_facing : float
        ``RegistrationParams.min_facing``: registration keeps the model points facing the
        new view at least this much (cosine).
    max_elements : int
        Hull surface voxels used at most (thinned deterministically beyond).
    front_share_scale : float
        A candidate's score is scaled by ``min(1, share / this)``, ``share`` the part of its
        image of the non-free region whose front-most voxel is occupied
        (:meth:`~services.planner.occupancy.OccupancyGrid.front_share`): a view that would
        meet only surface nobody has seen shares nothing with the model to register on
        (``distinct``). 0.2: set for the strict registration (the default since session 10)
        on the block, the stone and the foam brick over scanner seeds 0-4 (summed mean views
        181.13 at 0.05, 170.12 at 0.2, 169.49 at 0.3, within noise of 0.2; held out, seeds
        0-4, 0.2: 149.00 against 188.01 at 0.05; docs/registration.md, "A planner set for the
        strict rule"). Under the lenient rule
        0.05 was best (seeds 0-4: 165.12, 0.1: 166.38, off: 167.50;
        docs/results_suite_notes.md, session 7; ``NBV_DEFAULTS=session9`` restores it).
        0 turns it off.
    """

    occupancy: OccupancyParams = field(default_factory=OccupancyParams)
    quality_threshold: float = 0.75
    quality_band: float = 0.15
    facing_lo: float = 0.45
    facing_hi: float = 0.9
    normal_sigma_vox: float = 1.0
    pair_rate: float = 0.02
    shortlist: int = 24
    lookahead_weight: float = 0.5 if DEFAULTS in ("session9", "session10") else 0.25
    ig_weight: float = 0.1
    executable_ig_weight: float = 0.3
    overlap_weight: float = 0.0
    travel_weight: float = 0.02
    rejected_near_deg: float = 25.0
    registrable_share: float = 0.0
    registrable_facing: float = 0.1
    front_share_scale: float = 0.05 if DEFAULTS == "session9" else 0.2
    max_elements: int = 2000


class AntipodalStrategy(_GridStrategy):
    """See the two sides of the most promising predicted grasps (module docstring)."""

    name = "antipodal"

    def __init__(self, params: AntipodalParams = AntipodalParams()):
        super().__init__(params.occupancy)
        self.params = params
        self.last_terms: dict = {}

    def observe(self, obs: Observation) -> None:
        if obs.accepted and obs.points is not None and len(obs.points):
            for name in ("mu", "max_width_m"):
                v = getattr(obs, name)
                if v is None or not (float(v) > 0 and np.isfinite(v)):
                    raise ValueError(f"Observation.{name}: expected the grasp stage's "
                                     f"{name} > 0 (GraspSet.{name}, sent by nbv-grasp with "
                                     f"schema version 3 or later), got {v!r}")
        super().observe(obs)

    def _g(self, c: np.ndarray) -> np.ndarray:
        p = self.params
        return np.clip((c - p.facing_lo) / (p.facing_hi - p.facing_lo), 0.0, 1.0)

    def _normal_field(self) -> np.ndarray:
        """(n, 3) minus the gradient of the smoothed solid indicator, per voxel (cached per
        grid update)."""
        grid = self.grid
        key = (id(grid), grid.n_integrated)
        if getattr(self, "_field_key", None) != key:
            solid = ~(grid.free & ~grid.occupied).reshape(grid.shape)
            sm = gaussian_filter(solid.astype(np.float64), self.params.normal_sigma_vox,
                                 mode="nearest")
            self._field = -np.stack(np.gradient(sm), axis=-1).reshape(-1, 3)
            self._field_key = key
        return self._field

    def hull(self):
        """Surface voxels of the non-free region (the hull the views allow so far).

        Returns
        -------
        flat : (e,) int64
            Voxel indices.
        normals : (e, 3) float64
            Outward unit normals (minus the gradient of the smoothed solid indicator).
        observed : (e,) float64
            How well the views taken sampled each element, ``max g(d . n)`` over the views
            for occupied voxels, 0 for unknown ones.
        """
        grid = self.grid
        shape = grid.shape
        free = grid.free.reshape(shape) & ~grid.occupied.reshape(shape)
        solid = ~free
        boundary = solid & binary_dilation(free, structure=np.ones((3, 3, 3), bool))
        field = self._normal_field()
        flat = np.flatnonzero(boundary.ravel())
        n = field[flat]
        ln = np.linalg.norm(n, axis=1)
        ok = ln > 1e-9
        flat, n = flat[ok], n[ok] / ln[ok, None]
        if len(flat) > self.params.max_elements:
            flat = flat[:: int(np.ceil(len(flat) / self.params.max_elements))]
            n = field[flat]
            n /= np.linalg.norm(n, axis=1, keepdims=True)
        observed = np.zeros(len(flat))
        occ = grid.occupied[flat]
        if self.seen_dirs and occ.any():
            observed[occ] = self._g(n[occ] @ np.array(self.seen_dirs).T).max(axis=1)
        return flat, n, observed

    def pairs(self):
        """Predicted antipodal pairs on the hull and the seen patches.

        Returns ``(pa, na, oa, pb, nb, ob, w)``: positions (model frame) and normals of both
        contacts, how well each is observed already, and each pair's weight.
        """
        p = self.params
        grid = self.grid
        obs = self.last
        flat, n, o = self.hull()
        pos = grid.centres[flat] + grid.centre
        if obs is not None and obs.patch_centres is not None and len(obs.patch_centres):
            Nc = np.asarray(obs.patch_normals, np.float64)
            Nc = Nc / np.linalg.norm(Nc, axis=1, keepdims=True)
            pos = np.vstack([pos, np.asarray(obs.patch_centres, np.float64)])
            n = np.vstack([n, Nc])
            o = np.concatenate([o, np.ones(len(Nc))])
        # Walk each element's inward line to where it leaves the non-free region.
        step = grid.voxel_m
        mu, span = float(obs.mu), float(obs.max_width_m)  # the grasp stage's gripper
        reach = min(span, float(np.linalg.norm(grid.hi - grid.lo)))
        t = np.arange(1.5 * grid.voxel_m, reach + 1e-12, step)
        S = grid.state_at((pos[:, None, :] - t[None, :, None] * n[:, None, :]).reshape(-1, 3),
                          grid.state())
        S = S.reshape(len(pos), len(t))
        stop = (S == FREE) | (S == -1)
        exits = stop.any(axis=1) & (np.argmax(stop, axis=1) > 0)
        first = np.argmax(stop, axis=1)
        a = np.flatnonzero(exits & (S[np.arange(len(pos)), first] == FREE))
        tb = t[first[a] - 1]
        pb = pos[a] - tb[:, None] * n[a]
        fb, inside = grid.voxel_index(pb)
        # The far contact's normal and observation: of its voxel (smoothed gradient field).
        nb = self._normal_field()[fb]
        ln = np.linalg.norm(nb, axis=1)
        good = inside & (ln > 1e-9)
        a, pb, fb, nb = a[good], pb[good], fb[good], nb[good] / ln[good, None]
        ob = np.zeros(len(a))
        occ = grid.occupied[fb]
        if self.seen_dirs and occ.any():
            ob[occ] = self._g(nb[occ] @ np.array(self.seen_dirs).T).max(axis=1)
        pa, na, oa = pos[a], n[a], o[a]
        # Predicted quality about the current cloud's centroid and radius.
        P = np.asarray(obs.points, np.float64)
        g0 = P.mean(axis=0)
        m = float(np.sqrt(((P - g0) ** 2).sum(axis=1).max()))
        axis = pb - pa
        width = np.linalg.norm(axis, axis=1)
        u = axis / np.maximum(width, 1e-12)[:, None]
        # An unseen far contact's normal is not the hull's (the hull there may be the
        # object's shadow): assume the ideal partner, facing straight back along the axis.
        nb[~occ] = u[~occ]
        alpha = np.arctan(mu)
        th_a = np.arccos(np.clip(-(na * u).sum(axis=1), -1, 1))
        th_b = np.arccos(np.clip((nb * u).sum(axis=1), -1, 1))
        qf = 1.0 - (th_a + th_b) / (2.0 * alpha)
        dist = np.linalg.norm(np.cross(u, g0 - pa), axis=1)
        qd = (m - dist) / m if m > 0 else np.zeros(len(pa))
        q = 0.5 * (qf + qd)
        lo = p.quality_threshold - p.quality_band
        w = np.clip((q - lo) / max(p.quality_band, 1e-9), 0.0, 1.0)
        w[(th_a >= alpha) | (th_b >= alpha) | (width > span)] = 0.0
        keep = w > 0
        return pa[keep], na[keep], oa[keep], pb[keep], nb[keep], ob[keep], w[keep]

    def overlap(self, directions, front) -> np.ndarray:
        """(m,) predicted overlap with the model: how well each candidate would see the
        occupied hull surface (sum of ``g(d . n)`` over visible occupied elements), the
        surface ICP registers the new view on."""
        flat, n, _ = self.hull()
        occ = self.grid.occupied[flat]
        if not occ.any():
            return np.zeros(len(directions))
        pts = self.grid.centres[flat[occ]] + self.grid.centre
        return self._coverage(pts, n[occ], directions, front).sum(axis=0)

    def facing_hull(self, directions, front):
        """The hull elements each candidate would see facing it, as registration keeps
        model points (cosine >= ``registrable_facing``, nothing occupied in front).

        Returns ``(pos, normals, occupied, seen)``: (e, 3) model-frame positions and (e, 3)
        outward normals of the hull elements, (e,) bool already occupied, (e, m) bool."""
        flat, n, _ = self.hull()
        pos = self.grid.centres[flat] + self.grid.centre
        seen = (self.grid.visible(pos, directions, front)
                & ((n @ directions.T) >= self.params.registrable_facing))
        return pos, n, self.grid.occupied[flat], seen

    def registrable(self, directions, front) -> np.ndarray:
        """(m,) predicted overlap share of each candidate's scan: of the hull elements it
        would see facing it, the share the model already holds (occupied). Registration
        pairs a new scan's points with the model's; below its n/30 gate it refuses the scan
        (``distinct``)."""
        _, _, occ, seen = self.facing_hull(directions, front)
        n_occ = seen[occ].sum(axis=0)
        return n_occ / np.maximum(seen.sum(axis=0), 1)

    def _coverage(self, pts, nrm, directions, front):
        """(k, m) how well each candidate would sample each contact (0 when occluded)."""
        g = self._g(nrm @ directions.T)
        vis = self.grid.visible(pts, directions, front)
        return g * vis

    def _scores(self, D: np.ndarray, travel: np.ndarray, pairs) -> tuple:
        """``(score, P one view, P two views, gain m^3)``, each (m,), of candidate
        directions ``D`` (m, 3); ``travel`` (m,) radians from the current view."""
        p = self.params
        front = self.grid.front_images(D)
        ig = self.grid.gain(D, front=front)
        pa, na, oa, pb, nb, ob, w = pairs
        one = np.zeros(len(D))
        two = np.zeros(len(D))
        if len(w):
            Ga = self._coverage(pa, na, D, front)
            Gb = self._coverage(pb, nb, D, front)
            base = np.minimum(oa, ob)
            A = np.maximum(oa[:, None], Ga)
            B = np.maximum(ob[:, None], Gb)
            rw = p.pair_rate * w[:, None]

            def p_success(cov):  # noisy-or over the pairs' newly observed share
                return 1.0 - np.exp(np.log1p(-rw * np.clip(cov - base[:, None], 0, 1)).sum(0))

            one = p_success(np.minimum(A, B))
            half = (w[:, None] * (np.maximum(A - oa[:, None], B - ob[:, None]))).sum(axis=0)
            k = min(p.shortlist, len(D))
            short = np.union1d(np.argsort(-one, kind="stable")[:k],
                               np.argsort(-half, kind="stable")[:k])
            for c in short:
                two[c] = p_success(np.minimum(np.maximum(A[:, [c]], Ga[:, short]),
                                              np.maximum(B[:, [c]], Gb[:, short]))).max()
            two = np.maximum(two, one)
        score = (1.0 - p.lookahead_weight) * one + p.lookahead_weight * two
        if ig.max() > 0:
            score = score + p.ig_weight * ig / ig.max()
        if p.overlap_weight > 0:
            ov = self.overlap(D, front)
            if ov.max() > 0:
                score = score + p.overlap_weight * ov / ov.max()
        if p.registrable_share > 0:
            score = score * np.minimum(1.0, self.registrable(D, front) / p.registrable_share)
        if p.front_share_scale > 0:
            score = score * np.minimum(1.0, self.grid.front_share(D) / p.front_share_scale)
        score = score - p.travel_weight * travel / np.pi
        return score, one, two, ig

    def choose(self, normals, sphere: ViewSphere, seen, excluded, feasible=None) -> VoteResult:
        cand = _candidates(sphere, seen, excluded, feasible)
        z = np.zeros(len(sphere))
        if not cand.any():
            return VoteResult(z, z, cand, None, 0.0, 0, "no unseen view left")
        if self.grid is None:
            r = _farthest(sphere, cand, seen, excluded)
            return VoteResult(z, z, cand, r, 0.0, 0, "no model yet: farthest unvisited view")
        idx = np.flatnonzero(cand)
        travel = self._travel(sphere)
        pairs = self.pairs()
        terms: dict = {}

        def evaluate(rows):
            sc, one, two, ig = self._scores(sphere.directions[rows], travel[rows], pairs)
            terms.update({r: (o, t, g)
                          for r, o, t, g in zip(rows.tolist(), one, two, ig, strict=True)})
            return sc

        rows, score_rows = _search_rows(sphere, idx, evaluate)
        if self.params.rejected_near_deg > 0 and len(excluded):
            # Views near a view ICP turned down are likely unregistrable too.
            near = (sphere.directions[rows] @ sphere.directions[list(excluded)].T
                    >= np.cos(np.radians(self.params.rejected_near_deg))).sum(axis=1)
            score_rows = np.where(score_rows > 0, score_rows / (1.0 + near),
                                  score_rows * (1.0 + near))
        k = int(np.argmax(score_rows))  # ties: the lowest row
        chosen = int(rows[k])
        one_c, two_c, ig_c = terms[chosen]
        n_pairs = int(len(pairs[-1]))
        votes = np.zeros(len(sphere))
        votes[rows] = [terms[r][0] for r in rows.tolist()]
        scores = np.zeros(len(sphere))
        scores[rows] = score_rows
        self.last_terms = {"pairs": n_pairs, "one": float(one_c), "two": float(two_c)}
        why = ("antipodal coverage" if max(one_c, two_c) > 0
               else "no predicted grasp: information gain")
        return VoteResult(votes, scores, cand, chosen, float(votes.sum()), n_pairs,
                          f"{why}: score {score_rows[k]:.3f} ({n_pairs} pairs, P one view "
                          f"{one_c:.2f}, two views {two_c:.2f}), gain {ig_c * 1e6:.2f} cm^3, "
                          f"{len(rows)} of {len(idx)} candidates scored")


def make_model_strategy(name: str, loop, seed: int = 0):
    """``ig`` or ``antipodal`` for the loop conditions ``loop`` (``LoopParams``). The gripper
    (friction coefficient, span) comes with every scan's ``GraspSet``: the grasp stage's."""
    from common.params import CRITERIA

    if name == "ig":
        return IgStrategy(IgParams())
    if name == "antipodal":
        # The predicted pairs are judged by the report's Q; under another criterion (e.g.
        # "executable", judged by q_gravity) the report's default Q threshold stands in.
        q = loop.threshold if loop.criterion == "report" else CRITERIA["report"][1]
        p = AntipodalParams(quality_threshold=q)
        if loop.criterion == "executable":
            p = dataclasses.replace(p, ig_weight=p.executable_ig_weight)
        return AntipodalStrategy(p)
    raise ValueError(f"strategy: expected one of {MODEL_STRATEGIES}, got {name!r}")
