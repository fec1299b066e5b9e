"""Message contracts shared by every service (frozen, versioned dataclasses).

All lengths are metres, angles degrees only where the field name says ``_deg``,
times seconds. Arrays are validated for dtype, shape and finiteness on encode
and decode (see :mod:`common.codec`).
"""

from __future__ import annotations

import time

import numpy as np

from common.codec import array_field, register

__all__ = [
    "RunRequest",
    "ScanRequest",
    "Scan",
    "RegistrationReport",
    "FusedCloud",
    "Patches",
    "Grasp",
    "GraspSet",
    "ViewDecision",
    "RunResult",
    "ErrorReport",
]


@register
class RunRequest:
    """Anyone -> planner: search for a grasp on the object in front of the scanner.

    A loop field left ``None`` means the default of :class:`common.params.LoopParams` (the
    planner's own tree); ``initial_elevation_deg`` ``None`` likewise. ``robot`` names the
    robot cell whose scanner takes the views (``nbv serve scanner --robot ID``); ``""`` is the
    default robot, a scanner started without ``--robot``.
    """

    run_id: str
    object: str = ""
    strategy: str = "seed"
    initial_view_id: int = -1
    initial_azimuth_deg: float = 0.0
    initial_elevation_deg: float | None = None
    seed: int = 0
    quality_threshold: float | None = None
    criterion: str | None = None
    max_views: int | None = None
    earlier_grasps: str | None = None
    vote_margin: float | None = None
    robot: str = ""


@register
class ScanRequest:
    """Planner -> scanner: capture one view."""

    run_id: str
    object: str
    view_id: int
    azimuth_deg: float
    elevation_deg: float
    seed: int = 0
    request_id: str = ""


@register
class Scan:
    """One range view.

    ``points`` are in the sensor frame; ``T_world_sensor`` is the *nominal*
    pose the robot believes (with its kinematic error), ``view_direction`` the
    nominal unit direction object -> sensor in the world frame. The true pose
    travels apart in ``T_world_sensor_true`` and is read only to evaluate
    registration, never by an algorithm.
    """

    run_id: str
    object: str
    view_id: int
    azimuth_deg: float
    elevation_deg: float
    points: np.ndarray = array_field("float64", (None, 3))
    T_world_sensor: np.ndarray = array_field("float64", (4, 4))
    view_direction: np.ndarray = array_field("float64", (3,))
    spacing_m: float = 1e-3
    pose_sigma_m: float = 0.0
    pose_sigma_rad: float = 0.0
    stamp: float = 0.0
    T_world_sensor_true: np.ndarray | None = array_field("float64", (4, 4), optional=True)


@register
class RegistrationReport:
    """Outcome of registering one scan onto the fused model (report Table A.2)."""

    view_id: int
    accepted: bool
    reason: str
    rule: str
    n_points: int
    correspondences: int
    mean_error_mm: float | None
    fitness: float
    T_world_sensor: np.ndarray = array_field("float64", (4, 4))
    correction_mm: float = 0.0
    correction_deg: float = 0.0
    condition_number: float | None = None
    pose_error_mm: float | None = None
    pose_error_deg: float | None = None
    elapsed_s: float = 0.0
    n_fused: int = 0
    frozen_axes: list[str] = ()


@register
class FusedCloud:
    """The fused model R = Q u T P (report section 3.3) after one more scan."""

    run_id: str
    object: str
    views: list[int]
    points: np.ndarray = array_field("float64", (None, 3))
    view_dirs: np.ndarray = array_field("float64", (None, 3))
    registration: RegistrationReport | None = None
    stamp: float = 0.0


@register
class Patches:
    """Planar grasping patches (report chapter 4)."""

    run_id: str
    n_views: int
    centres: np.ndarray = array_field("float64", (None, 3))
    normals: np.ndarray = array_field("float64", (None, 3))
    n_points: np.ndarray = array_field("int64", (None,))
    mse_m2: np.ndarray = array_field("float64", (None,))
    labels: np.ndarray | None = array_field("int64", (None,), optional=True)


@register
class Grasp:
    """One two-finger grasp. Qualities in [0, 1], higher is better; ``mu_min`` lower is better.

    The report's fields (``p1 .. mu_min``) are always set. An *executable* grasp
    (services.grasp.executable) also carries the gripper pose that reaches it clear of the
    table, the cloud and unseen space: ``approach`` (unit, the direction the gripper moves
    in), ``T_world_gripper`` (x = closing axis p1 -> p2, z = approach, origin the contact
    midpoint), ``clearance_m`` (smallest gap on the motion), ``opening_m`` (pre-grasp
    opening), ``q_gravity`` (weight held per unit grip force, higher is better) and
    ``pad_offset_m`` (where the pads' centres sit along the approach from the contacts:
    negative = the contacts near the fingertips); ``None`` where the grasp was not checked
    (schema version 2). ``q_gravity_design``: ``q_gravity`` at the search's design friction
    (``ExecutableParams.design_mu``), the measure of the executable criterion's weight rule
    (schema version 4). With ``ExecutableParams.rest_depth_m`` (opt-in) an executable grasp's
    ``p1``, ``p2`` and ``width`` may be its patches' contacts moved out along the closing axis
    to the surface the pads close on first (services.grasp.executable.rest_contacts); the
    other report fields stay the patches'.
    """

    p1: np.ndarray = array_field("float64", (3,))
    p2: np.ndarray = array_field("float64", (3,))
    n1: np.ndarray = array_field("float64", (3,))
    n2: np.ndarray = array_field("float64", (3,))
    width: float = 0.0
    q_friction: float = 0.0
    q_distance: float = 0.0
    quality: float = 0.0
    mu_min: float = 0.0
    approach: np.ndarray | None = array_field("float64", (3,), optional=True)
    T_world_gripper: np.ndarray | None = array_field("float64", (4, 4), optional=True)
    clearance_m: float | None = None
    opening_m: float | None = None
    q_gravity: float | None = None
    pad_offset_m: float | None = None
    q_gravity_design: float | None = None

    def as_dict(self) -> dict:
        out = {"quality": self.quality, "q_friction": self.q_friction,
               "q_distance": self.q_distance, "mu_min": self.mu_min,
               "p1": self.p1.tolist(), "p2": self.p2.tolist(), "n1": self.n1.tolist(),
               "n2": self.n2.tolist(), "width": self.width}
        if self.approach is not None:   # executable grasps only: older outputs stay as they were
            out.update(approach=self.approach.tolist(),
                       T_world_gripper=(None if self.T_world_gripper is None
                                        else self.T_world_gripper.tolist()),
                       clearance_m=self.clearance_m, opening_m=self.opening_m,
                       q_gravity=self.q_gravity, pad_offset_m=self.pad_offset_m)
            if self.q_gravity_design is not None:
                out["q_gravity_design"] = self.q_gravity_design
        return out


@register
class GraspSet:
    """Ranked grasps found on one fused cloud (report chapter 5).

    ``grasps`` are the best force-closure grasps by the report's Q. When the grasp stage ran
    the executable-grasp search (``executable_searched``), ``executable`` holds the best
    grasps the gripper can execute, ranked by ``q_gravity`` (possibly none): a run whose
    criterion is ``executable`` is judged on that list, a ``report`` run on ``grasps``.

    ``mu``, ``min_width_m``, ``max_width_m``: the friction coefficient and gripper span the
    grasp stage scored with (its ``GraspParams``), so that a planner's model strategy
    (``antipodal``) predicts grasps with the gripper the grasp service used, in process and
    over Zenoh alike (schema version 3); ``None`` from a sender that does not say.

    ``mass_kg``, ``grip_force_n``, ``design_mu`` (executable search only, schema version 4):
    the object's weight the search estimated from this cloud (its volume estimate times the
    assumed density, ``ExecutableParams.density_kg_m3``), the gripper's squeeze per pad and the
    friction ``q_gravity_design`` was computed at: the executable criterion's weight rule
    (``LoopParams.weight_safety``) asks ``q_gravity_design >= s * mass_kg * g / grip_force_n``.
    """

    run_id: str
    n_views: int
    n_points: int
    n_patches: int
    grasps_considered: int
    pairs_scored: int
    force_closure: int
    grasps: list[Grasp]
    centroid: np.ndarray = array_field("float64", (3,))
    max_radius_m: float = 0.0
    stamp: float = 0.0
    executable: list[Grasp] = ()
    executable_searched: bool = False
    mu: float | None = None
    min_width_m: float | None = None
    max_width_m: float | None = None
    mass_kg: float | None = None
    grip_force_n: float | None = None
    design_mu: float | None = None


@register
class ViewDecision:
    """The planner's vote and choice of the next view (report chapter 6)."""

    run_id: str
    step: int
    cell_ids: np.ndarray = array_field("int64", (None,))
    votes: np.ndarray = array_field("float64", (None,))
    scores: np.ndarray = array_field("float64", (None,))
    seen: list[int] = ()
    excluded: list[int] = ()
    chosen_id: int | None = None
    chosen_azimuth_deg: float | None = None
    chosen_elevation_deg: float | None = None
    total_votes: float = 0.0
    reason: str = ""
    cell_directions: np.ndarray | None = array_field("float64", (None, 3), optional=True)
    stamp: float = 0.0


@register
class RunResult:
    """The final answer of one grasp search."""

    run_id: str
    object: str
    success: bool
    reason: str
    views: list[dict]
    quality_after: list[float]
    grasp: Grasp | None = None
    stamp: float = 0.0


@register
class ErrorReport:
    """Published on a service's error key when an input could not be used."""

    service: str
    key: str
    error: str
    stamp: float = 0.0
    #: ``"rejected"``: the sample did not decode (or was of the wrong type), so it cannot be
    #: a message of the pipeline, which only publishes valid ones; ``"failed"``: the service
    #: decoded it and could not use it.
    outcome: str = "failed"
    #: For ``"failed"``: the view id(s) the input was about (``Scan.view_id``,
    #: ``FusedCloud.views``), so a planner can tell its own run's input from a stranger's.
    views: list[int] = ()


def now() -> float:
    """Wall-clock stamp, seconds since the epoch."""
    return time.time()
