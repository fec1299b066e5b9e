"""The strict acceptance's ``weak`` threshold swept (issue 12, docs/registration.md).

Runs the acceptance trials (``services.bench.acceptance``: the bunny's 45 pairs x 5 seeded
starts and, with ``--builtin``, every ordered view pair of the block and the stone) once
with ``STRICT_REGISTRATION`` but the ``weak`` rule off, records each accepted registration's
least-constrained-direction information per scan point
(:meth:`services.fusion.degeneracy.Conditioning.weakest_information`), and prints how many
right and wrong registrations the rule ``accepted`` would keep at each threshold.

    python scripts/weak_rule_sweep.py [--builtin]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

THRESHOLDS = (0.0, 3e-4, 4e-4, 5e-4, 6e-4, 1e-3, 2e-3)


def weakest(result, X, model_normals) -> float | None:
    """The registration's weakest-direction information per scan point (None: rejected)."""
    from common.geometry import transform_points
    from services.fusion.degeneracy import conditioning

    if not result.accepted or result.frozen_axes or len(result.corr_source_idx) < 3:
        return None
    pairs = np.column_stack([result.corr_source_idx, result.corr_target_idx])
    Xc = transform_points(result.T_correction, np.asarray(X))
    cond = conditioning(Xc, pairs, np.asarray(model_normals), result.tolerance_m)
    return cond.weakest_information(len(Xc))


def trials_with_information(builtin: bool):
    from common.params import STRICT_REGISTRATION
    from services.bench import acceptance
    from services.fusion import fusion

    params = replace(STRICT_REGISTRATION, min_weakest_information=0.0)
    seen, register = [], fusion.register

    def recording(X, Q, NQ, *args, **kwargs):  # fuse_scan calls register once per trial
        result = register(X, Q, NQ, *args, **kwargs)
        seen.append(weakest(result, X, NQ))
        return result

    fusion.register = recording
    try:
        out = {"bunny": acceptance.bunny_trials(range(5), params)}
        n_bunny = len(seen)
        if builtin:
            out["block + stone"] = acceptance.builtin_trials(params=params)
    finally:
        fusion.register = register
    return out, {"bunny": seen[:n_bunny], "block + stone": seen[n_bunny:]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builtin", action="store_true", help="also the block and the stone")
    args = parser.parse_args(argv)
    trials, info = trials_with_information(args.builtin)
    for name, ts in trials.items():
        q = info[name]
        assert len(q) == len(ts), (name, len(q), len(ts))
        print(f"\n{name}: rule 'accepted' kept at each threshold (right / wrong)")
        print("| threshold | right | wrong |\n|---|---|---|")
        for thr in THRESHOLDS:
            kept = [t for t, w in zip(ts, q, strict=True)
                    if t.rule == "accepted" and w is not None and w >= thr]
            print(f"| {thr:g} | {sum(t.right for t in kept)} | "
                  f"{sum(not t.right for t in kept)} |")
        low = sorted((w, f"{t.model}+{t.scan} seed {t.seed}", t.error_mm, t.right)
                     for t, w in zip(ts, q, strict=True)
                     if t.rule == "accepted" and w is not None)[:8]
        for w, pair, mm, right in low:
            print(f"  {w:.2e}  {pair}  {mm:.2f} mm  {'right' if right else 'WRONG'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
