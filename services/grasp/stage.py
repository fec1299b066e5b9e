"""The grasp stage on one fused cloud: patches, then scored grasps, and their messages.

The grasp service publishes exactly what these return; the shared perception step
(:mod:`services.perception.pipeline`) calls the same functions in process.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from common import messages as m
from common.params import PerceptionParams
from services.grasp.executable import executable_grasps, executable_messages
from services.grasp.grasps import evaluate_grasps, to_messages
from services.grasp.patches import find_patches

__all__ = ["grasp_stage", "patches_message", "grasp_set_message"]


def grasp_stage(points: np.ndarray, view_dirs: np.ndarray, params: PerceptionParams):
    """Patches and grasps on a fused cloud; returns ``(patches, evaluation, timings_ms)``.

    With ``params.executable_search`` the executable-grasp search runs on the evaluation
    (``evaluation.executable``), and :func:`grasp_set_message` publishes the executable
    grasps (ranked by ``params.executable.rank_by``) beside the report's ranking.
    """
    t0 = time.perf_counter()
    patches = find_patches(points, view_dirs, params.patches)
    t1 = time.perf_counter()
    evaluation = evaluate_grasps(patches.centres, patches.normals, points, params.grasps)
    t2 = time.perf_counter()
    timings = {"patches_ms": 1e3 * (t1 - t0), "grasps_ms": 1e3 * (t2 - t1)}
    if params.executable_search:
        ex = executable_grasps(evaluation, points, view_dirs, params.gripper, params.executable)
        evaluation = dataclasses.replace(evaluation, executable=ex)
        timings["executable_ms"] = 1e3 * (time.perf_counter() - t2)
    return patches, evaluation, timings


def patches_message(run_id: str, n_views: int, patches) -> m.Patches:
    return m.Patches(run_id=run_id, n_views=n_views, centres=patches.centres,
                     normals=patches.normals, n_points=np.asarray(patches.n_points, np.int64),
                     mse_m2=np.asarray(patches.mse_m2, np.float64),
                     labels=np.asarray(patches.labels, np.int64))


def grasp_set_message(run_id: str, n_views: int, n_points: int, n_patches: int, evaluation,
                      top_k: int = PerceptionParams().top_k) -> m.GraspSet:
    ex = evaluation.executable
    return m.GraspSet(run_id=run_id, n_views=n_views, n_points=int(n_points),
                      n_patches=int(n_patches),
                      grasps_considered=int(evaluation.grasps_considered),
                      pairs_scored=int(evaluation.pairs_scored),
                      force_closure=int(evaluation.force_closure),
                      grasps=list(to_messages(evaluation, top_k)),
                      executable=([] if evaluation.executable is None else
                                  executable_messages(evaluation, evaluation.executable, top_k)),
                      executable_searched=evaluation.executable is not None,
                      centroid=np.asarray(evaluation.centroid, np.float64),
                      max_radius_m=float(evaluation.m), stamp=m.now(),
                      mu=float(evaluation.params.mu),
                      min_width_m=float(evaluation.params.min_width_m),
                      max_width_m=float(evaluation.params.max_width_m),
                      mass_kg=None if ex is None or ex.mass_kg is None else float(ex.mass_kg),
                      grip_force_n=None if ex is None or ex.grip_force_n is None
                      else float(ex.grip_force_n),
                      design_mu=None if ex is None or ex.design_mu is None
                      else float(ex.design_mu))
