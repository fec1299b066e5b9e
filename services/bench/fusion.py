"""Timing of registration and fusion at about 4k, 40k and 200k points.

``python -m services.bench.fusion`` prints the figures; ``nbv bench`` calls the functions.
Targets on a 2-core machine: registration under 15 ms at 4k points, under 150 ms at 40k.

Two kinds of input, both a model (the first scan) and a second scan 1 mm / 0.5 deg off:

``synthetic``
    a smooth bumpy 100 x 100 mm surface seen from above and from 20 deg off the vertical,
    sampled so that each scan has the requested number of points (any size).
``bunny``
    Stanford scans bun000 (model) and bun045, thinned to the requested size as the scanner
    resamples a real scan (``--bunny-thinning grid``, the default) or by open3d's voxel
    thinning (``voxel``, the figures before session 9); up to the 40k points of the raw scans
    (needs the real data, see :mod:`common.data`).

The ``time_*`` functions take prepared inputs, so a caller can time one stage at a time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from common.geometry import (
    direction_from_azel,
    invert_T,
    perturb_pose,
    sensor_pose_from_direction,
    transform_points,
)
from common.messages import Scan

__all__ = ["SIZES", "TARGETS_MS", "STEP_TARGETS_MS", "BUNNY_THINNING", "Case", "synthetic_case",
           "bunny_case", "make_case", "time_registration", "time_normals", "time_fusion",
           "time_registration_step", "time_open3d_baseline", "bench_step_vs_open3d",
           "bench_registration", "bench_fusion", "run", "main"]

SIZES = (4_000, 40_000, 200_000)
#: Registration targets, milliseconds, by scan size.
TARGETS_MS = {4_000: 15.0, 40_000: 150.0}
POSE_SIGMA_M, POSE_SIGMA_RAD = 1e-3, np.radians(0.5)
_BUNNY_SPACING_M = 0.52e-3  # median neighbour spacing of the raw scans (PROVENANCE.md)
#: How :func:`bunny_case` thins the real scans (the first is the default).
BUNNY_THINNING = ("grid", "voxel")


@dataclass(frozen=True)
class Case:
    """Prepared inputs: a fused model of one scan and a second scan to register onto it.

    Attributes
    ----------
    name : str
    state : services.fusion.fusion.FusionState
        The model (points, normals, view directions).
    scan : common.messages.Scan
        The second scan, points in its sensor frame, nominal and true poses.
    scan_points : (n, 3) float64
        The second scan placed in the world by its nominal pose, metres.
    scan_normals : (n, 3) float64
        Its normals, same frame.
    """

    name: str
    state: object
    scan: Scan
    scan_points: np.ndarray
    scan_normals: np.ndarray


def _height(x, y):
    return (4e-3 * np.sin(x / 11e-3) * np.cos(y / 7e-3)
            + 6e-3 * np.exp(-((x - 0.01) ** 2 + (y + 0.005) ** 2) / (2 * 0.012 ** 2)))


def _case(name, model_sensor, T_model, scan_sensor, T_true, spacing_m, seed) -> Case:
    from common.params import RegistrationParams
    from services.fusion.fusion import fuse_scan
    from services.fusion.registration import estimate_normals

    def scan_msg(points, T_nominal, T, view_id):
        return Scan(run_id="bench", object=name, view_id=view_id, azimuth_deg=0.0,
                    elevation_deg=0.0, points=points, T_world_sensor=T_nominal,
                    view_direction=T_nominal[:3, 2].copy(), spacing_m=spacing_m,
                    pose_sigma_m=POSE_SIGMA_M, pose_sigma_rad=POSE_SIGMA_RAD,
                    T_world_sensor_true=T)

    state, _ = fuse_scan(None, scan_msg(model_sensor, T_model, T_model, 0))
    T_nominal = perturb_pose(T_true, np.random.default_rng(seed), POSE_SIGMA_M, POSE_SIGMA_RAD)
    scan = scan_msg(scan_sensor, T_nominal, T_true, 1)
    points = transform_points(T_nominal, scan_sensor)
    normals = estimate_normals(points, RegistrationParams().normal_radius_factor * spacing_m,
                               towards=T_nominal[:3, 2])
    return Case(name, state, scan, points, normals)


def synthetic_case(n_points: int, seed: int = 0) -> Case:
    """Two scans of about ``n_points`` each of a bumpy 100 x 100 mm surface."""
    spacing = 0.1 / np.sqrt(n_points)
    u = (np.arange(int(np.sqrt(n_points))) - np.sqrt(n_points) / 2) * spacing
    X, Y = np.meshgrid(u, u)
    world = np.column_stack([X.ravel(), Y.ravel(), _height(X, Y).ravel()])
    T_model = sensor_pose_from_direction(direction_from_azel(0.0, 90.0, degrees=True))
    T_true = sensor_pose_from_direction(direction_from_azel(30.0, 70.0, degrees=True))
    # the second scan samples between the first one's points and sees 80 % of its area
    shifted = world + [0.2 * 0.1 + spacing / 2, spacing / 2, 0.0]
    shifted[:, 2] = _height(shifted[:, 0], shifted[:, 1])
    return _case(f"synthetic-{n_points}", transform_points(invert_T(T_model), world), T_model,
                 transform_points(invert_T(T_true), shifted), T_true, spacing, seed)


def bunny_case(n_points: int, seed: int = 0, thinning: str = "grid") -> Case:
    """bun000 as model and bun045 as scan, thinned to about ``n_points`` (<= 40k).

    ``thinning``: ``"grid"`` (the default since session 9) keeps, per cell of a coarser sensor
    grid, the real sample nearest to the cell centre, in the scan's raster order
    (:func:`services.scanner.sensor.grid_resample`, what the scanner does when it replays a
    real scan at a coarser spacing, so the loop sees clouds in this order); ``"voxel"`` (the
    figures measured before session 9) is open3d's voxel thinning, which averages each
    voxel's points and returns them in hash order, which makes neighbour searches slower
    than on a scanner's raster order (pessimistic figures). Within 10 % of the raw size
    both keep the raw scans.
    """
    import open3d as o3d

    from common.data import require_data
    from services.scanner.scansets import conf_poses
    from services.scanner.sensor import grid_resample

    if thinning not in BUNNY_THINNING:
        raise ValueError(f"bunny_case: expected thinning in {BUNNY_THINNING}, got {thinning!r}")
    root = require_data("stanford-bunny-scans")
    poses = conf_poses(root / "bun.conf")
    raw = [o3d.io.read_point_cloud(str(root / f"{name}.ply")) for name in ("bun000", "bun045")]
    clouds = [np.asarray(pcd.points) for pcd in raw]
    spacing = _BUNNY_SPACING_M

    def thin(i: int, size: float):
        if thinning == "voxel":
            return np.asarray(raw[i].voxel_down_sample(size).points)
        return clouds[i][grid_resample(clouds[i], size)]

    # Within 10 % of the raw size, keep the raw raster order.
    if n_points < 0.9 * len(clouds[1]):
        lo, hi = _BUNNY_SPACING_M, 20 * _BUNNY_SPACING_M
        for _ in range(12):  # bisect the thinning size on the scan's point count
            spacing = np.sqrt(lo * hi)
            lo, hi = (spacing, hi) if len(thin(1, spacing)) > n_points else (lo, spacing)
        clouds = [thin(0, spacing), thin(1, spacing)]
    return _case(f"bunny-{len(clouds[1])}", clouds[0], poses["bun000"], clouds[1],
                 poses["bun045"], spacing, seed)


def make_case(n_points: int, source: str = "synthetic", seed: int = 0,
              thinning: str = "grid") -> Case:
    """A :class:`Case` of about ``n_points`` from ``"synthetic"`` or ``"bunny"`` (thinned by
    ``thinning``, see :func:`bunny_case`)."""
    if source == "synthetic":
        return synthetic_case(n_points, seed)
    if source == "bunny":
        return bunny_case(n_points, seed, thinning)
    raise ValueError(f"bench source: expected 'synthetic' or 'bunny', got {source!r}")


def _timed(fn, repeats: int):
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return out, {"ms_median": float(np.median(times)), "ms_min": float(np.min(times))}


def time_registration(model_points, scan_points, model_normals=None, *, params=None,
                      pose_sigma_m=POSE_SIGMA_M, pose_sigma_rad=POSE_SIGMA_RAD,
                      spacing_m=1e-3, view_direction=None, scan_normals=None,
                      repeats: int = 5) -> dict:
    """Time :func:`~services.fusion.registration.register` on prepared arrays (milliseconds)."""
    from services.fusion.registration import register

    result, figures = _timed(lambda: register(
        scan_points, model_points, model_normals, params, pose_sigma_m, pose_sigma_rad,
        spacing_m, view_direction=view_direction, scan_normals=scan_normals), repeats)
    return {**figures, "n_points": len(scan_points), "n_model": len(model_points),
            "rule": result.rule, "correspondences": result.correspondences}


def time_normals(points, spacing_m: float, repeats: int = 5) -> dict:
    """Time normal estimation of one scan, as fusion does for each new scan (milliseconds)."""
    from common.params import RegistrationParams
    from services.fusion.registration import estimate_normals

    radius = RegistrationParams().normal_radius_factor * spacing_m
    _, figures = _timed(lambda: estimate_normals(points, radius), repeats)
    return {**figures, "n_points": len(points)}


def time_fusion(state, scan: Scan, params=None, repeats: int = 5) -> dict:
    """Time one :func:`~services.fusion.fusion.fuse_scan` (normals + registration + fusion)."""
    from services.fusion.fusion import fuse_scan

    (new_state, report), figures = _timed(lambda: fuse_scan(state, scan, params), repeats)
    return {**figures, "n_points": len(scan.points), "n_model": len(state),
            "n_fused": len(new_state), "rule": report.rule,
            "pose_error_mm": report.pose_error_mm}


def _case_registration(case: Case, repeats: int) -> dict:
    return time_registration(case.state.points, case.scan_points, case.state.normals,
                             spacing_m=case.scan.spacing_m,
                             view_direction=case.scan.view_direction,
                             scan_normals=case.scan_normals, repeats=repeats)


#: Issue 12's targets for the whole registration step (normals, ICP, checks), milliseconds.
STEP_TARGETS_MS = {15_000: 40.0, 40_000: 100.0}


def time_registration_step(case: Case, repeats: int = 5, normals_method: str | None = None
                           ) -> dict:
    """The whole registration step of one scan, as fusion runs it: the scan's normals, then
    :func:`~services.fusion.registration.register` with its checks (the default
    ``RegistrationParams``, the strict acceptance; ``normals_method`` None: the default
    normals), milliseconds."""
    from common.params import RegistrationParams
    from services.fusion.registration import estimate_normals, register

    p = RegistrationParams()
    if normals_method is not None:
        p = dataclasses.replace(p, normals_method=normals_method)
    normals_method = p.normals_method
    radius = p.normal_radius_factor * case.scan.spacing_m
    d = case.scan.view_direction

    def step():
        normals = estimate_normals(case.scan_points, radius, towards=d, method=normals_method)
        return register(case.scan_points, case.state.points, case.state.normals, p,
                        POSE_SIGMA_M, POSE_SIGMA_RAD, case.scan.spacing_m, view_direction=d,
                        scan_normals=normals)

    result, figures = _timed(step, repeats)
    err = _pose_error(result.T_correction, case)
    return {**figures, "rule": result.rule, "accepted": bool(result.accepted), **err}


def time_open3d_baseline(case: Case, repeats: int = 5) -> dict:
    """open3d point-to-plane ICP on the same clouds, from the same nominal pose: the scan's
    normals (hybrid search, the project's radius and neighbour cap, open3d's tensor
    implementation as the project uses), then
    ``registration_icp`` with the project's tolerance schedule collapsed into one stage at
    ``coarse`` distance (3 tolerances) and its iteration cap, no acceptance checks
    (milliseconds)."""
    import open3d as o3d

    from common.params import RegistrationParams

    p = RegistrationParams()
    reg = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(case.state.points))
    target.normals = o3d.utility.Vector3dVector(case.state.normals)
    radius = p.normal_radius_factor * case.scan.spacing_m
    max_distance = 3.0 * max(case.scan.spacing_m, 1e-3)

    def step():
        # open3d's faster (tensor) normal estimation, the same hybrid search as legacy
        normals = o3d.t.geometry.PointCloud(o3d.core.Tensor(case.scan_points))
        normals.estimate_normals(max_nn=p.normal_max_nn, radius=radius)
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(case.scan_points))
        source.normals = o3d.utility.Vector3dVector(normals.point.normals.numpy())
        return reg.registration_icp(source, target, max_distance, np.eye(4),
                                    reg.TransformationEstimationPointToPlane(),
                                    reg.ICPConvergenceCriteria(max_iteration=p.max_iterations))

    result, figures = _timed(step, repeats)
    # registration_icp returns the correction; the scan was placed by its nominal pose
    return {**figures, **_pose_error(np.asarray(result.transformation), case)}


def _pose_error(T_correction, case: Case) -> dict:
    """Error of the corrected pose against the true one, as fusion reports it
    (:func:`~services.fusion.registration.pose_errors`: RMS point displacement mm, deg)."""
    from services.fusion.registration import pose_errors

    mm, deg = pose_errors(case.scan.points, T_correction @ case.scan.T_world_sensor,
                          case.scan.T_world_sensor_true)
    return {"error_mm": mm, "error_deg": deg}


def bench_step_vs_open3d(sizes=tuple(STEP_TARGETS_MS), sources=("synthetic", "bunny"),
                         repeats: int = 5, thinning: str = "grid") -> list[dict]:
    """Rows of the registration step beside open3d's point-to-plane baseline (issue 12): the
    default normals, then each other method (its name appended to the case)."""
    from common.data import data_dir
    from common.params import NORMALS_METHODS, RegistrationParams

    # the default normals (tensor since session 10), then the other methods beside them
    default = RegistrationParams().normals_method
    methods = [(default, ""), *((m, f" {m}") for m in NORMALS_METHODS if m != default)]
    rows = []
    for source in sources:
        for n in sizes:
            if source == "bunny" and (n > 40_256 or data_dir() is None or not
                                      (data_dir() / "stanford-bunny-scans").is_dir()):
                continue
            case = make_case(n, source, thinning=thinning)
            base = time_open3d_baseline(case, repeats)
            target = STEP_TARGETS_MS.get(n)
            for method, suffix in methods:
                ours = time_registration_step(case, repeats, method)
                rows.append({"case": case.name + suffix, "n_points": len(case.scan_points),
                             "normals_method": method,
                             "step_ms": round(ours["ms_median"], 2),
                             "open3d_ms": round(base["ms_median"], 2),
                             "step_error_mm": round(ours["error_mm"], 4),
                             "open3d_error_mm": round(base["error_mm"], 4),
                             "step_error_deg": round(ours["error_deg"], 4),
                             "open3d_error_deg": round(base["error_deg"], 4),
                             "rule": ours["rule"], "target_ms": target,
                             "meets_target": None if target is None
                             else ours["ms_median"] <= target})
    return rows


def bench_registration(n_points: int, source: str = "synthetic", repeats: int = 5,
                       thinning: str = "grid") -> float:
    """Median milliseconds to register a scan of about ``n_points`` onto a model as large."""
    return _case_registration(make_case(n_points, source, thinning=thinning),
                              repeats)["ms_median"]


def bench_fusion(n_points: int, source: str = "synthetic", repeats: int = 5,
                 thinning: str = "grid") -> float:
    """Median milliseconds of one fusion step (normals, registration, fusion)."""
    case = make_case(n_points, source, thinning=thinning)
    return time_fusion(case.state, case.scan, repeats=repeats)["ms_median"]


def run(sizes=SIZES, sources=("synthetic", "bunny"), repeats: int = 5,
        thinning: str = "grid") -> list[dict]:
    """All figures: one row per (source, size); bunny rows only up to 40k and with data."""
    from common.data import data_dir

    rows = []
    for source in sources:
        for n in sizes:
            if source == "bunny" and (n > 40_256 or not
                                      (data_dir() / "stanford-bunny-scans").is_dir()):
                continue
            case = make_case(n, source, thinning=thinning)
            reg = _case_registration(case, repeats)
            normals = time_normals(case.scan_points, case.scan.spacing_m, repeats)
            fusion = time_fusion(case.state, case.scan, repeats=repeats)
            target = TARGETS_MS.get(n)
            rows.append({"case": case.name, "n_points": reg["n_points"],
                         "n_model": reg["n_model"], "register_ms": reg["ms_median"],
                         "register_min_ms": reg["ms_min"], "normals_ms": normals["ms_median"],
                         "fuse_ms": fusion["ms_median"], "rule": reg["rule"],
                         "pose_error_mm": fusion["pose_error_mm"], "target_ms": target,
                         "meets_target": None if target is None else reg["ms_median"] < target})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_fusion", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--sources", nargs="+", default=["synthetic", "bunny"],
                        choices=["synthetic", "bunny"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--bunny-thinning", choices=BUNNY_THINNING, default=BUNNY_THINNING[0],
                        help="how the real bunny scans are thinned to a size (see bunny_case)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    rows = run(args.sizes, args.sources, args.repeats, args.bunny_thinning)
    if args.json:
        print(json.dumps({"fusion": rows}))
        return 0
    print(f"{'case':>16} {'points':>7} {'model':>7} {'register ms':>12} {'(min)':>7} "
          f"{'normals ms':>10} {'fuse ms':>8} {'target':>7}  rule")
    for r in rows:
        target = "" if r["target_ms"] is None else (f"<{r['target_ms']:g}"
                                                    + (" ok" if r["meets_target"] else " MISS"))
        print(f"{r['case']:>16} {r['n_points']:>7} {r['n_model']:>7} {r['register_ms']:>12.1f} "
              f"{r['register_min_ms']:>7.1f} {r['normals_ms']:>10.1f} {r['fuse_ms']:>8.1f} "
              f"{target:>7}  {r['rule']} (pose error {r['pose_error_mm']:.3f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
