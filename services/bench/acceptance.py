"""Does registration accept wrong poses? Confusion table on every pair of the bunny's real scans.

``python -m services.bench.acceptance`` registers, for each of the 45 unordered pairs of the
ten Stanford bunny range scans (``bun.conf`` poses as truth, 1 mm voxels) and 5 seeded
starts, the second scan onto a model made of the first, through
:func:`services.fusion.fusion.fuse_scan` (the path the robot uses: normals, registration,
acceptance). Starts are the robot's model of its own error: ``perturb_pose`` with
``SIGMA_M`` / ``SIGMA_RAD`` per axis, declared as such. A registration is *right* when it
lands within 1 deg and 1 mm RMS (over the scan's points) of the recorded pose, *wrong*
otherwise; the table counts right/wrong x accepted/rejected. ``--builtin`` adds every
ordered pair of views of the scanner's built-in objects (block, stone) at their scanner
defaults.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from common.geometry import perturb_pose
from common.messages import Scan

__all__ = ["SCANS", "SIGMA_M", "SIGMA_RAD", "WRONG_DEG", "WRONG_MM", "bunny_scans",
           "bunny_trials", "builtin_trials", "confusion", "main"]

SCANS = ("bun000", "bun045", "bun090", "bun180", "bun270", "bun315", "chin", "ear_back",
         "top2", "top3")
#: The robot's pose error per axis (the issue's seeded starts: 2 mm / 1 deg per axis).
SIGMA_M, SIGMA_RAD = 2e-3, np.radians(1.0)
#: A registration further than this from the pose file is wrong.
WRONG_DEG, WRONG_MM = 1.0, 1.0
VOXEL_M = 1e-3


def bunny_scans(voxel_m: float = VOXEL_M) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name -> (points in the scan frame (n, 3) m, T_world_scan (4, 4))``, voxel-thinned."""
    import open3d as o3d

    from common.data import require_data
    from services.scanner.scansets import conf_poses

    root = require_data("stanford-bunny-scans")
    poses = conf_poses(root / "bun.conf")
    out = {}
    for name in SCANS:
        pcd = o3d.io.read_point_cloud(str(root / f"{name}.ply"))
        out[name] = np.asarray(pcd.voxel_down_sample(voxel_m).points), poses[name]
    return out


def _scan(name: str, points, T_nominal, T_true, view_id: int, spacing_m: float,
          sigma_m: float, sigma_rad: float) -> Scan:
    return Scan(run_id="acceptance", object=name, view_id=view_id, azimuth_deg=0.0,
                elevation_deg=0.0, points=points, T_world_sensor=T_nominal,
                view_direction=T_nominal[:3, 2].copy(), spacing_m=spacing_m,
                pose_sigma_m=sigma_m, pose_sigma_rad=sigma_rad, T_world_sensor_true=T_true)


@dataclass(frozen=True)
class Trial:
    """One registration: which pair, what the rules said, how far from the truth."""

    source: str
    model: str
    scan: str
    seed: int
    rule: str
    accepted: bool
    error_mm: float
    error_deg: float
    start_mm: float
    start_deg: float
    fitness: float
    ms: float
    evidence: dict

    @property
    def right(self) -> bool:
        return self.error_mm <= WRONG_MM and self.error_deg <= WRONG_DEG


def _trial(source, model_name, scan_name, seed, state, scan, params) -> Trial:
    from services.fusion.fusion import fuse_scan
    from services.fusion.registration import pose_errors

    t0 = time.perf_counter()
    _, report = fuse_scan(state, scan, params)
    ms = (time.perf_counter() - t0) * 1e3
    start_mm, start_deg = pose_errors(scan.points, state.T_truth_model @ scan.T_world_sensor,
                                      scan.T_world_sensor_true)
    return Trial(source, model_name, scan_name, seed, report.rule, bool(report.accepted),
                 float(report.pose_error_mm), float(report.pose_error_deg), start_mm,
                 start_deg, float(report.fitness), ms, dict(report.evidence or {})
                 if hasattr(report, "evidence") else {})


def bunny_trials(seeds=range(5), params=None, pairs=None) -> list[Trial]:
    """Every unordered pair (model = the first scan at its recorded pose) x ``seeds``."""
    from services.fusion.fusion import fuse_scan

    scans = bunny_scans()
    out = []
    for a, b in pairs or itertools.combinations(SCANS, 2):
        (Pa, Ta), (Pb, Tb) = scans[a], scans[b]
        state, _ = fuse_scan(None, _scan(a, Pa, Ta, Ta, 0, VOXEL_M, SIGMA_M, SIGMA_RAD), params)
        for seed in seeds:
            T_nominal = perturb_pose(Tb, np.random.default_rng(seed), SIGMA_M, SIGMA_RAD)
            scan = _scan(b, Pb, T_nominal, Tb, 1, VOXEL_M, SIGMA_M, SIGMA_RAD)
            out.append(_trial("bunny", a, b, seed, state, scan, params))
    return out


def builtin_trials(objects=("block", "stone"), seeds=range(1), params=None) -> list[Trial]:
    """Every ordered pair of the scanner's views of the built-in objects (scanner defaults:
    its own pose error and sensor), model = the first view at its true pose."""
    from services.fusion.fusion import fuse_scan
    from services.scanner.scanner import Scanner

    out = []
    for obj in objects:
        for seed in seeds:
            scanner = Scanner(obj, seed=seed)
            views = [v["id"] for v in scanner.views()]
            captured = {v: scanner.capture(v, run_id="acceptance") for v in views}
            for a, b in itertools.permutations(views, 2):
                first = captured[a]
                first = replace(first, T_world_sensor=first.T_world_sensor_true)
                state, _ = fuse_scan(None, first, params)
                out.append(_trial(obj, str(a), str(b), seed, state, captured[b], params))
    return out


def confusion(trials) -> dict:
    """Counts of right/wrong x accepted/rejected, and the wrong accepted ones."""
    table = {"right_accepted": 0, "right_rejected": 0, "wrong_accepted": 0,
             "wrong_rejected": 0}
    for t in trials:
        table[f"{'right' if t.right else 'wrong'}_{'accepted' if t.accepted else 'rejected'}"] += 1
    table["n"] = len(trials)
    table["wrong_accepted_cases"] = [
        f"{t.model}+{t.scan} seed {t.seed}: {t.rule}, {t.error_deg:.2f} deg / "
        f"{t.error_mm:.2f} mm (start {t.start_deg:.2f} deg / {t.start_mm:.2f} mm)"
        for t in trials if t.accepted and not t.right]
    return table


def _print(name: str, trials) -> None:
    c = confusion(trials)
    print(f"\n{name}: {c['n']} registrations (wrong = > {WRONG_DEG:g} deg or > {WRONG_MM:g} mm "
          f"RMS from the pose file)")
    print("| | accepted | rejected |\n|---|---|---|")
    print(f"| right | {c['right_accepted']} | {c['right_rejected']} |")
    print(f"| wrong | {c['wrong_accepted']} | {c['wrong_rejected']} |")
    for line in c["wrong_accepted_cases"]:
        print(f"  wrong accepted: {line}")
    rules = {}
    for t in trials:
        rules.setdefault(t.rule, [0, 0])[0 if t.right else 1] += 1
    print("  by rule (right, wrong): " + ", ".join(f"{k} {v[0]}/{v[1]}" for k, v in
                                                 sorted(rules.items())))
    ms = np.array([t.ms for t in trials])
    print(f"  fuse_scan ms: median {np.median(ms):.0f}, max {ms.max():.0f}")


def main(argv: list[str] | None = None) -> int:
    from common.params import REGISTRATION_RULES, registration_rule_name

    parser = argparse.ArgumentParser(prog="bench_acceptance",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--builtin", action="store_true",
                        help="also every ordered view pair of the block and the stone")
    parser.add_argument("--json", metavar="PATH", help="write every trial as JSON")
    parser.add_argument("--registration", choices=("strict", "lenient"),
                        default=registration_rule_name(),
                        help="the acceptance rule (common.params.REGISTRATION_RULES): strict "
                             "or lenient, the rule before session 10; default: the tree's, "
                             "%(default)s (NBV_DEFAULTS=session9: lenient)")
    parser.add_argument("--prior-weight", type=float, default=None, metavar="W",
                        help="RegistrationParams.prior_weight on top of --registration "
                             "(ICP with the declared pose error as a prior; 0: off)")
    args = parser.parse_args(argv)
    import dataclasses

    params = REGISTRATION_RULES[args.registration]
    if args.prior_weight is not None:
        params = dataclasses.replace(params, prior_weight=args.prior_weight)
    print(f"registration: {args.registration}, normals {params.normals_method}, prior_weight "
          f"{params.prior_weight:g}")
    trials = bunny_trials(range(args.seeds), params)
    _print("bunny, 45 pairs", trials)
    if args.builtin:
        b = builtin_trials(params=params)
        _print("built-in objects (block, stone), every ordered view pair, seed 0", b)
        trials += b
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{**t.__dict__, "right": t.right} for t in trials], f, indent=1,
                      default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
