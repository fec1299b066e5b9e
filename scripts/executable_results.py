"""Executable grasps in the loop, checked in physics: ``nbv evaluate --physics`` under both
criteria (``report``: Q >= 0.75; ``executable``: an executable grasp with q_gravity >= 0.35
that holds 3 x the object's estimated weight, ``LoopParams.weight_safety``) at mu 0.5 and 0.3,
on the built-in objects, every YCB mesh and the bunny scans (against the bunny's
reconstructed mesh). Prints the Markdown table of docs/physics.md.

The ``held`` and start-check columns are ``nbv evaluate``'s summary: fractions of all runs, the
final (best-so-far) grasp of a run that ended without success simulated as well (the grasp the
robot would *not* execute); ``returned grasps held`` counts only the grasps of the successful
runs, the ones a run returns as its result.

    python scripts/executable_results.py [--out DIR] [--strategy seed|ig|antipodal]
                                         # about 10 minutes on 2 cores (seed)

Needs ``$NBV_DATA_DIR`` (default ../shared/data); objects whose data is absent are skipped.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.data import data_dir  # noqa: E402


def objects() -> list[tuple[str, list[str]]]:
    out = [("block", ["--object", "block"]), ("stone", ["--object", "stone"])]
    root = data_dir()
    if root is not None and Path(root).is_dir():
        for mesh in sorted(Path(root).glob("ycb-meshes/*/*.obj")):
            out.append((mesh.parent.name, ["--object", str(mesh)]))
        scans = Path(root) / "stanford-bunny-scans"
        mesh = Path(root) / "stanford-bunny-mesh" / "bun_zipper_res2.ply"
        if scans.is_dir() and mesh.is_file():
            out.append(("bunny scans", ["--object", str(scans), "--up", "y",
                                        "--physics-mesh", str(mesh)]))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="keep the evaluate JSON files here")
    p.add_argument("--strategy", default="seed", choices=("seed", "random", "ig", "antipodal"),
                   help="the next-view strategy of every run (seed)")
    p.add_argument("--criteria", nargs="+", default=["report", "executable"],
                   choices=("report", "executable"))
    p.add_argument("--horizon-tolerance-deg", default=None,
                   help="nbv evaluate's --horizon-tolerance-deg (docs/grasping.md, 'Views at "
                        "the horizon'; default: off)")
    p.add_argument("--rest-depth-mm", default=None,
                   help="nbv evaluate's --rest-depth-mm (opt-in; docs/grasping.md; default: "
                        "off)")
    args = p.parse_args(argv)
    extra = ([] if args.horizon_tolerance_deg is None
             else ["--horizon-tolerance-deg", str(args.horizon_tolerance_deg)])
    if args.rest_depth_mm is not None:
        extra += ["--rest-depth-mm", str(args.rest_depth_mm)]
    out = Path(args.out or tempfile.mkdtemp(prefix="nbv-exec-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, flags in objects():
        for crit in args.criteria:
            cells, runs = [], []
            for mu in ("0.5", "0.3"):
                path = out / f"{args.strategy}_{crit}_{name.replace(' ', '_')}_mu{mu}.json"
                cmd = [sys.executable, "-m", "services.cli", "evaluate", *flags, "--strategy",
                       args.strategy, "--seed", "0", "--criterion", crit, "--physics",
                       "--physics-mu", mu, "--json", str(path), *extra]
                subprocess.run(cmd, check=True, cwd=ROOT, stderr=subprocess.DEVNULL)
                cells.append(json.loads(path.read_text())["summary"])
                runs.append(json.loads(path.read_text())["runs"])
            s5, s3 = cells
            returned = []
            for rs in runs:
                ok = [r for r in rs if r["success"]]
                returned.append(f"{sum(bool((r.get('physics') or {}).get('held')) for r in ok)}"
                                f"/{len(ok)}")
            rows.append(f"| {name} | {crit} | {s5['success_rate']:.2f} | {s5['mean_views']:.2f} "
                        f"| {s5['physics_success']:.2f} | {s3['physics_success']:.2f} "
                        f"| {s5['table_collisions']:.2f} | {s5['pad_overlaps']:.2f} "
                        f"| {returned[0]} | {returned[1]} |")
    print("| object | criterion | success | mean views | held, mu 0.5 | held, mu 0.3 | "
          "table collision | open pad in object | returned grasps held, mu 0.5 | mu 0.3 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
