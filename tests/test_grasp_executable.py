"""Executable grasps: the gripper model, the collision search, unknown space, wrench qualities.

Hand-built cases on real simulated scans (the project's scanner, exact poses unless said):
a pad through the table, an open pad inside an L-shaped object, a sweep through the unseen
back of a one-view scan of the block -- each rejected with its reason -- and clear grasps
on the block kept (and checked box by box against the cloud by brute force).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.fusion.fusion import fuse_scan
from services.grasp.executable import (
    CLOUD,
    EXECUTABLE,
    PAD_OVERLAP,
    REASONS,
    TABLE,
    UNKNOWN,
    WIDTH,
    ExecutableParams,
    check_poses,
    coarse_obstacles,
    executable_grasps,
    executable_messages,
)
from services.grasp.grasps import GraspEvaluation, GraspParams, evaluate_grasps
from services.grasp.gripper import (
    BOX_NAMES,
    GRIPPERS,
    ROBOTIQ_2F_140,
    STUDY_PADS,
    GripperParams,
    grasp_frames,
    gripper_preset,
    pose_boxes,
    swept_boxes,
)
from services.grasp.patches import find_patches
from services.grasp.visibility import (
    DepthMaps,
    VisibilityParams,
    unknown_space,
    view_directions_from_sums,
)
from services.grasp.wrench import ferrari_canny_soft, gravity_resistance
from services.scanner.objects import MeshObject, load_object
from services.scanner.scanner import Scanner

G = ROBOTIQ_2F_140


def _fuse(scanner, views):
    state = None
    for v in views:
        state, report = fuse_scan(state, scanner.capture(v))
        assert report.accepted, report.reason
    return state


@pytest.fixture(scope="module")
def exact_block():
    return Scanner(load_object("block"), pose_sigma_m=0.0, pose_sigma_deg=0.0, seed=0)


def _l_shape() -> MeshObject:
    """An L: a 80 x 40 x 10 mm base and a 30 x 40 x 40 mm upright on its +x end."""
    import open3d as o3d

    V, F = [], []
    for size, corner in (((0.080, 0.040, 0.010), (-0.040, -0.020, 0.0)),
                         ((0.030, 0.040, 0.040), (0.010, -0.020, 0.010))):
        box = o3d.geometry.TriangleMesh.create_box(*size)
        V.append(np.asarray(box.vertices) + corner)
        F.append(np.asarray(box.triangles, dtype=np.int32) + 8 * len(F))
    return MeshObject("l_shape", np.vstack(V), np.vstack(F), "test", np.eye(4), 1.0)


def _evaluation(p1, p2, n1, n2, cloud, mu=0.5) -> GraspEvaluation:
    """A one-grasp evaluation of hand-placed contacts (scored like any other)."""
    ev = evaluate_grasps(np.array([p1, p2], float), np.array([n1, n2], float), cloud,
                         GraspParams(mu=mu))
    assert len(ev) == 1, "the hand-built contacts must be force-closure"
    return ev


# -- the gripper model ----------------------------------------------------------------------
def test_presets_and_validation():
    assert gripper_preset("robotiq_2f_140") is G and G.max_opening_m == 0.140
    assert set(GRIPPERS) == {"robotiq_2f_140", "study_pads"}
    assert (STUDY_PADS.pad_thickness_m, STUDY_PADS.pad_width_m, STUDY_PADS.pad_length_m) == \
        (0.008, 0.010, 0.020)
    with pytest.raises(ValueError, match="expected one of"):
        gripper_preset("nope")
    with pytest.raises(ValueError, match="pad_width_m"):
        GripperParams(pad_width_m=0.0)
    with pytest.raises(ValueError, match="min_opening_m < max_opening_m"):
        GripperParams(min_opening_m=0.2)
    # The opening: width + 2 x 10 mm, capped at the stroke; fits = room for the margin.
    np.testing.assert_allclose(G.opening([0.04, 0.13]), [0.06, 0.14])
    assert G.fits([0.04, 0.135, 0.137]).tolist() == [True, True, False]


def test_the_gripper_is_in_the_parameter_tree_and_one_flag_switches_it():
    import argparse

    from common.params import PerceptionParams
    from common.params_cli import add_perception_args, perception_params_from_args

    assert PerceptionParams().gripper == G and PerceptionParams().executable == ExecutableParams()
    ap = argparse.ArgumentParser()
    add_perception_args(ap)
    assert perception_params_from_args(ap.parse_args([])).gripper == G
    assert perception_params_from_args(ap.parse_args(["--gripper", "study_pads"])).gripper \
        == STUDY_PADS
    with pytest.raises(SystemExit):
        ap.parse_args(["--gripper", "nope"])
    # the horizon tolerance reaches the executable search's visibility (2 deg by default)
    vis = perception_params_from_args(ap.parse_args([])).executable.visibility
    assert vis.below_table_tolerance_rad == pytest.approx(math.radians(2))
    vis = perception_params_from_args(
        ap.parse_args(["--horizon-tolerance-deg", "0"])).executable.visibility
    assert vis.below_table_tolerance_rad == 0.0
    vis = perception_params_from_args(
        ap.parse_args(["--horizon-tolerance-deg", "1.5"])).executable.visibility
    assert vis.below_table_tolerance_rad == pytest.approx(math.radians(1.5))
    with pytest.raises(ValueError, match="horizon-tolerance-deg"):
        perception_params_from_args(ap.parse_args(["--horizon-tolerance-deg", "-1"]))
    # resting the pads (opt-in) is given in millimetres at the edge, metres inside
    assert perception_params_from_args(ap.parse_args([])).executable.rest_depth_m == 0.0
    ex = perception_params_from_args(ap.parse_args(["--rest-depth-mm", "10"])).executable
    assert ex.rest_depth_m == pytest.approx(0.010)
    with pytest.raises(ValueError, match="--rest-depth-mm: expected a depth >= 0"):
        perception_params_from_args(ap.parse_args(["--rest-depth-mm", "-1"]))


def test_grasp_frames_are_right_handed_and_start_straight_down():
    p1 = np.array([[-0.02, 0.0, 0.02], [0.0, 0.0, 0.01], [0.01, 0.02, 0.03]])
    p2 = np.array([[0.02, 0.0, 0.02], [0.0, 0.0, 0.05], [0.04, -0.01, 0.02]])
    T = grasp_frames(p1, p2, np.linspace(0, 2 * np.pi, 8, endpoint=False))
    R = T[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(T[0, 0, :3, 2], [0, 0, -1], atol=1e-12)   # horizontal: down
    np.testing.assert_allclose(T[1, 0, :3, 2], [-1, 0, 0], atol=1e-12)   # vertical: -x
    np.testing.assert_allclose(T[:, :, :3, 3], np.broadcast_to(((p1 + p2) / 2)[:, None], (3, 8, 3)))
    np.testing.assert_allclose(T[0, 4, :3, 2], [0, 0, 1], atol=1e-12)    # half a turn: up


def test_boxes_in_the_grasp_frame():
    b = swept_boxes(G, 0.04, 0.06, -0.03, 0.135)
    assert b.shape == (6, 2, 3) and len(BOX_NAMES) == 6
    pad_open, pad_closing, palm = b[0], b[2], b[5]
    np.testing.assert_allclose(pad_open[:, 0], [0.03, 0.0375])                # o/2 .. +7.5 mm
    np.testing.assert_allclose(pad_closing[:, 0], [0.02, 0.0375])             # w/2 .. open
    np.testing.assert_allclose(pad_open[:, 2], [-0.0625, 0.0025])             # c -+ L/2
    np.testing.assert_allclose(palm[1, 2], 0.0025 - 0.135)                    # palm face
    # Drawing boxes: five solids; closed pads touch the contacts.
    T = grasp_frames([[-0.02, 0, 0.02]], [[0.02, 0, 0.02]], [0.0])[0, 0]
    boxes = {bx["name"]: bx for bx in pose_boxes(G, T, 0.04, None, 0.0)}
    assert set(boxes) == {"pad1", "pad2", "finger1", "finger2", "palm"}
    inner = boxes["pad2"]["centre"] - boxes["pad2"]["R"][:, 0] * boxes["pad2"]["half_size"][0]
    np.testing.assert_allclose(inner, [0.02, 0.0, 0.02], atol=1e-12)


# -- unknown space ---------------------------------------------------------------------------
def test_view_directions_recovered_from_the_fused_sums(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    D = view_directions_from_sums(st.view_dirs)
    want = np.array([[1, 0, 1], [-1, 0, 1]]) / math.sqrt(2)
    assert D.shape == (2, 3)
    np.testing.assert_allclose(np.sort(D, axis=0), np.sort(want, axis=0), atol=2e-3)


def test_one_view_leaves_the_back_and_the_inside_unknown(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0)])
    U = unknown_space(st.points, view_directions_from_sums(st.view_dirs))
    probe = np.array([[0.030, 0.0, 0.02],     # in front of the seen +x face
                      [0.0, 0.045, 0.02],     # beside the block (silhouette): seen
                      [0.0, 0.0, 0.06],       # above it
                      [0.0, 0.0, 0.02],       # inside
                      [-0.030, 0.0, 0.02],    # behind the unseen back face, in its shadow
                      [-0.080, 0.0, 0.02]])   # beyond the shadow (43 mm at 45 deg)
    assert U.is_unknown(probe).tolist() == [False, False, False, True, True, False]
    # A second view from behind sees the back: only the inside stays unknown.
    st2 = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    U2 = unknown_space(st2.points, view_directions_from_sums(st2.view_dirs))
    assert U2.is_unknown(probe).tolist() == [False, False, False, True, False, False]
    assert U2.boundary.shape[0] > 0 and U2.unknown.sum() < U.unknown.sum()


def test_depth_maps_block_exactly_within_the_ray_radius():
    # A 1 mm grid on the plane z = 0, seen from above.
    g = np.arange(-10, 11) * 1e-3
    P = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    maps = DepthMaps(P, [[0.0, 0.0, 1.0]], VisibilityParams(table_z=-1.0))
    below = np.array([[0.0005, 0.0005, -0.002], [0.0, 0.0, 0.002], [0.0135, 0.0, -0.002]])
    # under the sheet: blocked; above it: free; beside it (beyond radius + cell): free
    assert maps.seen_free(below).tolist() == [False, True, True]
    # a view from below the table sees nothing above the table
    maps_low = DepthMaps(P, [[0.0, 0.0, -1.0]], VisibilityParams(table_z=-1.0))
    assert maps_low.directions.shape[0] == 0 and not maps_low.seen_free(below).any()


# -- the hand-built cases ------------------------------------------------------------------------
def test_pad_through_the_table_is_rejected_for_every_approach(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    # Contacts 2 mm above the table on the block's +-x faces: at any approach angle the pad
    # reaches at least 2.5 mm (patch radius) below the contact.
    ev = _evaluation([-0.022, 0.0, 0.002], [0.022, 0.0, 0.002], [-1, 0, 0], [1, 0, 0],
                     st.points)
    ex = executable_grasps(ev, st.points, st.view_dirs, params=ExecutableParams(n_approaches=16))
    assert len(ex) == 0 and ex.reason.tolist() == [TABLE]
    # 20 mm up, the same grasp is executable, approached from above.
    ev = _evaluation([-0.022, 0.0, 0.020], [0.022, 0.0, 0.020], [-1, 0, 0], [1, 0, 0],
                     st.points)
    ex = executable_grasps(ev, st.points, st.view_dirs)
    assert ex.reason.tolist() == [EXECUTABLE] and ex.approach[0][2] < -0.5


def test_open_pad_inside_the_object_is_rejected():
    sc = Scanner(_l_shape(), pose_sigma_m=0.0, pose_sigma_deg=0.0, seed=0)
    st = _fuse(sc, [(0.0, 45.0), (180.0, 45.0), (0.0, 90.0)])
    # Across the upright (x 10..40 mm) 2 mm above the base's top face (z = 10 mm): the open
    # inner pad, 10 mm out from the contact at x = 10 mm, starts inside the base.
    ev = _evaluation([0.010, 0.0, 0.012], [0.040, 0.0, 0.012], [-1, 0, 0], [1, 0, 0],
                     st.points)
    ex = executable_grasps(ev, st.points, st.view_dirs, params=ExecutableParams(n_approaches=16))
    assert ex.reason.tolist() == [PAD_OVERLAP]
    # Higher up on the upright the pads clear the base: executable.
    ev = _evaluation([0.010, 0.0, 0.035], [0.040, 0.0, 0.035], [-1, 0, 0], [1, 0, 0],
                     st.points)
    assert executable_grasps(ev, st.points, st.view_dirs).reason.tolist() == [EXECUTABLE]


def test_sweep_through_the_unseen_back_is_rejected(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0)])            # the -x half was never seen
    ev = _evaluation([-0.022, 0.0, 0.025], [0.022, 0.0, 0.025], [-1, 0, 0], [1, 0, 0],
                     st.points)
    ex = executable_grasps(ev, st.points, st.view_dirs, params=ExecutableParams(n_approaches=16))
    assert ex.reason.tolist() == [UNKNOWN]
    # Without the unknown-space check the same grasp passes: nothing seen is in the way.
    off = executable_grasps(ev, st.points, st.view_dirs,
                            params=ExecutableParams(check_unknown=False))
    assert off.reason.tolist() == [EXECUTABLE]
    # With the back scanned, it is executable with the check on.
    st2 = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    assert executable_grasps(ev, st2.points, st2.view_dirs).reason.tolist() == [EXECUTABLE]


def test_a_wide_grasp_does_not_fit():
    cloud = np.random.default_rng(0).normal(size=(50, 3)) * 0.05 + [0, 0, 0.1]
    ev = _evaluation([-0.069, 0.0, 0.1], [0.069, 0.0, 0.1], [-1, 0, 0], [1, 0, 0], cloud)
    assert executable_grasps(ev, cloud, np.tile([0, 0, 1.0], (50, 1))).reason.tolist() == [WIDTH]


def test_clear_block_grasps_are_kept_and_clear_every_point(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    patches = find_patches(st.points, st.view_dirs)
    ev = evaluate_grasps(patches.centres, patches.normals, st.points)
    params = ExecutableParams()
    ex = executable_grasps(ev, st.points, st.view_dirs, params=params)
    assert len(ex) == 10 and ex.counts()["executable"] == 10
    assert (ex.clearance_m >= G.clearance_margin_m).all()
    np.testing.assert_allclose(ex.approach, ex.T_world_gripper[:, :3, 2])
    # Brute force, box by box in the world: no cloud point inside any solid box (margin
    # included) at the open and closed poses or on the approach, no box below the table.
    for i, r in enumerate(ex.rows):
        T, w = ex.T_world_gripper[i], float(ev.width[r])
        for opening in (ex.opening_m[i], None):
            for back in np.linspace(0.0, G.finger_length_m, 7):
                Ts = T.copy()
                Ts[:3, 3] -= back * T[:3, 2] if opening is not None else 0.0
                for box in pose_boxes(G, Ts, w, opening, ex.pad_offset_m[i]):
                    local = (st.points - box["centre"]) @ box["R"]
                    inside = (np.abs(local) <= box["half_size"] + G.clearance_margin_m).all(1)
                    if box["name"].startswith("pad") and opening is None:
                        # the closed pad rests on its face: points within contact_tol of it
                        inside &= np.abs(local[:, 0]) < box["half_size"][0] - params.contact_tol_m
                    assert not inside.any(), (i, box["name"], back)
                    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                        for sz in (-1, 1)]) * box["half_size"]
                    assert (corners @ box["R"].T + box["centre"])[:, 2].min() >= \
                        G.clearance_margin_m - 1e-9
    # The contacts sit on the pads: their support levers exceed the patch disc's.
    assert (ex.torsion_lever_m > 2 * params.contact_radius_m / 3).all()


def _scattered_case():
    """Random pairs in a sparse random cloud: every box, the palm included, meets points."""
    rng = np.random.default_rng(3)
    cloud = rng.uniform([-0.15, -0.15, 0.0], [0.15, 0.15, 0.25], size=(60, 3))
    mid = rng.uniform([-0.03, -0.03, 0.05], [0.03, 0.03, 0.15], size=(40, 3))
    axis = rng.normal(size=(40, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    w = rng.uniform(0.01, 0.13, size=40)
    return cloud, mid - 0.5 * w[:, None] * axis, mid + 0.5 * w[:, None] * axis, w


@pytest.mark.parametrize("case", ["block", "scattered"])
def test_vectorised_poses_match_a_per_pose_reference(case, exact_block):
    """check_poses against a slow transcription of the rules, pose by pose (unknown space
    off): 40 block candidates (the best and the worst 20), and 40 random pairs in a sparse
    random cloud where the palm and every other box meet points."""
    if case == "block":
        st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
        cloud = st.points
        patches = find_patches(st.points, st.view_dirs)
        ev = evaluate_grasps(patches.centres, patches.normals, st.points)
        rows = np.r_[0:20, len(ev) - 20:len(ev)]
        p1s, p2s, ws = ev.p1[rows], ev.p2[rows], ev.width[rows]
    else:
        cloud, p1s, p2s, ws = _scattered_case()
    params = ExecutableParams(check_unknown=False, n_approaches=8, n_offsets=3)
    approach = G.finger_length_m
    stage, clear, T = check_poses({"p1": p1s, "p2": p2s, "width": ws}, cloud,
                                  np.zeros((0, 3)), 0.0, G, params, approach,
                                  palm_obstacles=(cloud, np.zeros(len(cloud))))
    offsets = params.offsets(G)
    m = G.clearance_margin_m
    seen = set()
    for b in range(len(ws)):
        w = float(ws[b])
        o = float(G.opening(w))
        for k in range(params.n_approaches):
            for c, off in enumerate(offsets):
                box = swept_boxes(G, w, o, off, approach)
                local = (cloud - T[b, k, :3, 3]) @ T[b, k, :3, :3]
                X = np.abs(local[:, 0])
                corners = []
                for lo, hi in box:
                    for sx in (lo[0], hi[0], -lo[0], -hi[0]):
                        for sy in (lo[1], hi[1]):
                            for sz in (lo[2], hi[2]):
                                corners.append([sx, sy, sz])
                lowest = (np.array(corners) @ T[b, k, :3, :3].T + T[b, k, :3, 3])[:, 2].min()

                def dist(bi, pts_x, pts, box=box):
                    lo, hi = box[bi]
                    q = np.stack([pts_x, pts[:, 1], pts[:, 2]], 1)
                    return np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0), axis=1)

                outside_slab = X >= w / 2 + params.contact_tol_m
                d_open = dist(0, X, local)[outside_slab]
                d_rest = np.min([dist(bi, X, local)[outside_slab] for bi in range(1, 5)], axis=0)
                d_palm = dist(5, X, local)
                if lowest < m:
                    want = TABLE
                elif d_open.size and d_open.min() < m:
                    want = PAD_OVERLAP
                elif (d_rest.size and d_rest.min() < m) or d_palm.min() < m:
                    want = CLOUD
                else:
                    want = 6
                assert stage[b, k, c] == want, (b, k, c)
                seen.add(want)
                if want == 6:
                    ref = min(lowest, d_open.min(initial=np.inf), d_rest.min(initial=np.inf),
                              d_palm.min(), params.clearance_cap_m)
                    assert clear[b, k, c] == pytest.approx(ref, abs=2e-6)
    assert ({TABLE, CLOUD, 6} if case == "block" else {TABLE, PAD_OVERLAP, CLOUD, 6}) <= seen


def test_coarse_palm_obstacles_cover_their_points():
    P = np.random.default_rng(1).uniform(-0.05, 0.05, size=(2000, 3))
    cen, rad = coarse_obstacles(P, 0.005)
    # every point is within its voxel's radius of some centroid
    d = np.linalg.norm(P[:, None, :] - cen[None], axis=2) - rad[None]
    assert (d.min(axis=1) <= 1e-12).all() and (rad <= 0.005 * math.sqrt(3) / 2 * 2).all()


def test_params_and_reasons():
    assert REASONS[EXECUTABLE] == "executable" and len(REASONS) == 6
    with pytest.raises(ValueError, match="rank_by"):
        ExecutableParams(rank_by="best")
    with pytest.raises(ValueError, match="n_approaches"):
        ExecutableParams(n_approaches=0)
    thin = GripperParams(pad_thickness_m=0.004)
    ev = _evaluation([-0.02, 0, 0.02], [0.02, 0, 0.02], [-1, 0, 0], [1, 0, 0],
                     np.array([[0, 0, 0.0], [0, 0, 0.04]]))
    with pytest.raises(ValueError, match="pad_thickness_m"):
        executable_grasps(ev, np.zeros((2, 3)), np.zeros((2, 3)), gripper=thin)


# -- wrench qualities -------------------------------------------------------------------------
W, H, MU, RHO = 0.04, 0.02, 0.5, 0.002
_P1, _P2 = np.array([[-W / 2, 0, H]]), np.array([[W / 2, 0, H]])
_N1, _N2 = np.array([[-1.0, 0, 0]]), np.array([[1.0, 0, 0]])


@pytest.mark.parametrize("com, expected", [
    ((0, 0, H), 2 * MU),                                              # through the COM
    ((0, 0.005, H), 2 / math.sqrt(1 / MU ** 2 + 0.005 ** 2 / (MU * RHO) ** 2)),  # beside: twist
    ((0, 0, H - 0.01), 2 * MU),                                       # hanging below the axis
    ((0.005, 0, H), MU / (0.5 + 0.005 / W)),                          # along the axis: lever
])
def test_gravity_resistance_hand_cases(com, expected):
    q = gravity_resistance(_P1, _P2, _N1, _N2, com, MU, RHO)
    assert q[0] == pytest.approx(expected, rel=1e-12)


def test_gravity_resistance_limits():
    # Vertical axis: the weight presses on the lower pad; the upper one unloads at W = 2 G.
    q = gravity_resistance([[0, 0, 0.01]], [[0, 0, 0.05]], [[0, 0, -1]], [[0, 0, 1]],
                           [0, 0, 0.03], MU, RHO)
    assert q[0] == pytest.approx(2.0)
    # No torsion: any twist about the axis is unresisted.
    assert gravity_resistance(_P1, _P2, _N1, _N2, (0, 0.005, H), MU, 0.0)[0] == 0.0
    # A wedge beyond the friction cone is not force-closure: 0; inside it, less than opposed.
    b = math.radians(30)
    tilt1, tilt2 = [-math.cos(b), 0, math.sin(b)], [math.cos(b), 0, math.sin(b)]
    assert gravity_resistance(_P1, _P2, [tilt1], [tilt2], (0, 0, H), MU, RHO)[0] == 0.0
    b = math.radians(10)
    tilt1, tilt2 = [-math.cos(b), 0, math.sin(b)], [math.cos(b), 0, math.sin(b)]
    q = gravity_resistance(_P1, _P2, [tilt1], [tilt2], (0, 0, H), MU, RHO)[0]
    assert 0 < q and q != pytest.approx(2 * MU)
    # Invariant under a rotation about the vertical and a translation.
    R = np.array([[0.6, -0.8, 0], [0.8, 0.6, 0], [0, 0, 1.0]])
    t = np.array([0.3, -0.1, 0.0])
    com = np.array([0.003, 0.004, H - 0.002])
    a = gravity_resistance(_P1, _P2, _N1, _N2, com, MU, RHO)
    bq = gravity_resistance(_P1 @ R.T + t, _P2 @ R.T + t, _N1 @ R.T, _N2 @ R.T, R @ com + t, MU,
                            RHO)
    assert a[0] == pytest.approx(bq[0], rel=1e-12)
    with pytest.raises(ValueError, match="distinct contacts"):
        gravity_resistance(_P1, _P1, _N1, _N2, (0, 0, H), MU, RHO)


def test_ferrari_canny_soft_properties():
    base = ferrari_canny_soft(_P1, _P2, _N1, _N2, (0, 0, H), MU, RHO, 0.03)[0]
    assert base > 0
    # More friction or a longer torsion lever: a larger ball; a frictionless pair: none.
    assert ferrari_canny_soft(_P1, _P2, _N1, _N2, (0, 0, H), 2 * MU, RHO, 0.03)[0] > base
    assert ferrari_canny_soft(_P1, _P2, _N1, _N2, (0, 0, H), MU, 4 * RHO, 0.03)[0] > base
    assert ferrari_canny_soft(_P1, _P2, _N1, _N2, (0, 0, H), 1e-9, 0.0, 0.03)[0] == \
        pytest.approx(0.0, abs=1e-9)
    # A COM off the axis shrinks it.
    assert ferrari_canny_soft(_P1, _P2, _N1, _N2, (0, 0.01, H), MU, RHO, 0.03)[0] < base


def test_executable_grasps_travel_as_messages(exact_block):
    from common.codec import decode, encode

    st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    patches = find_patches(st.points, st.view_dirs)
    ev = evaluate_grasps(patches.centres, patches.normals, st.points)
    ex = executable_grasps(ev, st.points, st.view_dirs)
    msgs = executable_messages(ev, ex, top_k=3)
    assert len(msgs) == 3
    # ranked by q_gravity (the default), best first
    assert [m.q_gravity for m in msgs] == sorted((m.q_gravity for m in msgs), reverse=True)
    back = decode(encode(msgs[0]))
    np.testing.assert_array_equal(back.T_world_gripper, ex.T_world_gripper[0])
    np.testing.assert_array_equal(back.approach, ex.approach[0])
    assert back.clearance_m == ex.clearance_m[0] and back.quality == ev.quality[ex.rows[0]]
    assert back.as_dict()["opening_m"] == pytest.approx(float(ev.width[ex.rows[0]]) + 0.02)


def test_examination_is_capped_and_ranked(exact_block):
    st = _fuse(exact_block, [(0.0, 45.0), (180.0, 45.0)])
    patches = find_patches(st.points, st.view_dirs)
    ev = evaluate_grasps(patches.centres, patches.normals, st.points)
    capped = executable_grasps(ev, st.points, st.view_dirs,
                               params=ExecutableParams(max_examined=5, max_executable=None))
    assert capped.examined.size == 5
    by_q = executable_grasps(ev, st.points, st.view_dirs,
                             params=ExecutableParams(rank_by="quality", max_executable=5))
    assert (np.diff(ev.quality[by_q.rows]) <= 0).all()
    assert (np.diff(executable_grasps(ev, st.points, st.view_dirs).q_gravity) <= 0).all()


def test_a_view_registered_just_below_the_table_carves_only_with_the_tolerance():
    # A horizon view registered 0.3 deg low: d_z = -0.0052 (issue 11's notes).
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.04], (500, 3))
    low = np.array([[math.cos(math.radians(-0.3)), 0.0, math.sin(math.radians(-0.3))]])
    off = VisibilityParams(below_table_tolerance_rad=0.0)
    assert DepthMaps(cloud, low, off).directions.shape == (0, 3)  # no tolerance: table blocks it
    maps = DepthMaps(cloud, low)  # the default: 2 deg
    assert maps.params.below_table_tolerance_rad == pytest.approx(math.radians(2))
    assert maps.directions.shape == (1, 3)
    ahead = np.array([[0.05, 0.0, 0.02]])  # between the sensor and the cloud: seen free
    assert maps.seen_free(ahead).all() and not DepthMaps(cloud, low, off).seen_free(ahead).any()
    # a view 3 deg low stays blocked at 2 deg
    lower = np.array([[math.cos(math.radians(-3)), 0.0, math.sin(math.radians(-3))]])
    assert DepthMaps(cloud, lower, maps.params).directions.shape == (0, 3)
    with pytest.raises(ValueError, match="below_table_tolerance_rad"):
        VisibilityParams(below_table_tolerance_rad=-0.1)


# -- pads resting on the surface in front of a contact (ExecutableParams.rest_depth_m) -----
def _spool(rim_m: float = 0.005, step: float = 0.0015) -> np.ndarray:
    """A can lying along x on the table: radius 30 mm, 100 mm long between its rims, each end
    a flat disc (radius 27 mm) recessed ``rim_m`` inside a rim ring; centre 35 mm up."""
    r, half, cz = 0.030, 0.050, 0.035
    th = np.arange(0.0, 2 * np.pi, step / r)
    xs = np.arange(-half, half + 1e-9, step)
    side = np.stack([np.repeat(xs, th.size), np.tile(r * np.cos(th), xs.size),
                     cz + np.tile(r * np.sin(th), xs.size)], axis=1)
    g = np.arange(-0.027, 0.027 + 1e-9, step)
    yy, zz = np.meshgrid(g, g)
    disc = (yy ** 2 + zz ** 2) <= 0.027 ** 2
    parts = [side]
    for sx in (-1.0, 1.0):
        parts.append(np.stack([np.full(disc.sum(), sx * (half - rim_m)), yy[disc],
                               cz + zz[disc]], axis=1))
        ring = np.arange(0.027, r + 1e-9, step / 2)
        for rr in ring:
            t = np.arange(0.0, 2 * np.pi, step / rr)
            parts.append(np.stack([np.full(t.size, sx * half), rr * np.cos(t),
                                   cz + rr * np.sin(t)], axis=1))
    return np.vstack(parts)


def test_rest_contacts_move_out_to_the_outermost_surface_within_reach():
    from scipy.spatial import cKDTree

    from services.grasp.executable import rest_contacts

    # Contact 1 at the origin closing along +x: points 4 mm outside it (x = -4 mm) within
    # 20 mm of the closing line, one 8 mm out but 30 mm aside, one 15 mm out (past the depth).
    pts = np.array([[-0.004, 0.010, 0.0], [-0.008, 0.030, 0.0], [-0.015, 0.0, 0.0],
                    [0.002, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1015, 0.0, 0.0]])
    p1, p2 = np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0]])
    q1, q2, h = rest_contacts(cKDTree(pts), pts, p1, p2, depth_m=0.010, radius_m=0.020)
    np.testing.assert_allclose(h, [[0.004, 0.0015]], atol=1e-12)
    np.testing.assert_allclose(q1, [[-0.004, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(q2, [[0.1015, 0.0, 0.0]], atol=1e-12)
    # Nothing in front: the contacts stay.
    q1, q2, h = rest_contacts(cKDTree(pts[3:5]), pts[3:5], p1, p2, 0.010, 0.020)
    assert h.tolist() == [[0.0, 0.0]] and q1.tolist() == p1.tolist()


def test_pads_close_on_a_cans_rims_with_rest_depth():
    cloud = _spool(rim_m=0.005)
    p1, p2 = [-0.045, 0.0, 0.035], [0.045, 0.0, 0.035]
    ev = _evaluation(p1, p2, [-1, 0, 0], [1, 0, 0], cloud)
    base = dict(check_unknown=False, com_estimate="surface")
    # Without resting (the default): the rims stand 5 mm outside the recessed ends, inside
    # the pads' reach.
    assert ExecutableParams().rest_depth_m == 0.0
    ex = executable_grasps(ev, cloud, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)),
                           params=ExecutableParams(**base))
    assert ex.reason.tolist()[0] in (CLOUD, PAD_OVERLAP) and len(ex) == 0
    # A depth short of the rim leaves it an obstacle.
    ex = executable_grasps(ev, cloud, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)),
                           params=ExecutableParams(rest_depth_m=0.003, **base))
    assert len(ex) == 0
    # Resting on the rims: executable, contacts on the rim planes, 100 mm apart.
    ex = executable_grasps(ev, cloud, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)),
                           params=ExecutableParams(rest_depth_m=0.010, **base))
    assert ex.reason.tolist() == [EXECUTABLE] and ex.rested.tolist() == [True]
    np.testing.assert_allclose(ex.p1[0, 0], -0.050, atol=1e-9)
    np.testing.assert_allclose(ex.p2[0, 0], 0.050, atol=1e-9)
    assert ex.opening_m[0] >= 0.100
    g = executable_messages(ev, ex)[0]
    np.testing.assert_allclose(g.width, 0.100, atol=1e-9)
    np.testing.assert_allclose(g.p1, ex.p1[0])
    # The pads rest on the rim ring: a torsion lever of the ring's radius, not the disc's.
    assert ex.torsion_lever_m[0].min() > 0.02
