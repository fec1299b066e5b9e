"""Pairwise chain or all views together: pose errors of 4-scan bunny sequences.

``python -m services.bench.multiview`` fuses a sequence of real bunny scans, each from a
seeded start (``services.bench.acceptance``: 2 mm / 1 deg per axis), once as a pairwise chain
(each scan registered onto the model before it, ``multiview_min_views = 0``) and once with
the multi-view refinement after every accepted scan (the default), and prints each view's
error against ``bun.conf`` (RMS mm over its points, deg), in the model frame anchored by the
first scan (whose error is 0 by construction).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from common.geometry import perturb_pose

__all__ = ["SEQUENCES", "run_sequence", "main"]

SEQUENCES = (("bun000", "bun045", "bun090", "bun180"),
             ("bun000", "bun315", "bun270", "bun180"),
             ("bun000", "bun045", "top2", "chin"))


def run_sequence(names, seed: int, params) -> dict:
    """Fuse ``names`` in order; per-view errors and timing."""
    from services.bench.acceptance import SIGMA_M, SIGMA_RAD, VOXEL_M, _scan, bunny_scans
    from services.fusion.fusion import fuse_scan
    from services.fusion.registration import pose_errors

    scans = bunny_scans()
    rng = np.random.default_rng(seed)
    state, rules, t0 = None, [], time.perf_counter()
    for k, name in enumerate(names):
        P, T_true = scans[name]
        T_nominal = perturb_pose(T_true, rng, SIGMA_M, SIGMA_RAD)
        state, report = fuse_scan(state, _scan(name, P, T_nominal, T_true, k, VOXEL_M,
                                               SIGMA_M, SIGMA_RAD), params)
        rules.append(report.rule)
    ms = (time.perf_counter() - t0) * 1e3
    errors = {}
    for r in state.records:
        name = names[r.view_id]
        errors[name] = pose_errors(r.points_sensor, state.T_truth_model @ r.T_model_sensor,
                                   scans[name][1])
    return {"rules": rules, "errors": errors, "ms": ms}


def main(argv: list[str] | None = None) -> int:
    from common.params import RegistrationParams

    parser = argparse.ArgumentParser(prog="bench_multiview", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--robust-k", type=float, default=RegistrationParams().multiview_robust_k,
                        metavar="K", help="the refinement's Tukey k in tolerances "
                        "(RegistrationParams.multiview_robust_k; 0: plain least squares, the "
                        "figures before session 9)")
    args = parser.parse_args(argv)
    base = replace(RegistrationParams(), multiview_robust_k=args.robust_k)
    for names in SEQUENCES:
        print(f"\nsequence {' -> '.join(names)} ({args.seeds} seeds); mean over the "
              f"fused later views, mm RMS / deg")
        summary = {}
        for label, params in (("pairwise chain", replace(base, multiview_min_views=0)),
                              ("multi-view", replace(base, multiview_min_views=3))):
            mm, deg, ms, fused = [], [], [], []
            for seed in range(args.seeds):
                out = run_sequence(names, seed, params)
                later = [v for k, v in out["errors"].items() if k != names[0]]
                fused.append(len(out["errors"]))
                mm += [e[0] for e in later]
                deg += [e[1] for e in later]
                ms.append(out["ms"])
            summary[label] = (np.mean(mm), np.mean(deg))
            print(f"  {label:>15}: {np.mean(mm):.3f} mm / {np.mean(deg):.3f} deg (max "
                  f"{np.max(mm):.3f} mm / {np.max(deg):.3f} deg) over {len(mm)} views; "
                  f"views fused per run {fused}; sequence {np.median(ms):.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
