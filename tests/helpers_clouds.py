"""Fused clouds shared by the grasp tests."""

from __future__ import annotations


def block_seen_from_two_sides():
    """The built-in block (44 x 67 x 43 mm) scanned from azimuths 0 and 180 at 45 deg with
    exact poses and fused: ``(FusionState, PatchSet, GraspEvaluation)``."""
    from services.fusion.fusion import fuse_scan
    from services.grasp.grasps import evaluate_grasps
    from services.grasp.patches import find_patches
    from services.scanner.objects import load_object
    from services.scanner.scanner import Scanner

    scanner = Scanner(load_object("block"), pose_sigma_m=0.0, pose_sigma_deg=0.0, seed=0)
    st = None
    for v in [(0.0, 45.0), (180.0, 45.0)]:
        st, report = fuse_scan(st, scanner.capture(v))
        assert report.accepted, report.reason
    patches = find_patches(st.points, st.view_dirs)
    return st, patches, evaluate_grasps(patches.centres, patches.normals, st.points)
