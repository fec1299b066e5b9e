"""Command-line flags built from the parameter tree (:mod:`common.params`).

Every flag's default is read from the dataclass it sets, converted to the unit its name says
(``--spacing-mm`` shows ``SensorModel.spacing_m`` in millimetres), so no default is written
twice. ``*_from_args`` turn parsed flags back into the tree; a flag a command did not add
keeps the tree's default. Only argparse here: no heavy imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

from common.params import (
    CRITERIA,
    EARLIER_GRASPS,
    GRIPPERS,
    REGISTRATION_RULES,
    SENSOR_KINDS,
    DepthCamera,
    GraspParams,
    LoopParams,
    PerceptionParams,
    ScannerParams,
    SensorModel,
    VoteParams,
    registration_rule_name,
)

__all__ = ["add_scanner_args", "scanner_params_from_args", "add_loop_args",
           "loop_params_from_args", "add_registration_args", "add_perception_args",
           "perception_params_from_args"]

_S, _M, _L, _G, _V = ScannerParams(), SensorModel(), LoopParams(), GraspParams(), VoteParams()
_C = DepthCamera()


def _get(args: argparse.Namespace, name: str, default):
    value = getattr(args, name, None)
    return default if value is None else value


def add_scanner_args(parser: argparse.ArgumentParser, sensor_flags: bool = True,
                     object_required: bool = True) -> None:
    """``--object`` and its placement flags, the view sphere, and (with ``sensor_flags``)
    the sensor, pose-error and seed flags."""
    g = parser.add_argument_group("object")
    g.add_argument("--object", required=object_required, default=None, metavar="SRC",
                   help="built-in name (block, stone), mesh file, or scan-set directory"
                        + ("" if object_required else f" ({_S.object})"))
    g.add_argument("--scale", type=float, default=_S.scale,
                   help=f"scale factor for the file ({_S.scale})")
    g.add_argument("--up", choices=("z", "y", "x"), default=_S.up,
                   help=f"file axis that is up; 'y' for the Stanford bunny ({_S.up})")
    g.add_argument("--rest", choices=("stable", "keep"), default=_S.rest,
                   help=f"mesh files: most stable hull face down, or keep orientation "
                        f"({_S.rest})")
    g.add_argument("--sphere", default=_S.sphere,
                   help=f"view sphere for meshes: report17, grid5, geodesic2 ({_S.sphere})")
    g.add_argument("--min-elevation", type=float, default=_S.min_elevation_deg, metavar="DEG",
                   help="lowest reachable elevation, degrees")
    g.add_argument("--max-elevation", type=float, default=_S.max_elevation_deg, metavar="DEG",
                   help="highest reachable elevation, degrees")
    if not sensor_flags:
        return
    s = parser.add_argument_group("sensor and robot")
    s.add_argument("--seed", type=int, default=_S.seed, help=f"base seed ({_S.seed})")
    s.add_argument("--sensor", choices=SENSOR_KINDS, default=_M.kind,
                   help=f"range-sensor model: the orthographic laser (its --spacing-mm, "
                        f"--noise-um, --grazing-deg) or a perspective {_C.width_px}x"
                        f"{_C.height_px} depth camera at {_C.standoff_m:g} m (common.params."
                        f"DepthCamera; --depth-subpixel) ({_M.kind})")
    s.add_argument("--depth-subpixel", type=float, default=_C.subpixel,
                   help=f"depth camera: disparity RMS error, pixels; noise sigma = z^2 * "
                        f"subpixel / (fx * baseline) ({_C.subpixel:g})")
    s.add_argument("--spacing-mm", type=float, default=_M.spacing_m * 1e3,
                   help=f"sample spacing, mm ({_M.spacing_m * 1e3:g})")
    s.add_argument("--noise-um", type=float, default=_M.noise_sigma_m * 1e6,
                   help=f"depth noise sigma, um ({_M.noise_sigma_m * 1e6:g})")
    s.add_argument("--grazing-deg", type=float, default=_M.grazing_limit_deg,
                   help=f"no return beyond this angle between normal and ray, degrees "
                        f"({_M.grazing_limit_deg:g})")
    s.add_argument("--dropout-patches", type=int, default=_M.dropout_patches,
                   help=f"dark discs per view ({_M.dropout_patches})")
    s.add_argument("--dropout-radius-mm", type=float, default=_M.dropout_radius_m * 1e3,
                   help=f"radius of a dark disc, mm ({_M.dropout_radius_m * 1e3:g})")
    s.add_argument("--pose-error-mm", type=float, default=_S.pose_sigma_m * 1e3,
                   help=f"robot translation error sigma per axis, mm ({_S.pose_sigma_m * 1e3:g})")
    s.add_argument("--pose-error-deg", type=float, default=_S.pose_sigma_deg,
                   help=f"robot rotation error sigma per axis, degrees ({_S.pose_sigma_deg:g})")


def scanner_params_from_args(args: argparse.Namespace) -> ScannerParams:
    """:class:`ScannerParams` from the flags of :func:`add_scanner_args`."""
    sensor = SensorModel(
        spacing_m=_get(args, "spacing_mm", _M.spacing_m * 1e3) * 1e-3,
        noise_sigma_m=_get(args, "noise_um", _M.noise_sigma_m * 1e6) * 1e-6,
        grazing_limit_deg=_get(args, "grazing_deg", _M.grazing_limit_deg),
        dropout_patches=_get(args, "dropout_patches", _M.dropout_patches),
        dropout_radius_m=_get(args, "dropout_radius_mm", _M.dropout_radius_m * 1e3) * 1e-3,
        kind=_get(args, "sensor", _M.kind),
        camera=dataclasses.replace(_C, subpixel=_get(args, "depth_subpixel", _C.subpixel)))
    return ScannerParams(
        object=_get(args, "object", _S.object), scale=_get(args, "scale", _S.scale),
        up=_get(args, "up", _S.up), rest=_get(args, "rest", _S.rest),
        sphere=_get(args, "sphere", _S.sphere),
        min_elevation_deg=getattr(args, "min_elevation", None),
        max_elevation_deg=getattr(args, "max_elevation", None),
        pose_sigma_m=_get(args, "pose_error_mm", _S.pose_sigma_m * 1e3) * 1e-3,
        pose_sigma_deg=_get(args, "pose_error_deg", _S.pose_sigma_deg),
        seed=_get(args, "seed", _S.seed), sensor=sensor)


def add_loop_args(parser: argparse.ArgumentParser, group: str = "loop conditions") -> None:
    """Loop conditions and the friction coefficient (the report's values are the defaults)."""
    g = parser.add_argument_group(group)
    defaults = ", ".join(f"{c}: {m} >= {t:g}" for c, (m, t) in CRITERIA.items())
    g.add_argument("--criterion", choices=sorted(CRITERIA), default=_L.criterion,
                   help=f"what ends the search: 'report' (a force-closure grasp of quality Q) "
                        f"or 'executable' (a grasp the gripper can execute, by q_gravity; "
                        f"runs the executable-grasp search) ({_L.criterion})")
    g.add_argument("--threshold", type=float, default=None,
                   help=f"the criterion's measure that ends the search ({defaults})")
    g.add_argument("--weight-safety", type=float, default=_L.weight_safety, metavar="S",
                   help=f"executable criterion: the grasp must also hold S x the object's "
                        f"estimated weight at the design friction (q_gravity_design >= S x "
                        f"W_est / G); 0: off ({_L.weight_safety:g})")
    g.add_argument("--mu", type=float, default=None,
                   help=f"friction coefficient (GraspParams.mu: {_G.mu:g})")
    g.add_argument("--max-views", type=int, default=_L.max_views,
                   help=f"scans allowed per run ({_L.max_views})")
    g.add_argument("--earlier-grasps", choices=EARLIER_GRASPS, default=_L.earlier_grasps,
                   help="how grasps of earlier views count (see services/planner/planner.py)")
    g.add_argument("--vote-margin", type=float, default=_V.vote_margin,
                   help="a patch votes only if its best dot product is below -margin "
                        "(report: 0)")


def loop_params_from_args(args: argparse.Namespace) -> LoopParams:
    """:class:`LoopParams` from the flags of :func:`add_loop_args`."""
    return dataclasses.replace(
        _L, criterion=_get(args, "criterion", _L.criterion),
        quality_threshold=_get(args, "threshold", _L.quality_threshold),
        weight_safety=_get(args, "weight_safety", _L.weight_safety),
        max_views=_get(args, "max_views", _L.max_views),
        earlier_grasps=_get(args, "earlier_grasps", _L.earlier_grasps),
        vote=dataclasses.replace(_L.vote,
                                 vote_margin=_get(args, "vote_margin", _V.vote_margin)))


def add_registration_args(parser: argparse.ArgumentParser) -> None:
    """``--registration strict|lenient``: the acceptance rule of registration
    (:data:`common.params.REGISTRATION_RULES`, docs/registration.md);
    ``--multiview-min-views N``: the joint refinement of all views' poses once the model holds
    N views (``RegistrationParams.multiview_min_views``)."""
    g = parser.add_argument_group("registration")
    g.add_argument(
        "--registration", choices=("strict", "lenient"), default=registration_rule_name(),
        help="acceptance of a registration: 'strict' (degenerate scans solved again from "
             "perturbed starts, weak small overlaps rejected) or 'lenient' (the rule before "
             "session 10, which accepts some wrong registrations; legacy normals); default: "
             "the parameter tree's, %(default)s (NBV_DEFAULTS=session9: lenient)")
    g.add_argument(
        "--multiview-min-views", type=int, default=None, metavar="N",
        help="once the model holds N views, refine every view's pose together after each "
             "accepted scan and fuse the model again from them (a pose graph over the "
             "pairwise registrations; 0, the default: off; docs/registration.md, "
             "'Multi-view refinement')")


def add_horizon_arg(group) -> None:
    """``--horizon-tolerance-deg`` (read by :func:`perception_params_from_args`)."""
    group.add_argument("--horizon-tolerance-deg", type=float, default=None, metavar="DEG",
                       help="a view registered at most this far below the table plane still "
                            "carves free space for the executable search "
                            "(VisibilityParams.below_table_tolerance_rad; default 2; 0: off)")


def add_rest_arg(group) -> None:
    """``--rest-depth-mm`` (read by :func:`perception_params_from_args`)."""
    group.add_argument("--rest-depth-mm", type=float, default=None, metavar="MM",
                       help="opt-in: a pad that meets the cloud at most this far in front of "
                            "its contact closes on that surface instead of rejecting the pair "
                            "(ExecutableParams.rest_depth_m; default 0: off; measured at 10, "
                            "docs/grasping.md)")


def add_perception_args(parser: argparse.ArgumentParser, mu: bool = True) -> None:
    """The grasp stage's flags: ``--mu`` (unless given by :func:`add_loop_args`), ``--top-k``."""
    g = parser.add_argument_group("grasp")
    if mu:
        g.add_argument("--mu", type=float, default=None,
                       help=f"friction coefficient (GraspParams.mu: {_G.mu:g})")
        g.add_argument("--executable", action=argparse.BooleanOptionalAction, default=None,
                       help="run the executable-grasp search (the grasps the gripper can "
                            "execute; needed by runs with criterion 'executable'); default: "
                            "on where the command's --criterion needs it, and on for the "
                            "grasp service (PerceptionParams.executable_search)")
    top_k = PerceptionParams().top_k
    g.add_argument("--top-k", type=int, default=top_k,
                   help=f"grasps kept per GraspSet ({top_k})")
    default_gripper = PerceptionParams().gripper.name
    g.add_argument("--gripper", choices=sorted(GRIPPERS), default=None,
                   help=f"gripper preset (common.params.GRIPPERS; {default_gripper})")
    add_horizon_arg(g)
    add_rest_arg(g)
    g.add_argument("--grip-force", type=float, default=None, metavar="N",
                   help=f"squeeze of each pad, newtons: what the weight rule divides the "
                        f"estimated weight by and the physics check's pads squeeze with "
                        f"(GripperParams.grip_force_n: "
                        f"{PerceptionParams().gripper.grip_force_n:g})")


def perception_params_from_args(args: argparse.Namespace) -> PerceptionParams:
    """:class:`PerceptionParams` with ``--mu``, ``--top-k``, ``--gripper`` and
    ``--grip-force`` applied (defaults otherwise)."""
    base = PerceptionParams()
    top_k = _get(args, "top_k", base.top_k)
    if top_k < 1:
        raise ValueError(f"--top-k: expected at least 1, got {top_k}")
    mu = getattr(args, "mu", None)
    grasps = base.grasps if mu is None else dataclasses.replace(base.grasps, mu=mu)
    name = getattr(args, "gripper", None)
    gripper = base.gripper if name is None else GRIPPERS[name]
    force = getattr(args, "grip_force", None)
    if force is not None:
        gripper = dataclasses.replace(gripper, grip_force_n=float(force))
    # --executable / --no-executable decide when given; else a command with a --criterion
    # runs the search when its criterion needs it, and one without (the grasp service, which
    # serves runs of either criterion) follows the tree's default.
    search = getattr(args, "executable", None)
    if search is None:
        criterion = getattr(args, "criterion", None)
        search = base.executable_search if criterion is None else criterion == "executable"
    # the flag's default is the tree's rule by name; a tree matching neither rule is "custom"
    registration = REGISTRATION_RULES.get(getattr(args, "registration", None),
                                          base.registration)
    multiview = getattr(args, "multiview_min_views", None)
    if multiview is not None:
        try:  # RegistrationParams checks the range; the error names the flag too
            registration = dataclasses.replace(registration, multiview_min_views=multiview)
        except ValueError as exc:
            raise ValueError(f"--multiview-min-views: expected an int in [0, 1000] (0: off), "
                             f"got {multiview!r} ({exc})") from None
    executable = base.executable
    horizon = getattr(args, "horizon_tolerance_deg", None)
    if horizon is not None:
        try:  # VisibilityParams checks the range; the error names the flag too
            visibility = dataclasses.replace(executable.visibility,
                                             below_table_tolerance_rad=math.radians(horizon))
        except ValueError as exc:
            raise ValueError(f"--horizon-tolerance-deg: expected degrees in [0, 90), got "
                             f"{horizon!r} ({exc})") from None
        executable = dataclasses.replace(executable, visibility=visibility)
    rest = getattr(args, "rest_depth_mm", None)
    if rest is not None:
        try:  # ExecutableParams checks the value; the error names the flag too
            executable = dataclasses.replace(executable, rest_depth_m=1e-3 * float(rest))
        except ValueError as exc:
            raise ValueError(f"--rest-depth-mm: expected a depth >= 0 in millimetres, got "
                             f"{rest!r} ({exc})") from None
    return dataclasses.replace(base, grasps=grasps, top_k=top_k, gripper=gripper,
                               executable_search=bool(search),
                               registration=registration, executable=executable)
