"""The one parameter tree: every default of the algorithms is written here, once.

``NbvParams`` holds the scanner (object, view sphere, sensor, robot pose error), the
perception step (registration, patches, grasps) and the loop (threshold, view budget,
vote). The cores take the leaf dataclasses as plain typed arguments; the CLI flags
(:mod:`common.params_cli`), ``RunRequest`` (absent fields mean "the default here"), the
services and ``nbv evaluate`` all build from these defaults, so a default changed here
changes everywhere. SI units: metres, radians unless a name says ``_deg``/``_mm``.

Like KISS-ICP's config tree: frozen dataclasses validated on construction, no I/O but one
environment variable read at import: ``NBV_DEFAULTS`` (:data:`DEFAULTS`), which selects the
defaults of an earlier session so that the figures measured with them reproduce.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields, replace

#: Sets of defaults ``NBV_DEFAULTS`` may name: ``session12`` (the current ones, also when the
#: variable is unset or empty), ``session11`` (session 11's: no pose prior in registration),
#: ``session10`` (also ``antipodal``'s look-ahead weight 0.5) and ``session9`` (those of
#: sessions 1-9: the lenient registration with open3d's legacy normals, ``antipodal``'s front
#: share 0.05 and look-ahead weight 0.5; docs/architecture.md, "Defaults that changed").
DEFAULTS_SETS = ("session12", "session11", "session10", "session9")


def _defaults_set() -> str:
    value = os.environ.get("NBV_DEFAULTS", "").strip() or "session12"
    if value not in DEFAULTS_SETS:
        raise ValueError(f"NBV_DEFAULTS: expected one of {DEFAULTS_SETS} (or unset), got "
                         f"{value!r}")
    return value


#: The defaults in force (``NBV_DEFAULTS``, read once at import).
DEFAULTS = _defaults_set()
_SESSION9 = DEFAULTS == "session9"

__all__ = ["DepthCamera", "SENSOR_KINDS", "SensorModel", "ScannerParams", "RegistrationParams",
           "PatchParams", "GraspParams", "GripperParams", "ROBOTIQ_2F_140", "STUDY_PADS",
           "GRIPPERS", "gripper_preset",
           "VisibilityParams", "ExecutableParams", "PerceptionParams", "VoteParams", "LoopParams",
           "NbvParams", "METHODS", "NORMALS_METHODS", "EARLIER_GRASPS", "CRITERIA", "GRAVITY_M_S2",
           "STRICT_REGISTRATION", "LENIENT_REGISTRATION", "REGISTRATION_RULES",
           "registration_rule_name", "DEFAULTS",
           "DEFAULTS_SETS",
           "DecompositionParams", "PhysicsParams"]

#: Registration methods (:attr:`RegistrationParams.method`).
METHODS = ("point_to_plane", "point_to_point")
#: Normal estimation methods (``RegistrationParams.normals_method``,
#: :func:`services.fusion.registration.estimate_normals`).
NORMALS_METHODS = ("legacy", "tensor")
#: What ends a search (:attr:`LoopParams.criterion`) -> (the ``Grasp`` field it ranks and
#: judges by, its default threshold). ``report``: the report's Q >= 0.75 (section 5.5).
#: ``executable``: an executable grasp with ``q_gravity`` >= 0.35, calibrated on the physics
#: study so that the grasps above it held in every condition (docs/grasping.md, section 4.5),
#: which also holds ``LoopParams.weight_safety`` times the object's estimated weight (the
#: weight rule; docs/physics.md).
CRITERIA = {"report": ("quality", 0.75), "executable": ("q_gravity", 0.35)}
#: Gravitational acceleration, m/s^2 (the physics check's ``gravity``; weight = mass x this).
GRAVITY_M_S2 = 9.81
#: Range-sensor models (:attr:`SensorModel.kind`).
SENSOR_KINDS = ("laser", "depth")
#: How grasps of earlier views count (:attr:`LoopParams.earlier_grasps`).
EARLIER_GRASPS = ("rescore", "keep", "drop")


@dataclass(frozen=True)
class DepthCamera:
    """A perspective (pinhole) depth camera like a common active-stereo RGB-D camera (an Intel
    RealSense D415-class sensor at 640 x 480), used when ``SensorModel.kind == "depth"``.

    Depth noise follows the stereo error model ``sigma(z) = z^2 * subpixel / (fx * baseline)``
    (Intel's D400 depth RMS-error formula): it grows with the square of range, 0.39 mm at
    0.4 m and 0.87 mm at 0.6 m with these defaults.

    Attributes
    ----------
    width_px, height_px : int
        Image size, pixels.
    fx_px, fy_px : float
        Focal lengths, pixels (600 px at 640 px wide: 56 deg horizontal field of view).
    cx_px, cy_px : float or None
        Principal point, pixels (``None``: the image centre).
    baseline_m : float
        Stereo baseline, metres (D415: 55 mm).
    subpixel : float
        Disparity RMS error, pixels (Intel: 0.05-0.1 for a textured scene).
    grazing_limit_deg : float
        No return where the surface normal is further than this from the reversed ray.
    edge_jump_m : float
        A pixel whose depth differs from a 4-neighbour's by more than this (or whose
        neighbour has no depth) is dropped: stereo matching fails at depth edges.
    min_range_m, max_range_m : float
        Depth range with returns, metres.
    standoff_m : float
        Camera distance from the object's centre, metres (the scanner's views).
    """

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 600.0
    fy_px: float = 600.0
    cx_px: float | None = None
    cy_px: float | None = None
    baseline_m: float = 0.055
    subpixel: float = 0.08
    grazing_limit_deg: float = 70.0
    edge_jump_m: float = 0.01
    min_range_m: float = 0.16
    max_range_m: float = 3.0
    standoff_m: float = 0.4

    def __post_init__(self):
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 8192):
                raise ValueError(f"DepthCamera.{name}: expected an int in [1, 8192], got {v!r}")
        for name in ("fx_px", "fy_px", "baseline_m", "edge_jump_m", "max_range_m",
                     "standoff_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"DepthCamera.{name}: expected a finite value > 0, got {v!r}")
        if not (math.isfinite(self.subpixel) and self.subpixel >= 0):
            raise ValueError(f"DepthCamera.subpixel: expected >= 0 pixels, got {self.subpixel!r}")
        if not 0 < self.grazing_limit_deg <= 90:
            raise ValueError(f"DepthCamera.grazing_limit_deg: expected an angle in (0, 90] "
                             f"degrees, got {self.grazing_limit_deg!r}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"DepthCamera: expected 0 <= min_range_m < max_range_m, got "
                             f"{self.min_range_m!r} and {self.max_range_m!r}")

    @property
    def principal_point(self) -> tuple[float, float]:
        """``(cx, cy)`` in pixels."""
        return (0.5 * (self.width_px - 1) if self.cx_px is None else float(self.cx_px),
                0.5 * (self.height_px - 1) if self.cy_px is None else float(self.cy_px))

    def noise_sigma_m(self, depth_m):
        """Depth noise sigma at ``depth_m`` (metres, scalar or array): ``k * z^2``."""
        return self.subpixel / (self.fx_px * self.baseline_m) * depth_m ** 2

    def spacing_at(self, depth_m: float) -> float:
        """Pixel footprint at ``depth_m``: the sample spacing, metres."""
        return float(depth_m) / self.fx_px


@dataclass(frozen=True)
class SensorModel:
    """Range-sensor settings (SI units; the defaults are the report's, section 2.2.1).

    Attributes
    ----------
    spacing_m : float
        Sample spacing on the square grid in the sensor's x, y, metres (report: 1 mm).
    noise_sigma_m : float
        Standard deviation of the depth noise along the ray, metres (report: 15 um).
    grazing_limit_deg : float
        No return where the surface normal is further than this from the reversed ray.
    dropout_patches : int
        Number of seeded dark discs with no return.
    dropout_radius_m : float
        Radius of each dark disc, metres.
    standoff_m : float
        Distance from the object's centre to the sensor origin along the view, metres.
    table_z : float
        Height of the table plane in the world, metres.
    kind : str
        ``"laser"`` (the orthographic scanner above; default) or ``"depth"`` (the perspective
        :class:`DepthCamera` in ``camera``: its own noise, grazing limit, standoff and
        spacing; ``dropout_*`` and ``table_z`` apply to both).
    camera : DepthCamera
    """

    spacing_m: float = 1e-3
    noise_sigma_m: float = 15e-6
    grazing_limit_deg: float = 75.0
    dropout_patches: int = 0
    dropout_radius_m: float = 3e-3
    standoff_m: float = 0.3
    table_z: float = 0.0
    kind: str = "laser"
    camera: DepthCamera = field(default_factory=DepthCamera)

    def __post_init__(self):
        if self.kind not in SENSOR_KINDS:
            raise ValueError(f"SensorModel.kind: expected one of {SENSOR_KINDS}, got "
                             f"{self.kind!r}")
        checks = [("spacing_m", self.spacing_m > 0, "a positive spacing in metres"),
                  ("noise_sigma_m", self.noise_sigma_m >= 0, "a non-negative sigma in metres"),
                  ("grazing_limit_deg", 0 < self.grazing_limit_deg <= 90,
                   "an angle in (0, 90] degrees"),
                  ("dropout_patches", self.dropout_patches >= 0, "a non-negative count"),
                  ("dropout_radius_m", self.dropout_radius_m > 0, "a positive radius in metres"),
                  ("standoff_m", self.standoff_m > 0, "a positive distance in metres")]
        for name, ok, want in checks:
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise ValueError(f"SensorModel.{name}: expected {want}, got {value!r}")
        if int(self.dropout_patches) != self.dropout_patches:
            raise ValueError(f"SensorModel.dropout_patches: expected an integer, got "
                             f"{self.dropout_patches!r}")

    @property
    def view_standoff_m(self) -> float:
        """Distance from the object's centre to the sensor of this kind, metres."""
        return self.camera.standoff_m if self.kind == "depth" else self.standoff_m

    @property
    def scan_spacing_m(self) -> float:
        """Sample spacing of a scan at the object, metres (the laser's grid, or the depth
        camera's pixel footprint at its standoff)."""
        return (self.camera.spacing_at(self.camera.standoff_m) if self.kind == "depth"
                else self.spacing_m)


@dataclass(frozen=True)
class RegistrationParams:
    """Settings of :func:`register`.

    Attributes
    ----------
    tolerance_factor : float
        Pair tolerance as a multiple of the sampling spacing (the report: 1 mm at 1 mm, so 1).
    tolerance_m : float or None
        Absolute tolerance, metres; overrides ``tolerance_factor`` when given.
    method : str
        ``"point_to_plane"`` (default, see the module docstring) or ``"point_to_point"``.
    coarse_factor : float
        First maximum pair distance as a multiple of the displacement the declared pose error
        is expected to cause (at least three tolerances).
    n_stages : int
        Coarse-to-fine stages; the distances shrink geometrically to the tolerance.
    max_iterations : int
        ICP iterations per stage at most.
    convergence : float
        Relative change of fitness and RMS error that ends an open3d stage.
    coarse_points : int
        Most scan and model points used by the coarse stages and the first look at the
        overlap (an even stride of the raster-ordered scans); the last stage uses all.
    min_overlap_divisor : float
        Distinct when pairs < n / min_overlap_divisor (report: 30).
    min_facing : float
        With oriented model normals and the scan's viewing direction, model points whose
        normal has a smaller cosine with that direction are not matched: the sensor cannot
        have seen them (0.1: incidence up to 84 deg).
    max_sigma : float
        Kinematic bound, in declared standard deviations of the pose error.
    min_eigen_ratio : float
        A pose direction is constrained when its eigenvalue of the scaled point-to-plane
        information matrix is at least this fraction of the largest. Measured
        (``docs/registration.md``): at 0.003, 7 of 272 block view pairs slid along an edge
        and were rejected; at 0.03, 26 of 70 accepted pairs of the Stanford scan set froze
        real but weak constraints and kept up to 5 mm of pose error where ICP gets 0.2-1 mm.
    weak_factor : float
        Directions below ``weak_factor * min_eigen_ratio`` are weak: they may refine the
        nominal pose, but when the result breaks the kinematic bound they are frozen and the
        scan registered again before it is rejected.
    min_constrained : int
        Fewest constrained directions to accept (3, one shared plane: its two tilts and the
        offset along its normal; a narrow strip fixes only 2).
    normal_radius_factor : float
        Normal-estimation neighbourhood radius as a multiple of the spacing.
    normal_max_nn : int
        Most neighbours per normal.
    normals_method : str
        ``"tensor"`` (default since session 10) or ``"legacy"``: open3d's tensor or legacy
        normal estimation (:func:`services.fusion.registration.estimate_normals`; the same
        normals to 1e-10, the tensor one in two thirds of the time: what brings the
        registration step within issue 12's 40 ms / 100 ms, docs/registration.md).
    resolve_starts : int
        When the overlap leaves directions free or weak, the scan is also registered in all
        six directions from the nominal pose and from this many starts perturbed by the
        declared pose error; if every solve lands within ``agree_factor`` tolerances (RMS
        over the scan) of the others, the directions are resolved (``docs/registration.md``:
        on the bunny's 45 pairs x 5 starts, solves that agree to < 0.1 mm were all right,
        disagreeing ones spread by >= 1 mm). 3 (the default, the strict acceptance); 0 turns
        this off (:data:`LENIENT_REGISTRATION`).
    agree_factor : float
        Largest RMS spread of those solves, in tolerances.
    free_eigen_ratio : float
        A frozen direction whose eigenvalue ratio is below this is *free*: the overlap says
        nothing about it and the nominal pose is kept (``accepted-degenerate``, a flat face
        shared by two box views). Frozen directions the overlap does constrain, weakly
        (between this and ``min_eigen_ratio``), and that the six-direction solves could not
        resolve, make the scan ``unresolved`` (rejected): on the bunny every such
        registration kept 1-4 mm / 1-4 deg of error in 18 of 34 cases.
    min_degenerate_fitness : float
        ``unresolved`` applies only to overlaps of fewer than this fraction of the scan's
        points: a large overlap (two box views sharing a face, 45-60 % of the points) fixes
        its constrained directions reliably, and its weak ones (0.002-0.01, from normals
        smoothed across edges) are kept at the nominal pose; on the bunny, every wrong
        degenerate registration paired 4-16 % of the scan. 0.2 (the default, the strict
        acceptance); 0 turns the rule off (:data:`LENIENT_REGISTRATION`).
    min_weakest_information : float
        A registration that fixes all six directions is rejected as ``weak`` when its least
        constrained direction carries less than this information per scan point (smallest
        eigenvalue of the scaled point-to-plane information matrix x pairs / scan points):
        a small overlap that fixes every direction only barely. Measured
        (``docs/registration.md``, ``python -m services.bench.acceptance --builtin``): on the
        bunny's 45 pairs the accepted registrations below 5e-4 were chin + top3 (0.98-1.05 mm
        off the pose file, the one wrong acceptance among them) and bun045 + ear_back; on
        block + stone, 5e-4 turns away 12 of 39 wrong acceptances and 9 of 119 right ones.
        5e-4 (the default, the strict acceptance); 0 turns the rule off
        (:data:`LENIENT_REGISTRATION`).
    resolve_seed : int
        Seed of the perturbed starts (the decision is repeatable).
    multiview_min_views : int
        Once the model holds this many views, every accepted scan is followed by a joint
        refinement of all views' poses (pose graph, :mod:`services.fusion.multiview`) and
        the model is fused again from them; 0 turns it off.
    multiview_robust_k : float
        That refinement's edges weigh their fine ICP pass's pairs by Tukey's biweight with
        ``k`` this many tolerances (:func:`services.fusion.multiview.refine_poses`); 0: plain
        least squares. 1 (session 9): chosen on the three 4-scan bunny sequences of
        ``python -m services.bench.multiview`` (docs/registration.md, "Multi-view
        refinement").
    prior_weight : float
        ICP with a Gaussian prior on the correction from the declared pose error (the
        scan's ``pose_sigma_m`` / ``pose_sigma_rad``), counted as this share of a pair's
        information at one tolerance per sigma (services.fusion.degeneracy.constrained_icp):
        a weakly constrained direction stays near the nominal pose instead of sliding. 0
        turns it off. 0.001, on the solves of ``prior_min_frozen`` (the default since
        session 12; ``NBV_DEFAULTS=session11`` and earlier: 0): measured
        (docs/results_suite_notes.md, "Session 12") on the tuning objects over nine scanner
        seeds and held out over five, and on the bunny's 225 registrations (strict rule:
        unchanged, 176 right / 0 wrong accepted, its accepted solves being full-rank; on every
        solve, ``prior_min_frozen`` 0, 180 / 0; ``python -m services.bench.acceptance``).
    prior_min_frozen : int
        The prior applies to solves that keep at least this many of the six directions at
        the nominal pose (the degeneracy-aware solver's; 1, the default: every degenerate
        solve, where a weak direction can slide); a solve in all six directions stays
        open3d's ICP, without a prior. 0: every solve, in the Gauss-Newton solver (the
        opt-in prior of sessions 8-11).
    """

    tolerance_factor: float = 1.0
    tolerance_m: float | None = None
    method: str = "point_to_plane"
    coarse_factor: float = 2.0
    n_stages: int = 3
    max_iterations: int = 30
    convergence: float = 1e-6
    coarse_points: int = 2000
    min_overlap_divisor: float = 30.0
    min_facing: float = 0.1
    max_sigma: float = 4.0
    min_eigen_ratio: float = 0.01
    weak_factor: float = 3.0
    min_constrained: int = 3
    normal_radius_factor: float = 3.0
    normal_max_nn: int = 30
    normals_method: str = "legacy" if _SESSION9 else "tensor"
    resolve_starts: int = 0 if _SESSION9 else 3
    agree_factor: float = 0.1
    free_eigen_ratio: float = 1e-3
    min_degenerate_fitness: float = 0.0 if _SESSION9 else 0.2
    min_weakest_information: float = 0.0 if _SESSION9 else 5e-4
    resolve_seed: int = 0
    multiview_min_views: int = 0
    multiview_robust_k: float = 1.0
    prior_weight: float = 0.0 if DEFAULTS in ("session9", "session10", "session11") else 1e-3
    prior_min_frozen: int = 1

    def __post_init__(self):
        if self.normals_method not in NORMALS_METHODS:
            raise ValueError(f"RegistrationParams.normals_method: expected one of "
                             f"{NORMALS_METHODS}, got {self.normals_method!r}")
        if self.method not in METHODS:
            raise ValueError(f"RegistrationParams.method: expected one of {METHODS}, "
                             f"got {self.method!r}")
        for name in ("tolerance_factor", "coarse_factor", "convergence", "min_overlap_divisor",
                     "max_sigma", "min_eigen_ratio", "weak_factor", "normal_radius_factor",
                     "agree_factor", "free_eigen_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RegistrationParams.{name}: expected a finite number > 0, "
                                 f"got {value!r}")
        if not (isinstance(self.min_degenerate_fitness, (int, float))
                and 0.0 <= self.min_degenerate_fitness <= 1.0):
            raise ValueError(f"RegistrationParams.min_degenerate_fitness: expected a fraction "
                             f"in [0, 1] (0: the rule is off), got "
                             f"{self.min_degenerate_fitness!r}")
        if not (isinstance(self.multiview_robust_k, (int, float))
                and not isinstance(self.multiview_robust_k, bool)
                and math.isfinite(self.multiview_robust_k) and self.multiview_robust_k >= 0):
            raise ValueError(f"RegistrationParams.multiview_robust_k: expected a finite number "
                             f">= 0 tolerances (0: plain least squares), got "
                             f"{self.multiview_robust_k!r}")
        if not (isinstance(self.prior_weight, (int, float))
                and not isinstance(self.prior_weight, bool)
                and math.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise ValueError(f"RegistrationParams.prior_weight: expected a finite number >= 0 "
                             f"(0: no prior), got {self.prior_weight!r}")
        if not (isinstance(self.prior_min_frozen, int)
                and not isinstance(self.prior_min_frozen, bool)
                and 0 <= self.prior_min_frozen <= 6):
            raise ValueError(f"RegistrationParams.prior_min_frozen: expected an integer "
                             f"0-6 (directions kept at the nominal pose), got "
                             f"{self.prior_min_frozen!r}")
        w = self.min_weakest_information
        if not (isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w)
                and w >= 0):
            raise ValueError(f"RegistrationParams.min_weakest_information: expected a finite "
                             f"number >= 0 (0: the rule is off), got {w!r}")
        if self.tolerance_m is not None and not (math.isfinite(self.tolerance_m)
                                                 and self.tolerance_m > 0):
            raise ValueError(f"RegistrationParams.tolerance_m: expected None or metres > 0, "
                             f"got {self.tolerance_m!r}")
        if not (math.isfinite(self.min_facing) and -1.0 <= self.min_facing < 1.0):
            raise ValueError(f"RegistrationParams.min_facing: expected a cosine in [-1, 1), "
                             f"got {self.min_facing!r}")
        for name, lo, hi in (("n_stages", 1, 10), ("max_iterations", 1, 1000),
                             ("min_constrained", 1, 6), ("normal_max_nn", 3, 1000),
                             ("coarse_points", 100, 10_000_000), ("resolve_starts", 0, 20),
                             ("resolve_seed", 0, 2**63 - 1), ("multiview_min_views", 0, 1000)):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
                raise ValueError(f"RegistrationParams.{name}: expected an int in [{lo}, {hi}], "
                                 f"got {value!r}")

    def tolerance(self, spacing_m: float) -> float:
        """Pair tolerance, metres, for scans sampled at ``spacing_m``."""
        if self.tolerance_m is not None:
            return float(self.tolerance_m)
        return self.tolerance_factor * float(spacing_m)

    def schedule(self, tolerance_m: float, expected_m: float):
        """Maximum pair distances of the stages, metres, decreasing to ``tolerance_m``.

        ``expected_m`` is the displacement the declared pose error is expected to cause.
        """
        import numpy as np  # lazily: the tree itself stays free of numpy (nbv --help)

        if self.n_stages == 1:
            return np.array([float(tolerance_m)])
        start = max(self.coarse_factor * expected_m, 3.0 * tolerance_m)
        return np.geomspace(start, tolerance_m, self.n_stages)


#: The acceptance test of issue 12 (docs/registration.md), the default since session 10:
#: degenerate scans are solved again in six directions from 3 perturbed starts (resolved when
#: they agree), and weakly constrained small overlaps that do not agree are rejected as
#: ``unresolved``, and ones that fix every direction only barely as ``weak``. On the bunny's
#: 225 registrations it accepts 0 wrong ones where :data:`LENIENT_REGISTRATION` accepts 18
#: (``python -m services.bench.acceptance``). It costs views where early scans register
#: weakly (the stone): the planner's ``AntipodalParams.front_share_scale`` (0.2) is set for it.
#: Since session 12 its degenerate solves carry the declared pose error as a prior
#: (``prior_weight`` 0.001), which keeps more of the stone's slides near the nominal pose.
#: (With ``NBV_DEFAULTS=session9``: this acceptance with the legacy normals, session 9's opt-in
#: strict rule.)
STRICT_REGISTRATION = RegistrationParams(resolve_starts=3, min_degenerate_fitness=0.2,
                                         min_weakest_information=5e-4)

#: The registration of sessions 1-9 (the report-era acceptance: the overlap gate, the
#: kinematic bound and the degeneracy freeze only; open3d's legacy normals). It accepts
#: registrations that are wrong (18 of the bunny's 225 by more than 1 deg or 1 mm RMS) and
#: is kept to reproduce the figures measured with it: ``--registration lenient``
#: (``nbv evaluate``, ``nbv serve fusion``, ``scripts/nbv_suite.py``; with
#: ``--antipodal-set front_share_scale=0.05`` for the planner of those figures).
LENIENT_REGISTRATION = RegistrationParams(normals_method="legacy", resolve_starts=0,
                                          min_degenerate_fitness=0.0,
                                          min_weakest_information=0.0, prior_weight=0.0)

#: ``--registration`` choices: the rule's name and its parameters.
REGISTRATION_RULES = {"strict": STRICT_REGISTRATION, "lenient": LENIENT_REGISTRATION}


def registration_rule_name(params: RegistrationParams | None = None) -> str:
    """The name in :data:`REGISTRATION_RULES` of ``params`` (None: the tree's default), or
    ``"custom"`` when it is neither rule."""
    params = RegistrationParams() if params is None else params
    return next((n for n, p in REGISTRATION_RULES.items() if p == params), "custom")

@dataclass(frozen=True)
class PatchParams:
    """Thresholds of the patch finder (report sections 4.2.1-4.2.3).

    Attributes
    ----------
    radius_m : float
        Contact radius, metres: a neighbour belongs to the candidate patch when
        its distance to the seed is ``<= radius_m`` (the report's ``< 2.5 mm``;
        the two differ only for points exactly on the circle).
    min_points : int
        Fewest points in a patch (9: an obliquely scanned patch at 1 mm spacing).
    max_mse_m2 : float
        Largest mean squared point-plane distance, m^2 (the report's eigenvalue
        threshold 0.2, in mm^2).
    max_point_dist_m : float
        Largest distance of any single patch point from the plane, metres
        (rejects spikes, report Figure 4.4).
    min_spread_m : float
        Smallest standard deviation along the patch's second principal axis,
        metres. Not in the report (its 1 mm grid scans never give collinear
        patches): coincident or collinear points fit every plane through them,
        so their normal is undefined and they are rejected. 0.5 mm is half the
        scan spacing; a full 2.5 mm disc at 1 mm spacing has about 1.2 mm and a
        half disc at an edge about 0.65 mm. ``0.0`` keeps only the test that
        the spread is non-zero.
    """

    radius_m: float = 2.5e-3
    min_points: int = 9
    max_mse_m2: float = 0.2e-6
    max_point_dist_m: float = 1e-3
    min_spread_m: float = 0.5e-3

    def __post_init__(self):
        for name in ("radius_m", "max_mse_m2", "max_point_dist_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"PatchParams.{name}: expected a finite value > 0, got {value!r}")
        if not (math.isfinite(self.min_spread_m) and self.min_spread_m >= 0):
            raise ValueError(f"PatchParams.min_spread_m: expected a finite value >= 0, "
                             f"got {self.min_spread_m!r}")
        if int(self.min_points) != self.min_points or self.min_points < 3:
            raise ValueError(f"PatchParams.min_points: expected an integer >= 3 (a plane needs "
                             f"three points), got {self.min_points!r}")


@dataclass(frozen=True)
class GraspParams:
    """Gripper and friction model.

    Attributes
    ----------
    mu : float
        Friction coefficient between finger and object. The report only calls it
        "fairly high"; 0.5 (rubber-padded fingers on wood or stone) gives a
        friction cone half-angle ``atan(0.5) = 26.6 deg``.
    min_width_m, max_width_m : float
        Allowed grasp axis length, metres. The report's gripper is unnamed;
        0-140 mm is a common parallel gripper's stroke (e.g. Robotiq 2F-140).
    batch_size : int
        Pair tests per vectorised block (bounds memory: ~10 float64 temporaries each).
    max_grasps : int or None
        Keep only this many best grasps in the ranked arrays (``None``: all).
        The counts ``force_closure`` and ``n_good`` always cover every grasp.
        Consumers publish the top ten; ranking and storing every one of the
        ~10^6 force-closure pairs of a large box would cost more than finding them.
    """

    mu: float = 0.5
    min_width_m: float = 0.0
    max_width_m: float = 0.140
    batch_size: int = 1 << 18
    max_grasps: int | None = 1000

    def __post_init__(self):
        if not (math.isfinite(self.mu) and self.mu > 0):
            raise ValueError(f"GraspParams.mu: expected a finite value > 0, got {self.mu!r}")
        if not (0 <= self.min_width_m < self.max_width_m and math.isfinite(self.max_width_m)):
            raise ValueError(f"GraspParams: expected 0 <= min_width_m < max_width_m < inf, got "
                             f"{self.min_width_m!r} and {self.max_width_m!r}")
        if self.batch_size < 1:
            raise ValueError(f"GraspParams.batch_size: expected >= 1, got {self.batch_size!r}")
        if self.max_grasps is not None and self.max_grasps < 0:
            raise ValueError(f"GraspParams.max_grasps: expected None or >= 0, "
                             f"got {self.max_grasps!r}")

    @property
    def alpha(self) -> float:
        """Friction cone half-angle ``atan(mu)``, radians."""
        return math.atan(self.mu)


@dataclass(frozen=True)
class VoteParams:
    vote_margin: float = 0.05
    near_angle_deg: float = 45.0
    near_tolerance_deg: float = 0.5
    count_rejected: bool = True
    no_vote: str = "farthest"


@dataclass(frozen=True)
class LoopParams:
    """Loop conditions; the report's values are the defaults, except the stop criterion.

    The default criterion is ``"executable"`` (issue 10: by the report's Q alone the final
    grasp puts a pad through the table in 50-100 % of runs; docs/physics.md); ``"report"``
    reproduces the report's loop.

    Attributes
    ----------
    criterion : str
        What ends a search (:data:`CRITERIA`): ``"report"``, a force-closure grasp whose
        report quality Q reaches the threshold; ``"executable"``, a grasp the gripper can
        execute (collision-free approach, open and closed pose: services/grasp/executable.py)
        whose ``q_gravity`` reaches the threshold. The grasps are ranked by the same measure.
    quality_threshold : float or None
        The one threshold that ends a search, on the criterion's measure; ``None``: the
        criterion's calibrated default (:data:`CRITERIA`).
    weight_safety : float
        The executable criterion's weight rule: a grasp also needs ``q_gravity_design`` (its
        ``q_gravity`` at ``ExecutableParams.design_mu``) of at least ``weight_safety`` times
        the object's estimated weight per pad force, ``W_est / G`` (``GraspSet.mass_kg``,
        the volume estimate times ``ExecutableParams.density_kg_m3``, over
        ``GripperParams.grip_force_n``): the grasp must hold the weight the robot expects
        with this margin. 3: calibrated on the physics outcomes of the shared objects at four
        densities each (``scripts/weight_calibration.py``, docs/physics.md): of the 452 of
        1068 (grasp, density) samples the rule accepts, 99.6 % held at mu 0.5 and 95.1 % at
        mu 0.3 (the smallest factor with >= 95 % at both, 2.95, rounded up). 0 turns the rule
        off (the threshold alone, as before). The report criterion ignores it.
    """

    criterion: str = "executable"
    quality_threshold: float | None = None
    weight_safety: float = 3.0
    max_views: int = 12
    earlier_grasps: str = "rescore"
    #: Elevation of the initial views, degrees (the report's 8 start at 45 deg).
    initial_elevation_deg: float = 45.0
    vote: VoteParams = field(default_factory=VoteParams)
    predict_overlap: bool = True
    min_predicted_overlap: int = 30
    facing_cos: float = 0.2588  # cos 75 deg: the sensor's default grazing limit

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ValueError(f"LoopParams.criterion: expected one of {sorted(CRITERIA)}, got "
                             f"{self.criterion!r}")
        if self.quality_threshold is not None and not math.isfinite(self.quality_threshold):
            raise ValueError(f"LoopParams.quality_threshold: expected None or a finite number, "
                             f"got {self.quality_threshold!r}")
        if not (isinstance(self.weight_safety, (int, float)) and math.isfinite(self.weight_safety)
                and self.weight_safety >= 0):
            raise ValueError(f"LoopParams.weight_safety: expected a finite factor >= 0, got "
                             f"{self.weight_safety!r}")

    @property
    def measure(self) -> str:
        """The ``Grasp`` field the criterion ranks and judges by."""
        return CRITERIA[self.criterion][0]

    @property
    def threshold(self) -> float:
        """The threshold in force (``quality_threshold``, else the criterion's default)."""
        return (CRITERIA[self.criterion][1] if self.quality_threshold is None
                else float(self.quality_threshold))

    @property
    def weight_rule(self) -> bool:
        """Whether the weight rule applies (the executable criterion, ``weight_safety > 0``)."""
        return self.criterion == "executable" and self.weight_safety > 0


# -- the gripper and the executable-grasp search (services/grasp/gripper.py, executable.py,
# visibility.py; docs/grasping.md section 4) ---------------------------------------------
@dataclass(frozen=True)
class GripperParams:
    """A parallel-jaw gripper (two pads on two straight fingers, one palm), metres.

    Attributes
    ----------
    name : str
        Preset name (informative).
    max_opening_m, min_opening_m : float
        Largest and smallest distance between the two pad faces.
    pad_thickness_m, pad_width_m, pad_length_m : float
        Pad box: thickness along the closing axis ``x``, width along ``y``, length along the
        approach ``z``.
    finger_thickness_m, finger_width_m, finger_length_m : float
        Finger box behind each pad (``x``, ``y``) and its length from the palm face to the
        fingertip (``z``; it includes the pad's length).
    palm_x_m, palm_y_m, palm_z_m : float
        Palm box: along the closing axis, across it, and along the approach (its depth
        behind the fingers).
    open_margin_m : float
        Pre-grasp opening beyond the grasp width, per side: the gripper opens to
        ``min(width + 2 * open_margin_m, max_opening_m)`` before it approaches.
    clearance_margin_m : float
        Smallest allowed gap between any box (on the whole motion) and the table, the
        cloud or unknown space; also the smallest pre-grasp gap per side.
    grip_force_n : float
        Squeeze of each pad, newtons (``G`` of ``q_gravity = W_max / G``): what the
        executable criterion's weight rule (``LoopParams.weight_safety``) divides the
        estimated weight by, and what the physics check's pads squeeze with
        (``PadGripper.from_gripper``). 15 N: the issue-10 physics check's force, the low end
        of a 2F-140's 10-125 N (a gentle grip; a stronger one holds proportionally more).
    """

    name: str = "robotiq_2f_140"
    max_opening_m: float = 0.140
    min_opening_m: float = 0.0
    pad_thickness_m: float = 0.0075
    pad_width_m: float = 0.027
    pad_length_m: float = 0.065
    finger_thickness_m: float = 0.010
    finger_width_m: float = 0.027
    finger_length_m: float = 0.135
    palm_x_m: float = 0.150
    palm_y_m: float = 0.076
    palm_z_m: float = 0.075
    open_margin_m: float = 0.010
    clearance_margin_m: float = 0.002
    grip_force_n: float = 15.0

    def __post_init__(self):
        for f in fields(self):
            if f.name == "name":
                continue
            value = getattr(self, f.name)
            unit = "force >= 0 in newtons" if f.name.endswith("_n") else "length >= 0 in metres"
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"GripperParams.{f.name}: expected a finite {unit}, got "
                                 f"{value!r}")
        positive = ("max_opening_m", "pad_thickness_m", "pad_width_m", "pad_length_m",
                    "finger_width_m", "palm_x_m", "palm_y_m", "palm_z_m", "grip_force_n")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"GripperParams.{name}: expected a value > 0, got "
                                 f"{getattr(self, name)!r}")
        if self.min_opening_m >= self.max_opening_m:
            raise ValueError(f"GripperParams: expected min_opening_m < max_opening_m, got "
                             f"{self.min_opening_m!r} and {self.max_opening_m!r}")
        if self.finger_length_m < self.pad_length_m:
            raise ValueError(f"GripperParams.finger_length_m: expected at least the pad length "
                             f"{self.pad_length_m!r}, got {self.finger_length_m!r}")

    def opening(self, width):
        """Pre-grasp opening for grasp width(s) ``width`` (metres), capped at the stroke."""
        import numpy as np  # lazily: the tree itself stays numpy-free (params_cli)

        return np.minimum(np.asarray(width, dtype=np.float64) + 2.0 * self.open_margin_m,
                          self.max_opening_m)

    def fits(self, width):
        """Bool: the width is within the stroke with ``clearance_margin_m`` per side when open."""
        import numpy as np

        w = np.asarray(width, dtype=np.float64)
        return ((w >= self.min_opening_m)
                & (0.5 * (self.opening(w) - w) >= self.clearance_margin_m - 1e-12))


#: Robotiq 2F-140-like defaults (sources in docs/grasping.md, section 4.1).
ROBOTIQ_2F_140 = GripperParams()
#: The issue-10 physics check's pads (8 mm thick, 10 mm wide, 20 mm long) on the same fingers.
STUDY_PADS = replace(ROBOTIQ_2F_140, name="study_pads", pad_thickness_m=0.008,
                     pad_width_m=0.010, pad_length_m=0.020, finger_width_m=0.010)
#: Presets by name: the one switch between grippers.
GRIPPERS = {g.name: g for g in (ROBOTIQ_2F_140, STUDY_PADS)}


def gripper_preset(name: str) -> GripperParams:
    """The preset called ``name`` (see :data:`GRIPPERS`)."""
    try:
        return GRIPPERS[name]
    except KeyError:
        raise ValueError(f"gripper: expected one of {sorted(GRIPPERS)}, got {name!r}") from None


@dataclass(frozen=True)
class VisibilityParams:
    """Free-space test settings (metres).

    Attributes
    ----------
    ray_radius_m : float
        A fused point within this distance of a ray blocks it. The scans sample a 1 mm grid,
        so a ray passes within 0.71 mm of a sample of any surface its view returned.
    cell_m : float
        Depth-map cell size.
    depth_tol_m : float
        A blocker must be this much closer to the sensor than the queried point.
    voxel_m : float
        Voxel size of :func:`unknown_space`.
    max_shadow_m : float
        The grid reaches at most this far beyond the cloud's bounding box in x and y (it
        reaches as far as the shadow of the most vertical view, capped here).
    table_z : float
        Table height (world z).
    max_voxels : int
        Grid size limit; a larger grid is coarsened (``voxel_m`` grows) to fit.
    below_table_tolerance_rad : float
        A view whose registered direction points at most this far below the table plane
        still carves free space (a horizon view registered a fraction of a degree low is
        still a horizon view). Default 2 degrees (docs/grasping.md, "Views at the horizon");
        0: only views with ``d_z >= 0`` carve.
    """

    ray_radius_m: float = 1.0e-3
    cell_m: float = 0.5e-3
    depth_tol_m: float = 0.2e-3
    voxel_m: float = 3.0e-3
    max_shadow_m: float = 0.15
    table_z: float = 0.0
    max_voxels: int = 1_500_000
    below_table_tolerance_rad: float = math.radians(2.0)

    def __post_init__(self):
        for name in ("ray_radius_m", "cell_m", "voxel_m", "max_shadow_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VisibilityParams.{name}: expected a length > 0 in metres, "
                                 f"got {value!r}")
        if not (math.isfinite(self.depth_tol_m) and self.depth_tol_m >= 0):
            raise ValueError(f"VisibilityParams.depth_tol_m: expected >= 0, got "
                             f"{self.depth_tol_m!r}")
        if self.max_voxels < 1:
            raise ValueError(f"VisibilityParams.max_voxels: expected >= 1, got "
                             f"{self.max_voxels!r}")
        t = self.below_table_tolerance_rad
        if not (isinstance(t, (int, float)) and math.isfinite(t) and 0 <= t < math.pi / 2):
            raise ValueError(f"VisibilityParams.below_table_tolerance_rad: expected an angle "
                             f"in [0, pi/2) radians, got {t!r}")


@dataclass(frozen=True)
class ExecutableParams:
    """Search and clearance settings (metres, radians).

    Attributes
    ----------
    n_approaches : int
        Approach directions about the closing axis, ``2 pi k / n`` from the one closest to
        straight down.
    n_offsets : int
        Contact positions along the pad (pad centre ``z``), evenly from
        ``-(L/2 - contact_radius_m)`` (contact near the fingertip) to ``+(L/2 - r)`` (deep).
    contact_radius_m : float
        Radius of the contact patch that must stay on the pad (the patch radius, 2.5 mm).
    contact_tol_m : float
        Points within this distance outside a contact plane belong to the surface the pad
        rests on (patches are flat to 1 mm); must be below ``pad_thickness_m - margin``.
    approach_m : float or None
        Length of the straight approach; ``None`` = the finger length.
    table_z : float
        Table height, world z.
    check_unknown : bool
        Reject grasps whose motion passes through space no view saw (on by default).
    visibility : VisibilityParams
        Free-space test and voxel size.
    clearance_cap_m : float
        Clearances are measured up to this value (larger ones are reported as the cap).
    max_executable : int or None
        Stop once this many executable grasps are found; ``None``: no limit.
    max_examined : int or None
        Examine at most this many candidates (best first); ``None``: every one. Bounds the
        cost on clouds where few or none are executable (docs/grasping.md, timings).
    batch_pairs : int
        Pairs per vectorised block.
    palm_voxel_m : float
        The palm is tested against voxel centroids of the cloud at this size, each inflated
        by its voxel's radius (exact for pads and fingers, which see every point).
    rank_by : str
        Order of the result: ``"q_gravity"`` (:func:`services.grasp.wrench.gravity_resistance`
        with the pads' measured support; chosen by the physics study, docs/grasping.md) or
        ``"quality"`` (the report's Q). Candidates are examined in the same order
        (``q_gravity`` with the patch's disc lever, before the pose and support are known).
    com_estimate : str
        The centre of mass ``q_gravity`` is computed about (:mod:`services.grasp.com`):
        ``"volume"`` (the voxels of the cloud's hull down to the table that no view saw free;
        chosen by ``scripts/com_estimates.py``, docs/physics.md), ``"hull"`` (that hull's
        volume centroid) or ``"surface"`` (the cloud's mean, the report's centroid, which
        ``Qd`` keeps whatever this says).
    design_mu : float
        The friction coefficient ``q_gravity_design`` (the weight rule's
        :func:`~services.grasp.wrench.gravity_resistance`) is computed at. 0.5, the search's
        ``GraspParams.mu``, by measurement (``scripts/weight_calibration.py``, docs/physics.md):
        against the physics at mu 0.3 the margin ``q_gravity / (W_est / G)`` at 0.5 ranks
        held above dropped better than the same at 0.3 (AUC 0.861 against 0.814) and, at equal
        held fractions, accepts more grasps (455 of 1068 against 403) and costs no views on
        the stone (0.3: 3.12 -> 3.38); ``weight_safety`` carries the margin for a lower
        friction instead (3 at 0.5 ~ 1.8 at 0.3).
    rest_depth_m : float
        Opt-in (0: off, the default). A pad rests on the outermost surface in front of it:
        a pair whose best pose fails the ``cloud`` or ``pad_overlap`` check is tried again
        with each contact moved out along the closing axis to the outermost cloud point at
        most this far outside its contact plane and within half a pad length of the
        contact line (a can's rim around its recessed end, a lid's lip, scan noise on a
        flat face), so that the pads close on what they would touch first. The grasp then
        carries those contacts (``Grasp.p1``, ``p2``, ``width``); points farther out stay
        obstacles. The setting measured is 0.010, the pads' pre-grasp margin per side
        (``GripperParams.open_margin_m``: the depth within which an opening pad can meet
        surface at all; not tuned). Session 13 (docs/results_suite_notes.md): `antipodal`
        over five scanner seeds 150.6 -> 125.5 summed mean views on the held-out objects
        (the cans 2.6-2.9 -> 2.0-2.3) and 159.3 -> 153.8 on the tuning ones, no cell worse;
        but a grasp across the potted meat can's lid and base rims swings loose in physics
        in 1 of 8 runs of `antipodal` and of the seed vote (2 of the 160 returned grasps
        checked at mu 0.5; none of the grasps returned without it), and what predicts it was
        not found, so it is off.
    density_kg_m3 : float
        The density the robot assumes to turn the volume estimate (:mod:`services.grasp.com`)
        into a weight (the robot cannot measure it from range scans). 1000 kg/m^3: water, a
        full can or bottle, the physics check's density; most household objects lie between
        wood (~700) and filled plastic (~1200). An object denser than this is underestimated
        by the ratio (docs/physics.md).
    """

    n_approaches: int = 12
    n_offsets: int = 5
    contact_radius_m: float = 2.5e-3
    contact_tol_m: float = 3.0e-3
    approach_m: float | None = None
    table_z: float = 0.0
    check_unknown: bool = True
    visibility: VisibilityParams = field(default_factory=VisibilityParams)
    clearance_cap_m: float = 0.005
    max_executable: int | None = 10
    max_examined: int | None = 256
    batch_pairs: int = 32
    palm_voxel_m: float = 5e-3
    rank_by: str = "q_gravity"
    com_estimate: str = "volume"
    design_mu: float = 0.5
    density_kg_m3: float = 1000.0
    rest_depth_m: float = 0.0

    def __post_init__(self):
        if self.n_approaches < 1 or self.n_offsets < 1:
            raise ValueError(f"ExecutableParams: expected n_approaches, n_offsets >= 1, got "
                             f"{self.n_approaches!r}, {self.n_offsets!r}")
        for name in ("contact_radius_m", "contact_tol_m", "clearance_cap_m", "palm_voxel_m",
                     "rest_depth_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"ExecutableParams.{name}: expected a length >= 0, got "
                                 f"{value!r}")
        if self.approach_m is not None and not (math.isfinite(self.approach_m)
                                                and self.approach_m >= 0):
            raise ValueError(f"ExecutableParams.approach_m: expected None or >= 0, got "
                             f"{self.approach_m!r}")
        if self.max_examined is not None and self.max_examined < 1:
            raise ValueError(f"ExecutableParams.max_examined: expected None or >= 1, got "
                             f"{self.max_examined!r}")
        if self.max_executable is not None and self.max_executable < 1:
            raise ValueError(f"ExecutableParams.max_executable: expected None or >= 1, got "
                             f"{self.max_executable!r}")
        if self.batch_pairs < 1:
            raise ValueError(f"ExecutableParams.batch_pairs: expected >= 1, got "
                             f"{self.batch_pairs!r}")
        if self.rank_by not in ("quality", "q_gravity"):
            raise ValueError(f"ExecutableParams.rank_by: expected 'quality' or 'q_gravity', "
                             f"got {self.rank_by!r}")
        if self.com_estimate not in ("surface", "hull", "volume"):
            raise ValueError(f"ExecutableParams.com_estimate: expected 'surface', 'hull' or "
                             f"'volume', got {self.com_estimate!r}")
        for name in ("design_mu", "density_kg_m3"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ExecutableParams.{name}: expected a finite value > 0, got "
                                 f"{value!r}")

    def angles(self):
        """``(k,)`` approach angles, radians."""
        import numpy as np

        return 2.0 * np.pi * np.arange(self.n_approaches) / self.n_approaches

    def offsets(self, gripper: GripperParams):
        """``(c,)`` contact positions along the pad (pad centre z), metres."""
        import numpy as np

        half = max(0.5 * gripper.pad_length_m - self.contact_radius_m, 0.0)
        return np.linspace(-half, half, self.n_offsets) if self.n_offsets > 1 else np.zeros(1)


@dataclass(frozen=True)
class PerceptionParams:
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    patches: PatchParams = field(default_factory=PatchParams)
    grasps: GraspParams = field(default_factory=GraspParams)
    top_k: int = 10
    #: The gripper that executes the grasps, and the search for its poses (section 4 of
    #: docs/grasping.md); the grasp stage runs the search when ``executable_search`` is on
    #: (then every published grasp is executable, ranked by ``executable.rank_by``). On by
    #: default: the default stop criterion (``LoopParams.criterion``) needs it. In-process
    #: commands run it when their criterion needs it (``perception_params_from_args``).
    gripper: GripperParams = field(default_factory=GripperParams)
    executable: ExecutableParams = field(default_factory=ExecutableParams)
    executable_search: bool = True


# -- the physics check (services/physics/, docs/physics.md) ----------------------------------
@dataclass(frozen=True)
class DecompositionParams:
    """CoACD parameters (see ``coacd.run_coacd``).

    Attributes
    ----------
    threshold : float
        Concavity threshold, fraction of the mesh's size; lower = more, tighter parts.
        0.05 is CoACD's default.
    preprocess_resolution : int
        Voxel resolution of CoACD's manifold pre-processing.
    mcts_iterations : int
        Tree-search iterations per cut.
    seed : int
        CoACD's random seed (its result is deterministic for a fixed seed).
    """

    threshold: float = 0.05
    preprocess_resolution: int = 50
    mcts_iterations: int = 150
    seed: int = 0

    def __post_init__(self):
        if not (0.0 < self.threshold <= 1.0):
            raise ValueError(f"DecompositionParams.threshold: expected a value in (0, 1], "
                             f"got {self.threshold!r}")


@dataclass(frozen=True)
class PhysicsParams:
    """Engine settings and the lift-and-hold sequence (all fixed: the check is deterministic).

    Attributes
    ----------
    mu : float
        Sliding friction coefficient of every contact (pads, object, table).
    torsion_radius_m : float
        Torsional friction ``mu * torsion_radius_m`` (metres: torque per newton of normal
        force), the soft-finger patch; 5 mm ~ (2/3) x the radius of a 7.5 mm contact disc.
    condim : int
        MuJoCo contact dimensionality: 3 (no torsional friction), 4 (torsional), 6 (+ rolling).
    timestep_s : float
        Integration step (1 ms: 1000 Hz).
    density_kg_m3 : float
        Uniform density of the object (1000: a full food can; wood is ~700).
    approach_m, settle_s, approach_s, close_s, lift_m, lift_s, hold_s : float
        The sequence; see the module docstring.
    success_lift_m : float
        Held iff the centre of mass rose by more than this (and both pads touch).
    contact_timeconst_s : float
        MuJoCo ``solref`` time constant of every contact (stiff: 4 ms; >= 2 timesteps).
    servo_kp, servo_kv : float
        Hand position servos (N/m, N s/m) on a 1 kg hand.
    finger_damping : float
        Damping of the finger joints, N s/m (closing speed ~ force / damping).
    decomposition : DecompositionParams
    """

    mu: float = 0.5
    torsion_radius_m: float = 0.005
    condim: int = 4
    timestep_s: float = 0.001
    density_kg_m3: float = 1000.0
    approach_m: float = 0.020
    settle_s: float = 0.1
    approach_s: float = 0.2
    close_s: float = 0.3
    lift_m: float = 0.100
    lift_s: float = 1.0
    hold_s: float = 1.0
    success_lift_m: float = 0.080
    contact_timeconst_s: float = 0.004
    servo_kp: float = 1.0e4
    servo_kv: float = 200.0
    finger_damping: float = 50.0
    decomposition: DecompositionParams = field(default_factory=DecompositionParams)

    def __post_init__(self):
        if not (math.isfinite(self.mu) and self.mu > 0):
            raise ValueError(f"PhysicsParams.mu: expected a finite value > 0, got {self.mu!r}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"PhysicsParams.condim: expected 1, 3, 4 or 6, got {self.condim!r}")
        if not (0 < self.timestep_s <= 0.005):
            raise ValueError(f"PhysicsParams.timestep_s: expected (0, 0.005] s, "
                             f"got {self.timestep_s!r}")
        if not (self.density_kg_m3 > 0):
            raise ValueError(f"PhysicsParams.density_kg_m3: expected > 0, "
                             f"got {self.density_kg_m3!r}")


@dataclass(frozen=True)
class ScannerParams:
    """The object in front of the scanner, its views and the robot's pose error.

    Attributes
    ----------
    object : str
        Built-in name (``block``, ``stone``), mesh file or scan-set directory.
    scale : float
        Scale factor for a file's coordinates (to metres).
    up : str
        File axis that is up (``"z"``; ``"y"`` for the Stanford bunny).
    rest : str
        Mesh files: ``"stable"`` (most stable hull face down) or ``"keep"``.
    sphere : str
        View sphere for meshes: ``report17``, ``grid5``, ``geodesic2``.
    min_elevation_deg, max_elevation_deg : float or None
        Reachable elevations, degrees (``None``: the whole sphere).
    pose_sigma_m : float
        Robot translation error sigma per axis, metres.
    pose_sigma_deg : float
        Robot rotation error sigma per axis, degrees.
    seed : int
        Base seed of the sensor noise and the pose errors.
    sensor : SensorModel
    """

    object: str = "block"
    scale: float = 1.0
    up: str = "z"
    rest: str = "stable"
    sphere: str = "report17"
    min_elevation_deg: float | None = None
    max_elevation_deg: float | None = None
    pose_sigma_m: float = 2e-3
    pose_sigma_deg: float = 1.0
    seed: int = 0
    sensor: SensorModel = field(default_factory=SensorModel)


@dataclass(frozen=True)
class NbvParams:
    """The whole tree: scanner, perception and loop."""

    scanner: ScannerParams = field(default_factory=ScannerParams)
    perception: PerceptionParams = field(default_factory=PerceptionParams)
    loop: LoopParams = field(default_factory=LoopParams)
