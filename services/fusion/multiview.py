"""Refine all views' poses together: a pose graph over pairwise registrations (open3d).

Registering each scan onto the fused model fixes it against the views before it, never the
other way round: the first scan anchors the frame and later errors accumulate along the
chain (report section 3.2.1, Bergevin et al., Eggert et al.). Here every pair of views that
overlaps gets a point-to-plane ICP edge started from the current estimates, weighted by its
information matrix; the pose graph (open3d multiway registration, Choi, Zhou & Koltun 2015)
is optimised with the first view fixed, so the model frame does not move. Edges between
consecutive views are trusted (odometry), the others are loop closures that the optimiser
may prune when they disagree with the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from common.geometry import invert_T, transform_points
from services.fusion.degeneracy import conditioning

__all__ = ["ViewRecord", "refine_poses", "points_in_model"]


@dataclass(frozen=True)
class ViewRecord:
    """One accepted view as fusion keeps it for refinement.

    Attributes
    ----------
    view_id : int
    points_sensor : (n, 3) float64
        The scan in its sensor frame, metres.
    normals_sensor : (n, 3) float64
        Its unit normals (towards its sensor), sensor frame.
    T_model_sensor : (4, 4) float64
        The view's pose in the model frame (nominal pose after its registration correction).
    direction_sensor : (3,) float64
        Its viewing direction (object -> sensor) in the sensor frame.
    """

    view_id: int
    points_sensor: np.ndarray
    normals_sensor: np.ndarray
    T_model_sensor: np.ndarray
    direction_sensor: np.ndarray


def _cloud(points, normals):
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    c.normals = o3d.utility.Vector3dVector(normals)
    return c


def refine_poses(views, tolerance_m: float, min_fitness: float = 1 / 30,
                 max_iterations: int = 30, min_eigen_ratio: float = 0.01,
                 max_jump: float = 3.0, robust_k: float = 1.0
                 ) -> tuple[list[np.ndarray], dict]:
    """Jointly refined ``T_model_sensor`` of every view, the first one fixed.

    Parameters
    ----------
    views : sequence of ViewRecord
        At least two; their current poses are the starting estimates.
    tolerance_m : float
        Pair distance of the edges' ICP (the registration tolerance), metres.
    min_fitness : float
        A pair of views sharing fewer than this fraction of the smaller one's points (at the
        refined edge) gets no edge (the report's n/30).
    max_iterations : int
        ICP iterations per edge.
    min_eigen_ratio : float
        An edge needs all six directions constrained at this ratio
        (:func:`services.fusion.degeneracy.conditioning`), else it is skipped.
    max_jump : float
        An edge whose ICP moves the view by more than this many tolerances (RMS over its
        points) from the current estimate is skipped (it found another minimum).
    robust_k : float
        The edge's fine ICP pass (at one tolerance) weighs its pairs by Tukey's biweight with
        ``k = robust_k`` tolerances (a pair whose point-to-plane residual reaches ``k``
        counts nothing, one nearer counts less the larger its residual), so that points one
        view has and the other only nearly has (edges, a partial view's rim) pull the edge
        less; 0: plain least squares (before session 9).
        The coarse pass (3 tolerances) stays plain, so an edge still absorbs a chain's error
        of more than ``k``.

    Returns
    -------
    poses : list of (4, 4) float64
        Refined poses, in the order of ``views``; ``poses[0]`` is ``views[0]``'s.
    info : dict
        ``edges`` (count), ``loop_closures``, ``skipped_degenerate`` (overlapping pairs
        left out because they do not fix all six directions).
    """
    if len(views) < 2:
        raise ValueError(f"refine_poses: expected at least 2 views, got {len(views)}")
    if not tolerance_m > 0:
        raise ValueError(f"refine_poses: expected tolerance_m > 0, got {tolerance_m!r}")
    if not (np.isfinite(robust_k) and robust_k >= 0):
        raise ValueError(f"refine_poses: expected robust_k >= 0 tolerances (0: plain least "
                         f"squares), got {robust_k!r}")
    reg = o3d.pipelines.registration
    clouds = [_cloud(v.points_sensor, v.normals_sensor) for v in views]
    T = [np.asarray(v.T_model_sensor, dtype=np.float64) for v in views]
    graph = reg.PoseGraph()
    for Ti in T:  # node pose: node frame -> model frame
        graph.nodes.append(reg.PoseGraphNode(Ti))
    criteria = reg.ICPConvergenceCriteria(1e-6, 1e-6, max_iterations)
    estimation = reg.TransformationEstimationPointToPlane()
    fine = (reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=robust_k * tolerance_m))
            if robust_k > 0 else estimation)
    edges = loops = skipped = jumped = 0
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            # edge transform maps j's frame into i's frame
            init = invert_T(T[i]) @ T[j]
            # two passes: a coarse one at 3 tolerances absorbs the chain's error first
            Tij = init
            for d, how in ((3 * tolerance_m, estimation), (tolerance_m, fine)):
                res = reg.registration_icp(clouds[j], clouds[i], d, Tij, how, criteria)
                Tij = np.asarray(res.transformation).copy()
            # The views are already registered to about a tolerance: an edge that moves a
            # view by more than max_jump tolerances found another minimum, not a refinement.
            d = transform_points(Tij, views[j].points_sensor) - transform_points(
                init, views[j].points_sensor)
            if np.sqrt(np.mean(np.sum(d * d, axis=1))) > max_jump * tolerance_m:
                jumped += 1
                continue
            n_small = min(len(views[i].points_sensor), len(views[j].points_sensor))
            pairs = np.asarray(res.correspondence_set, dtype=np.int64).reshape(-1, 2)
            if len(pairs) < max(min_fitness * n_small, 3):
                continue
            # An overlap that lets the pair slide (a shared plane) would pull the views
            # along the slide: only edges whose pairs fix all six directions.
            cond = conditioning(transform_points(Tij, views[j].points_sensor), pairs,
                                views[i].normals_sensor, tolerance_m)
            if not cond.constrained(min_eigen_ratio).all():
                skipped += 1
                continue
            info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i],
                                                                 tolerance_m, Tij)
            loop = j != i + 1
            graph.edges.append(reg.PoseGraphEdge(j, i, Tij, info, uncertain=loop))
            edges += 1
            loops += int(loop)
    option = reg.GlobalOptimizationOption(max_correspondence_distance=tolerance_m,
                                          edge_prune_threshold=0.25, reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    anchor = T[0] @ invert_T(np.asarray(graph.nodes[0].pose))
    poses = [anchor @ np.asarray(node.pose) for node in graph.nodes]
    return poses, {"edges": edges, "loop_closures": loops, "skipped_degenerate": skipped,
                   "skipped_jump": jumped}


def points_in_model(view: ViewRecord, T_model_sensor=None) -> np.ndarray:
    """The view's points in the model frame, (n, 3) metres."""
    return transform_points(view.T_model_sensor if T_model_sensor is None else T_model_sensor,
                            view.points_sensor)
