"""Normal estimation for registration: open3d legacy vs open3d tensor vs small_gicp (issue 12).

``services.fusion.registration.estimate_normals`` does the first two (``method="legacy"`` or
``"tensor"``, the default since session 10, ``RegistrationParams.normals_method``).

Times each on the bench's bunny clouds (``services.bench.fusion.bunny_case``: bun045 at about
15k and 40k points), prints how far its normals are from the legacy hybrid search's (the
project's reference: the ``max_nn`` nearest within ``normal_radius_factor`` spacings), and
with ``--acceptance`` runs the strict acceptance benchmark
(``services.bench.acceptance --registration strict``) with each candidate in place of
``services.fusion.registration.estimate_normals``.

small_gicp is not a dependency of the project (it was measured and not adopted, see
docs/registration.md, "Normals"); ``pip install small_gicp==1.0.1`` to include it.

    python scripts/normals_compare.py [--repeats 11] [--bunny-thinning grid|voxel] [--acceptance]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.fusion.registration import estimate_normals as _PROJECT_NORMALS  # noqa: E402


def legacy(points, radius_m, max_nn=30, towards=None, method=None):
    return _PROJECT_NORMALS(points, radius_m, max_nn, towards, method="legacy")


def tensor(points, radius_m, max_nn=30, towards=None, method=None):
    return _PROJECT_NORMALS(points, radius_m, max_nn, towards, method="tensor")


def small_gicp_knn(points, radius_m, max_nn=30, towards=None, method=None):
    """k nearest neighbours without the radius (small_gicp has no radius search)."""
    import os

    import small_gicp

    threads = int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)
    cloud = small_gicp.PointCloud(np.asarray(points, dtype=np.float64))
    small_gicp.estimate_normals(cloud, small_gicp.KdTree(cloud, threads),
                                num_neighbors=int(max_nn), num_threads=threads)
    N = np.ascontiguousarray(cloud.normals()[:, :3])
    N[np.einsum("ij,ij->i", N, N) < 0.25] = (0.0, 0.0, 1.0)
    return _orient(N, towards)


def _orient(N, towards):
    if towards is not None:
        N[N @ np.asarray(towards, dtype=np.float64) < 0] *= -1.0
    return N


def candidates() -> dict:
    found = {"open3d legacy": legacy, "open3d tensor (default)": tensor}
    if importlib.util.find_spec("small_gicp") is not None:
        found["small_gicp kNN"] = small_gicp_knn
    else:
        print("small_gicp not installed: its rows are left out (pip install small_gicp==1.0.1)")
    return found


def timing(repeats: int, thinning: str = "grid") -> None:
    from common.params import RegistrationParams
    from services.bench.fusion import bunny_case

    p = RegistrationParams()
    print(f"\n| bunny scan | points | method | ms (median of {repeats}) | angle to legacy: "
          f"median / p99 / max deg |\n|---|---|---|---|---|")
    for n in (15_000, 40_000):
        case = bunny_case(n, thinning=thinning)
        P, radius = case.scan_points, p.normal_radius_factor * case.scan.spacing_m
        reference = legacy(P, radius, p.normal_max_nn)
        for name, fn in candidates().items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                N = fn(P, radius, p.normal_max_nn)
                times.append((time.perf_counter() - t0) * 1e3)
            cos = np.clip(np.abs(np.sum(N * reference, axis=1)), 0.0, 1.0)
            ang = np.degrees(np.arccos(cos))
            print(f"| {case.name} | {len(P)} | {name} | {np.median(times):.1f} | "
                  f"{np.median(ang):.2f} / {np.percentile(ang, 99):.2f} / {ang.max():.2f} |")


def acceptance() -> None:
    from services.bench import acceptance as bench
    from services.fusion import fusion, registration

    for name, fn in candidates().items():
        print(f"\n### strict acceptance with {name} normals", flush=True)
        registration.estimate_normals = fusion.estimate_normals = fn
        bench.main(["--registration", "strict"])
    registration.estimate_normals = fusion.estimate_normals = _PROJECT_NORMALS


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--acceptance", action="store_true",
                        help="also the strict acceptance benchmark with each (~90 s each)")
    from services.bench.fusion import BUNNY_THINNING

    parser.add_argument("--bunny-thinning", choices=BUNNY_THINNING, default=BUNNY_THINNING[0],
                        help="how bun045 is thinned to 15k points (services.bench.fusion."
                             "bunny_case; voxel: the figures before session 9)")
    args = parser.parse_args(argv)
    timing(args.repeats, args.bunny_thinning)
    if args.acceptance:
        acceptance()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
