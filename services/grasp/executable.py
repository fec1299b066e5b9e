"""Executable grasps: force-closure pairs a parallel-jaw gripper can reach and close on.

For every candidate pair (best first) the search tries ``n_approaches`` approach directions
about the closing axis and ``n_offsets`` contact positions along the pad, and keeps the pair
when at least one of these poses clears, over the whole motion (open pose, straight approach
of ``approach_m`` along the approach direction, closing; boxes of
:func:`services.grasp.gripper.swept_boxes`):

1. ``width``: the grasp fits the stroke with the clearance margin per side when open;
2. ``table``: every box stays ``clearance_margin_m`` above the table plane (exact: a box's
   lowest point is a corner);
3. ``pad_overlap``: no cloud point within the margin of an open pad at the grasp pose (the
   pad would start inside the object);
4. ``cloud``: no cloud point within the margin of any swept box;
5. ``unknown`` (``check_unknown``): no unknown space within the margin of any swept box
   (boundary voxels of :func:`services.grasp.visibility.unknown_space`, each inflated by its
   half-diagonal).

Cloud points and unknown voxels in the slab between the two contact planes
(``|x| < width / 2 + contact_tol_m`` in the grasp frame: the object being grasped and the
surface the pads rest on) are ignored for the pads and fingers; the palm sees everything.
A rejected pair is given the reason of the check at which its *most successful* pose failed
(later in the list above = more successful).

Opt-in, a pad closes on what it meets first (``ExecutableParams.rest_depth_m``): a pair that
fails the ``cloud`` or ``pad_overlap`` check is tried again with each contact moved out along
the closing axis to the outermost cloud point at most that far outside its contact plane and
within half a pad length of the closing line (:func:`rest_contacts`; a can's rim around its
recessed end, a lid's lip, noise on a flat face), and kept with those contacts when a pose
clears. Points farther out remain obstacles.

Vectorised: the table test is analytic over all candidates and poses; the point tests run
on blocks of ``batch_pairs`` pairs: one matrix product gives every obstacle's coordinate
along each closing axis, a slab and radius filter keeps the obstacles that can come within
reach, and only those are tested against every pose. Searching stops once
``max_executable`` executable grasps are found (``None``: examine every candidate).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from common.geometry import as_points
from common.params import ExecutableParams  # noqa: F401  (defined in the one tree)
from services.grasp.com import estimate_com_volume
from services.grasp.gripper import (
    FINGER_APPROACH,
    FINGER_CLOSING,
    PAD_APPROACH,
    PAD_CLOSING,
    PAD_OPEN,
    PALM_APPROACH,
    ROBOTIQ_2F_140,
    GripperParams,
    down_reference,
    grasp_frames,
    swept_boxes,
)
from services.grasp.visibility import unknown_space, view_directions_from_sums
from services.grasp.wrench import disc_torsion_lever, gravity_resistance

__all__ = ["ExecutableParams", "ExecutableGrasps", "REASONS", "executable_grasps",
           "executable_messages",
           "check_poses", "coarse_obstacles", "rest_contacts", "EXECUTABLE", "WIDTH", "TABLE",
           "PAD_OVERLAP", "CLOUD", "UNKNOWN"]

#: Reason codes, in check order; 0 = executable.
REASONS = ("executable", "width", "table", "pad_overlap", "cloud", "unknown")
EXECUTABLE, WIDTH, TABLE, PAD_OVERLAP, CLOUD, UNKNOWN = range(6)
_PASSED = 6   # internal: a pose that failed no check


@dataclass(frozen=True, eq=False)
class ExecutableGrasps:
    """Executable grasps of one evaluation, best first, and why the others were rejected.

    Per executable grasp (length ``len(self)``):

    rows : (e,) int64
        Row of the grasp in the :class:`~services.grasp.grasps.GraspEvaluation`.
    T_world_gripper : (e, 4, 4) float64
        Grasp frame (x closing, z approach, origin the contact midpoint).
    approach : (e, 3) float64
        Approach direction (``T_world_gripper[:, :3, 2]``).
    approach_angle : (e,) float64
        Its angle about the closing axis from the one closest to straight down, radians.
    pad_offset_m : (e,) float64
        Contact position along the pad (pad centre z in the grasp frame), metres.
    opening_m : (e,) float64
        Pre-grasp opening, metres.
    clearance_m : (e,) float64
        Smallest gap between the gripper over its motion and the table, the cloud or unknown
        space (contact slab excluded, module docstring), at most ``clearance_cap_m``.
    torsion_lever_m : (e, 2) float64
        Mean distance of the cloud points the pads rest on from each contact (the torsion
        lever of a uniformly pressed pad); the patch disc's ``2 r / 3`` where fewer than 3.
    q_gravity : (e,) float64
        :func:`services.grasp.wrench.gravity_resistance` with those levers, at the search's
        friction (``GraspParams.mu``).
    q_gravity_design : (e,) float64
        The same at the design friction ``params.design_mu`` (the weight rule's measure).

    Attributes
    ----------
    examined : (x,) int64
        Evaluation rows examined, in examination order (every executable row among them).
    reason : (x,) int64
        Reason code per examined row (:data:`REASONS`; 0 = executable).
    n_candidates : int
        Rows of the evaluation.
    n_unknown_voxels : int
        Boundary voxels of unknown space used as obstacles (0 when not checked).
    voxel_m : float
        Their size.
    timings_ms : dict
    com : (3,) float64
        The centre-of-mass estimate ``q_gravity`` was computed about
        (``params.com_estimate``, :mod:`services.grasp.com`).
    volume_m3 : float
        The object's volume estimate (:func:`services.grasp.com.estimate_com_volume`).
    mass_kg : float
        ``volume_m3 * params.density_kg_m3``: the weight the criterion's weight rule assumes.
    grip_force_n, design_mu : float
        The gripper's squeeze per pad (``GripperParams.grip_force_n``) and the friction of
        ``q_gravity_design`` (``params.design_mu``).
    p1, p2 : (e, 3) float64 or None
        Per executable grasp, the contacts the pads close on: the pair's patch centres, or,
        for a grasp found with ``ExecutableParams.rest_depth_m``, those moved out to the
        surface in front of them.
    rested : (e,) bool or None
        Whether a grasp's contacts were moved so (:func:`rest_contacts`).
    """

    rows: np.ndarray
    T_world_gripper: np.ndarray
    approach: np.ndarray
    approach_angle: np.ndarray
    pad_offset_m: np.ndarray
    opening_m: np.ndarray
    clearance_m: np.ndarray
    torsion_lever_m: np.ndarray
    q_gravity: np.ndarray
    examined: np.ndarray
    reason: np.ndarray
    n_candidates: int
    n_unknown_voxels: int
    voxel_m: float
    timings_ms: dict
    com: np.ndarray | None = None
    q_gravity_design: np.ndarray | None = None
    volume_m3: float | None = None
    mass_kg: float | None = None
    grip_force_n: float | None = None
    design_mu: float | None = None
    p1: np.ndarray | None = None
    p2: np.ndarray | None = None
    rested: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def counts(self) -> dict:
        """``{reason name: examined rows}`` (all six names)."""
        c = np.bincount(self.reason, minlength=len(REASONS))
        return {name: int(c[k]) for k, name in enumerate(REASONS)}


def _table_clearance(T: np.ndarray, boxes: np.ndarray, table_z: float) -> np.ndarray:
    """``(g, k, c)`` lowest point of all boxes (both fingers) above the table, metres.

    ``T (g, k, 4, 4)``, ``boxes (g, c, b, 2, 3)``; a box's lowest point is a corner:
    ``o_z + sum_j min(R_zj lo_j, R_zj hi_j)``, and the mirrored finger (``x -> -x``) adds
    ``-|R_zx| hi_x`` for the x term (all boxes have ``lo_x >= 0``).
    """
    Rz = T[:, :, 2, :3]                                    # (g, k, 3)
    oz = T[:, :, 2, 3]
    lo = boxes[:, None, :, :, 0, :]                         # (g, 1, c, b, 3)
    hi = boxes[:, None, :, :, 1, :]
    R = Rz[:, :, None, None, :]                             # (g, k, 1, 1, 3)
    low = np.minimum(R * lo, R * hi)
    low[..., 0] = -np.abs(R[..., 0]) * hi[..., 0]
    return (oz[:, :, None] + low.sum(axis=-1).min(axis=-1)) - table_z


def _pair_coordinates(O, mid, a):
    """``(m, B)`` coordinate of every obstacle along every pair's closing axis."""
    return O @ a.T - np.einsum("ij,ij->i", mid, a)[None, :]


def _angular(O, obs, pair, mid, e0, e1, angles):
    """``(h, k)`` grasp-frame ``z`` and ``|y|`` of hit ``(obs, pair)`` at every approach angle."""
    rel = O[obs] - mid[pair]
    u = np.einsum("ij,ij->i", rel, e0[pair]).astype(np.float32)
    v = np.einsum("ij,ij->i", rel, e1[pair]).astype(np.float32)
    cph, sph = np.cos(angles).astype(np.float32), np.sin(angles).astype(np.float32)
    z = u[:, None] * cph[None, :] + v[:, None] * sph[None, :]
    y = np.abs(u[:, None] * sph[None, :] - v[:, None] * cph[None, :])
    return z, y


def _box_min_d2(pair, xh, xb, z, y, zb, hy, reach, n_pairs):
    """Per pair and pose, the smallest squared distance from its hits to one box.

    ``pair (h,)`` sorted block-local pair of each hit, ``xh (h,)`` its ``|x|``, ``xb (h, 2)``
    the box's x range for the hit's pair, ``z, y (h, k)``, ``zb (c, 2)`` the box's z range per
    offset, ``hy`` its y half-width. Hits farther than ``reach`` from the box's x range
    cannot matter and are skipped. Returns ``(n_pairs, k, c)`` float32 (inf: no hit).
    """
    K, C = z.shape[1], zb.shape[0]
    out = np.full((n_pairs, K, C), np.inf, dtype=np.float32)
    dx = np.maximum(np.maximum(xb[:, 0] - xh, xh - xb[:, 1]), 0.0)
    sel = np.flatnonzero(dx <= reach)
    if sel.size == 0:
        return out
    zs = z[sel][:, :, None]                                               # (s, k, 1)
    dz = np.maximum(zb[:, 0].astype(np.float32)[None, None, :] - zs,
                    zs - zb[:, 1].astype(np.float32)[None, None, :])      # (s, k, c)
    np.maximum(dz, 0.0, out=dz)
    dz *= dz
    dy = np.maximum(y[sel] - np.float32(hy), 0.0)
    dz += (dy * dy + (dx[sel] ** 2).astype(np.float32)[:, None])[:, :, None]
    ps = pair[sel]
    starts = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]])
    out[ps[starts]] = np.minimum.reduceat(dz, starts, axis=0)
    return out


def _finger_distances(O, mid, a, e0, e1, xbox, zbox, hy, half_w, slab_hi, tol, angles, reach,
                      alive, kill2):
    """Smallest squared distances from obstacles in the finger slab to the pad/finger boxes.

    Only obstacles with ``half_w + tol <= |x| <= slab_hi`` can come within reach of a pad or
    finger (the contact slab inside is ignored by them). Shapes: ``O (m, 3)``;
    ``mid, a, e0, e1 (B, 3)``; ``xbox (B, 5, 2)``, ``zbox (c, 5, 2)``, ``hy (5,)`` for boxes
    ``pad_open .. finger_closing``; ``half_w, slab_hi (B,)``; ``angles (k,)``; ``reach``:
    distances beyond it are not needed. ``alive (B, k, c)``: poses still to decide; boxes
    are tested in the order open pad, closing pad, the rest, and a pair all of whose poses
    are already rejected (squared distance below ``kill2``) is not tested further (its
    distances stay inf: only decided poses are left out).

    Returns ``which (p,)`` block-local pairs with hits, ``d2_open, d2_rest (p, k, c)``.
    """
    Xa = np.abs(_pair_coordinates(O, mid, a))
    near = (Xa >= half_w[None, :] + tol) & (Xa <= slab_hi[None, :])
    pair, obs = np.nonzero(near.T)                          # sorted by pair
    K, C = angles.size, zbox.shape[0]
    B = mid.shape[0]
    if pair.size == 0:
        return pair, np.zeros((0, K, C)), np.zeros((0, K, C))
    z, y = _angular(O, obs, pair, mid, e0, e1, angles)
    xh = Xa[obs, pair]
    alive = alive.copy()
    d2_open = np.full((B, K, C), np.inf, dtype=np.float32)
    d2_rest = np.full((B, K, C), np.inf, dtype=np.float32)
    hits = np.arange(pair.size)
    for bi in (PAD_OPEN, PAD_CLOSING, PAD_APPROACH, FINGER_CLOSING, FINGER_APPROACH):
        if hits.size == 0:
            break
        d2 = _box_min_d2(pair[hits], xh[hits], xbox[pair[hits], bi], z[hits], y[hits],
                         zbox[:, bi], hy[bi], reach, B)
        target = d2_open if bi == PAD_OPEN else d2_rest
        np.minimum(target, d2, out=target)
        alive &= d2 >= kill2
        hits = hits[alive.any(axis=(1, 2))[pair[hits]]]
    which = np.unique(pair)
    return which, d2_open[which].astype(np.float64), d2_rest[which].astype(np.float64)


def _palm_distances(O, infl, mid, a, e0, e1, xbox, zbox, hy, palm_r, palm_x, angles):
    """Smallest distance (minus each obstacle's inflation) from obstacles to the palm box.

    ``palm_r``: obstacles nearer the closing axis than this cannot reach the palm (None:
    no radius filter); ``palm_x``: nor those farther along the axis. ``xbox (B, 2)``,
    ``zbox (c, 2)``, ``hy`` float. Returns ``which (p,)``, ``d (p, k, c)``.
    """
    X = _pair_coordinates(O, mid, a)
    Xa = np.abs(X)
    near = Xa <= palm_x
    if palm_r is not None:
        sq = np.einsum("ij,ij->i", O, O)[:, None] - 2.0 * (O @ mid.T) \
            + np.einsum("ij,ij->i", mid, mid)[None, :]
        near &= sq - X * X >= palm_r * palm_r
    pair, obs = np.nonzero(near.T)
    K, C = angles.size, zbox.shape[0]
    if pair.size == 0:
        return pair, np.zeros((0, K, C))
    z, y = _angular(O, obs, pair, mid, e0, e1, angles)
    xh = Xa[obs, pair]
    dx = np.maximum(np.maximum(xbox[pair, 0] - xh, xh - xbox[pair, 1]), 0.0)
    zz = z[:, :, None]
    dz = np.maximum(zbox[:, 0].astype(np.float32)[None, None, :] - zz,
                    zz - zbox[:, 1].astype(np.float32)[None, None, :])
    np.maximum(dz, 0.0, out=dz)
    dz *= dz
    dy = np.maximum(y - np.float32(hy), 0.0)
    dz += (dy * dy + (dx ** 2).astype(np.float32)[:, None])[:, :, None]
    d = np.sqrt(dz) - infl[obs].astype(np.float32)[:, None, None]
    starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
    return pair[starts], np.minimum.reduceat(d, starts, axis=0).astype(np.float64)


def coarse_obstacles(points, voxel_m: float):
    """Voxel centroids of a cloud and each voxel's radius (largest point distance), metres.

    The palm test uses these: a box clears every point of a voxel when it clears the
    centroid by the voxel's radius.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if P.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0)
    ijk = np.floor(P / voxel_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    _, inv = np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2],
                       return_inverse=True)
    cnt = np.bincount(inv)
    cen = np.stack([np.bincount(inv, P[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    rad = np.zeros(cnt.size)
    np.maximum.at(rad, inv, np.linalg.norm(P - cen[inv], axis=1))
    return cen, rad


def check_poses(evaluation_rows: dict, points, unknown_centres, unknown_inflation: float,
                gripper: GripperParams, params: ExecutableParams, approach_m: float,
                palm_obstacles=None):
    """Reason and clearance of every pose of a block of pairs (the core of the search).

    Parameters
    ----------
    evaluation_rows : dict
        ``p1, p2 (B, 3)``, ``width (B,)`` of the pairs.
    points : (n, 3) float64
        Fused cloud.
    unknown_centres : (u, 3) float64
        Boundary voxels of unknown space (may be empty).
    unknown_inflation : float
        Their half-diagonal, metres.
    palm_obstacles : ((q, 3), (q,)) or None
        Coarse cloud for the palm test (:func:`coarse_obstacles`); ``None`` = the points
        themselves with radius 0.
    gripper, params : GripperParams, ExecutableParams
    approach_m : float

    Returns
    -------
    stage : (B, k, c) int64
        First failed check per pose (:data:`REASONS` codes; 6 = none failed).
    clearance : (B, k, c) float64
        Clearance per pose, capped at ``params.clearance_cap_m``.
    T : (B, k, 4, 4) float64
        Grasp frames.
    """
    p1, p2, w = evaluation_rows["p1"], evaluation_rows["p2"], evaluation_rows["width"]
    B = w.shape[0]
    if palm_obstacles is None:
        palm_obstacles = (points, np.zeros(points.shape[0]))
    margin, cap = gripper.clearance_margin_m, params.clearance_cap_m
    angles, offsets = params.angles(), params.offsets(gripper)
    o = gripper.opening(w)
    T = grasp_frames(p1, p2, angles) if B else np.zeros((0, angles.size, 4, 4))
    boxes = swept_boxes(gripper, w[:, None], o[:, None], offsets[None, :], approach_m)
    table = _table_clearance(T, boxes, params.table_z)               # (B, k, c)
    stage = np.full(table.shape, _PASSED, dtype=np.int64)
    stage[table < margin] = TABLE
    stage[~gripper.fits(w)] = WIDTH
    clearance = np.minimum(table, cap)
    live = np.flatnonzero((stage == _PASSED).any(axis=(1, 2)))
    if live.size == 0:
        return stage, clearance, T
    a = (p2 - p1) / w[:, None]
    mid = 0.5 * (p1 + p2)
    e0 = down_reference(a)
    e1 = np.cross(a, e0)
    xbox = boxes[:, 0, :, :, 0]                             # (B, b, 2): x does not depend on c
    zbox = boxes[0, :, :, :, 2]                             # (c, b, 2): z does not depend on w
    hy = boxes[0, 0, :, 1, 1]
    tip_max = offsets.max() + 0.5 * gripper.pad_length_m
    palm_x = 0.5 * gripper.palm_x_m
    U = unknown_centres if params.check_unknown else np.zeros((0, 3))
    passes = (("cloud", "fingers", points, np.zeros(points.shape[0])),
              ("cloud", "palm", palm_obstacles[0], palm_obstacles[1]),
              ("unknown", "fingers", U, np.full(U.shape[0], unknown_inflation)),
              ("unknown", "palm", U, np.full(U.shape[0], unknown_inflation)))
    for kind, part, O, infl_all in passes:
        # Only pairs with a pose still undecided are tested (stages of decided poses stand).
        L = np.flatnonzero((stage == _PASSED).any(axis=(1, 2)))
        if O.shape[0] == 0 or L.size == 0:
            continue
        if part == "palm":
            _palm_pass(kind, O, infl_all, L, stage, clearance, mid, a, e0, e1, xbox, zbox, hy,
                       gripper, cap, margin, tip_max, palm_x, angles)
            continue
        infl = float(infl_all[0])
        reach = cap + infl
        slab_hi = 0.5 * o + gripper.pad_thickness_m + gripper.finger_thickness_m + reach
        which, d2_open, d2_rest = _finger_distances(
            O, mid[L], a[L], e0[L], e1[L], xbox[L, :PALM_APPROACH],
            zbox[:, :PALM_APPROACH], hy[:PALM_APPROACH], 0.5 * w[L], slab_hi[L],
            params.contact_tol_m, angles, reach + margin, stage[L] == _PASSED,
            (margin + infl) ** 2)
        if which.size == 0:
            continue
        rows = L[which]
        d_open = np.sqrt(d2_open) - infl
        d_rest = np.sqrt(d2_rest) - infl
        st = stage[rows]
        if kind == "cloud":
            st[(st == _PASSED) & (d_open < margin)] = PAD_OVERLAP
            st[(st == _PASSED) & (d_rest < margin)] = CLOUD
        else:
            st[(st == _PASSED) & (np.minimum(d_open, d_rest) < margin)] = UNKNOWN
        stage[rows] = st
        clearance[rows] = np.minimum(clearance[rows], np.minimum(d_open, d_rest))
    return stage, clearance, T


def _palm_pass(kind, O, infl, L, stage, clearance, mid, a, e0, e1, xbox, zbox, hy, gripper,
               cap, margin, tip_max, palm_x, angles):
    """The palm against coarse obstacles (cloud voxels or unknown voxels), pairs ``L``."""
    reach = cap + (float(infl.max()) if infl.size else 0.0)
    palm_gap = gripper.finger_length_m - tip_max - reach   # the palm face is behind this
    which, d = _palm_distances(O, infl, mid[L], a[L], e0[L], e1[L], xbox[L, PALM_APPROACH],
                               zbox[:, PALM_APPROACH], float(hy[PALM_APPROACH]),
                               palm_gap if palm_gap > 0 else None, palm_x + reach, angles)
    if which.size == 0:
        return
    rows = L[which]
    st = stage[rows]
    st[(st == _PASSED) & (d < margin)] = CLOUD if kind == "cloud" else UNKNOWN
    stage[rows] = st
    clearance[rows] = np.minimum(clearance[rows], d)


def _pair_stages(stage):
    """``(passed (B, k*c), pair stage (B,))`` of :func:`check_poses`' stages: a pair passes
    when any pose does, else it gets its most successful pose's stage (the largest)."""
    flat = stage.reshape(stage.shape[0], -1)
    passed = flat == _PASSED
    return passed, np.where(passed.any(axis=1), _PASSED, flat.max(axis=1))


def rest_contacts(tree, points, p1, p2, depth_m: float, radius_m: float):
    """Contacts moved out to the outermost surface in front of them (``rest_depth_m``).

    For each pair, the cloud points at most ``depth_m`` outside contact ``k``'s plane (the
    plane through it normal to the closing axis ``a = (p2 - p1) / |p2 - p1|``, outside =
    away from the other contact) and within ``radius_m`` of the closing line are what a pad
    closing there meets first; the contact moves out to the outermost of them.
    ``tree``: a ``scipy.spatial.cKDTree`` of ``points``. Returns ``(q1, q2, h)``: the moved
    contacts (B, 3) and the moves (B, 2), metres (0 where nothing is in front).
    """
    B = p1.shape[0]
    h = np.zeros((B, 2))
    if B == 0 or points.shape[0] == 0:
        return p1.copy(), p2.copy(), h
    a = p2 - p1
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    reach = math.hypot(radius_m, depth_m)
    for side, (c, out) in enumerate(((p1, -a), (p2, a))):
        hits = tree.query_ball_point(c, reach)
        lens = np.fromiter((len(x) for x in hits), dtype=np.int64, count=B)
        if not lens.any():
            continue
        idx = np.concatenate([np.asarray(x, dtype=np.int64) for x in hits])
        pair = np.repeat(np.arange(B), lens)
        rel = points[idx] - c[pair]
        up = np.einsum("ij,ij->i", rel, out[pair])
        lat2 = np.einsum("ij,ij->i", rel, rel) - up * up
        ok = (up > 0) & (up <= depth_m) & (lat2 <= radius_m * radius_m)
        np.maximum.at(h[:, side], pair[ok], up[ok])
    return p1 - h[:, :1] * a, p2 + h[:, 1:] * a, h


def _support_levers(points, p1, p2, T, offsets_sel, gripper, params) -> np.ndarray:
    """``(e, 2)`` mean distance of the points each pad rests on from its contact, metres.

    A pad rests on the cloud points in its footprint (``|y| <= W/2``, ``z`` on the pad)
    within ``contact_tol_m`` of its contact plane ``|x| = w / 2``; their mean distance from
    the contact is the torsion lever of a uniformly pressed pad. Fewer than 3 such points
    (or none): the patch disc's ``2 r / 3``.
    """
    e = p1.shape[0]
    lever = np.full((e, 2), disc_torsion_lever(params.contact_radius_m))
    if e == 0 or points.shape[0] == 0:
        return lever
    R, mid = T[:, :3, :3], T[:, :3, 3]
    w = np.linalg.norm(p2 - p1, axis=1)
    X = points @ R[:, :, 0].T - np.einsum("ij,ij->i", mid, R[:, :, 0])[None, :]   # (n, e)
    on_plane = np.abs(np.abs(X) - 0.5 * w[None, :]) <= params.contact_tol_m
    pt, gi = np.nonzero(on_plane)
    rel = points[pt] - mid[gi]
    y = np.einsum("ij,ij->i", rel, R[gi, :, 1])
    z = np.einsum("ij,ij->i", rel, R[gi, :, 2])
    c = offsets_sel[gi]
    on_pad = ((np.abs(y) <= 0.5 * gripper.pad_width_m) & (z >= c - 0.5 * gripper.pad_length_m)
              & (z <= c + 0.5 * gripper.pad_length_m))
    side = (X[pt, gi] > 0).astype(np.int64)              # 0: contact 1 (-x), 1: contact 2
    idx = gi * 2 + side
    rho = np.hypot(y, z)
    cnt = np.bincount(idx[on_pad], minlength=2 * e)
    tot = np.bincount(idx[on_pad], rho[on_pad], minlength=2 * e)
    ok = cnt >= 3
    flat = lever.reshape(-1)
    flat[ok] = tot[ok] / cnt[ok]
    return flat.reshape(e, 2)


def executable_grasps(evaluation, points, view_dirs, gripper: GripperParams = ROBOTIQ_2F_140,
                      params: ExecutableParams = ExecutableParams(), view_directions=None
                      ) -> ExecutableGrasps:
    """The executable grasps among an evaluation's force-closure pairs (module docstring).

    Parameters
    ----------
    evaluation : services.grasp.grasps.GraspEvaluation
        Ranked force-closure pairs of the cloud.
    points : (n, 3) float64
        The fused cloud, metres, world frame (the one ``evaluation`` was computed on).
    view_dirs : (n, 3) float64
        Per-point summed view directions (fusion's); used to recover the views' directions
        when ``view_directions`` is not given.
    gripper : GripperParams
    params : ExecutableParams
    view_directions : (v, 3) float64, optional
        Unit directions object -> sensor of the fused views (better than recovering them).

    Returns
    -------
    ExecutableGrasps
    """
    t0 = time.perf_counter()
    P = as_points(points, "points")
    if params.contact_tol_m + gripper.clearance_margin_m >= gripper.pad_thickness_m:
        raise ValueError(f"executable_grasps: expected contact_tol_m + clearance_margin_m < "
                         f"pad_thickness_m (the ignored contact slab must not reach the "
                         f"fingers), got {params.contact_tol_m} + "
                         f"{gripper.clearance_margin_m} >= {gripper.pad_thickness_m}")
    approach_m = gripper.finger_length_m if params.approach_m is None else params.approach_m
    ev = evaluation
    n = len(ev)
    mu = ev.params.mu
    timings = {}
    unknown = None
    if n and (params.check_unknown or params.com_estimate == "volume"):
        dirs = (view_directions_from_sums(view_dirs) if view_directions is None
                else as_points(view_directions, "view_directions"))
        unknown = unknown_space(P, dirs, params.visibility)
    if params.check_unknown and unknown is not None:
        U, infl, voxel = unknown.boundary, 0.5 * math.sqrt(3.0) * unknown.voxel_m, \
            unknown.voxel_m
    else:
        U, infl, voxel = np.zeros((0, 3)), 0.0, 0.0
    timings["unknown_ms"] = 1e3 * (time.perf_counter() - t0)
    tc = time.perf_counter()
    # q_gravity's centre of mass (services.grasp.com); Qd keeps the report's centroid.
    # The volume estimate's volume x the assumed density: the weight the weight rule expects.
    com, volume = (estimate_com_volume(P, params.com_estimate, unknown, params.table_z) if n
                   else (np.asarray(ev.centroid, dtype=np.float64), 0.0))
    timings["com_ms"] = 1e3 * (time.perf_counter() - tc)
    if n and params.rank_by == "q_gravity":
        q0 = gravity_resistance(ev.p1, ev.p2, ev.n1, ev.n2, com, mu,
                                disc_torsion_lever(params.contact_radius_m))
        order = np.lexsort((np.arange(n), -q0))
    else:
        order = np.arange(n)
    t1 = time.perf_counter()
    palm_obstacles = coarse_obstacles(P, params.palm_voxel_m)
    offsets = params.offsets(gripper)
    angles = params.angles()
    K, C = angles.size, offsets.size
    found_rows, found_k, found_c, found_T, found_clear = [], [], [], [], []
    found_p1, found_p2, found_rested = [], [], []
    tree = None  # of the cloud, built when a pair first needs resting (rest_depth_m)
    examined, reasons = [], []
    limit = params.max_executable
    p1_all, p2_all, w_all = ev.p1, ev.p2, ev.width
    if params.max_examined is not None:
        order = order[:params.max_examined]
    for start in range(0, order.size, params.batch_pairs):
        rows = order[start:start + params.batch_pairs]
        c1, c2 = p1_all[rows].copy(), p2_all[rows].copy()
        stage, clear, T = check_poses({"p1": c1, "p2": c2, "width": w_all[rows]}, P, U, infl,
                                      gripper, params, approach_m, palm_obstacles)
        passed, pair_stage = _pair_stages(stage)
        rested = np.zeros(rows.size, dtype=bool)
        again = (np.flatnonzero((pair_stage == CLOUD) | (pair_stage == PAD_OVERLAP))
                 if params.rest_depth_m > 0 else np.zeros(0, dtype=np.int64))
        if again.size:
            # Pads that met the cloud in front of a contact: close on that surface instead.
            if tree is None:
                from scipy.spatial import cKDTree
                tree = cKDTree(P)
            q1, q2, h = rest_contacts(tree, P, c1[again], c2[again], params.rest_depth_m,
                                      0.5 * gripper.pad_length_m)
            moved = h.max(axis=1) > 0
            again, q1, q2 = again[moved], q1[moved], q2[moved]
            if again.size:
                st2, cl2, T2 = check_poses({"p1": q1, "p2": q2,
                                            "width": np.linalg.norm(q2 - q1, axis=1)}, P, U,
                                           infl, gripper, params, approach_m, palm_obstacles)
                _, stage2 = _pair_stages(st2)
                ok = stage2 == _PASSED
                for i in np.flatnonzero(stage2 > pair_stage[again]):  # more successful
                    r = again[i]
                    stage[r], clear[r], T[r] = st2[i], cl2[i], T2[i]
                    if ok[i]:
                        c1[r], c2[r], rested[r] = q1[i], q2[i], True
                passed, pair_stage = _pair_stages(stage)
        # Best pose: largest (capped) clearance, then deepest pad, then nearest straight down.
        down_rank = np.minimum(np.arange(K), K - np.arange(K))            # 0 = straight down
        key = (np.round(clear.reshape(rows.size, K * C) / 1e-5)
               * (K * C * 4) + np.tile(np.arange(C), K)[None, :] * (K + 1)
               + (K - np.repeat(down_rank, C))[None, :])
        key = np.where(passed, key, -np.inf)
        best = np.argmax(key, axis=1)
        for r in range(rows.size):
            code = EXECUTABLE if pair_stage[r] == _PASSED else int(pair_stage[r])
            examined.append(int(rows[r]))
            reasons.append(code)
            if code == EXECUTABLE:
                k, c = divmod(int(best[r]), C)
                found_rows.append(int(rows[r]))
                found_k.append(k)
                found_c.append(c)
                found_T.append(T[r, k])
                found_clear.append(float(clear[r, k, c]))
                found_p1.append(c1[r])
                found_p2.append(c2[r])
                found_rested.append(bool(rested[r]))
                if limit is not None and len(found_rows) >= limit:
                    break
        if limit is not None and len(found_rows) >= limit:
            break
    timings["search_ms"] = 1e3 * (time.perf_counter() - t1)
    t2 = time.perf_counter()
    rows = np.asarray(found_rows, dtype=np.int64)
    Ts = np.asarray(found_T).reshape(-1, 4, 4)
    off = offsets[np.asarray(found_c, dtype=np.int64)] if rows.size else np.zeros(0)
    fp1 = np.asarray(found_p1, dtype=np.float64).reshape(-1, 3)
    fp2 = np.asarray(found_p2, dtype=np.float64).reshape(-1, 3)
    f_rested = np.asarray(found_rested, dtype=bool)
    fw = np.where(f_rested, np.linalg.norm(fp2 - fp1, axis=1), w_all[rows])
    levers = _support_levers(P, fp1, fp2, Ts, off, gripper, params)
    qg = (gravity_resistance(fp1, fp2, ev.n1[rows], ev.n2[rows], com,
                             mu, levers) if rows.size else np.zeros(0))
    qd = (gravity_resistance(fp1, fp2, ev.n1[rows], ev.n2[rows], com,
                             params.design_mu, levers) if rows.size else np.zeros(0))
    if params.rank_by == "q_gravity" and rows.size:
        final = np.lexsort((np.arange(rows.size), -qg))
    else:
        final = np.argsort(rows, kind="stable")      # evaluation order = quality order
    timings["quality_ms"] = 1e3 * (time.perf_counter() - t2)
    ang = angles[np.asarray(found_k, dtype=np.int64)] if rows.size else np.zeros(0)
    return ExecutableGrasps(
        rows=rows[final], T_world_gripper=Ts[final], approach=Ts[final][:, :3, 2].copy(),
        approach_angle=ang[final], pad_offset_m=off[final],
        opening_m=gripper.opening(fw)[final] if rows.size else np.zeros(0),
        clearance_m=np.asarray(found_clear)[final] if rows.size else np.zeros(0),
        torsion_lever_m=levers[final], q_gravity=qg[final],
        examined=np.asarray(examined, dtype=np.int64), reason=np.asarray(reasons, np.int64),
        n_candidates=n, n_unknown_voxels=int(U.shape[0]), voxel_m=float(voxel),
        timings_ms=timings, com=np.asarray(com, dtype=np.float64).copy(),
        q_gravity_design=qd[final], volume_m3=float(volume),
        mass_kg=float(volume) * float(params.density_kg_m3),
        grip_force_n=float(gripper.grip_force_n), design_mu=float(params.design_mu),
        p1=fp1[final], p2=fp2[final],
        rested=f_rested[final])


def executable_messages(evaluation, executable: ExecutableGrasps, top_k: int | None = 10):
    """The best ``top_k`` executable grasps as :class:`common.messages.Grasp` (all: ``None``).

    Each carries the report's fields (``quality``, ``q_friction``, ...) and the executable
    ones: ``approach``, ``T_world_gripper``, ``clearance_m``, ``opening_m``, ``q_gravity``,
    ``q_gravity_design``.
    """
    from common.messages import Grasp

    ev, ex = evaluation, executable
    g = len(ex) if top_k is None else min(int(top_k), len(ex))
    out = []
    for i in range(g):
        r = int(ex.rows[i])
        rested = ex.rested is not None and bool(ex.rested[i])
        p1 = ex.p1[i].copy() if rested else ev.centres[ev.i[r]].copy()
        p2 = ex.p2[i].copy() if rested else ev.centres[ev.j[r]].copy()
        width = float(np.linalg.norm(p2 - p1)) if rested else float(ev.width[r])
        out.append(Grasp(p1=p1, p2=p2,
                         n1=ev.normals[ev.i[r]].copy(), n2=ev.normals[ev.j[r]].copy(),
                         width=width, q_friction=float(ev.q_friction[r]),
                         q_distance=float(ev.q_distance[r]), quality=float(ev.quality[r]),
                         mu_min=float(ev.mu_min[r]), approach=ex.approach[i].copy(),
                         T_world_gripper=ex.T_world_gripper[i].copy(),
                         clearance_m=float(ex.clearance_m[i]), opening_m=float(ex.opening_m[i]),
                         q_gravity=float(ex.q_gravity[i]),
                         pad_offset_m=float(ex.pad_offset_m[i]),
                         q_gravity_design=(None if ex.q_gravity_design is None
                                           else float(ex.q_gravity_design[i]))))
    return out
