"""Before against after for the transport cost (docs/deploy.md, "Transport cost"): the demo
graph started once from each of several code trees, all up at once (idle, a graph costs next
to nothing), then one grasp search on each graph in turn, each beside an in-process run, so
every tree sees the same load; prints per tree the median over the services and the median
of the paired ratios (distributed / the in-process run just before it). Each timed run starts
once this process and the graphs are quiet (``--settle``; ``services.bench.distributed.settle``:
the in-process loop's OpenBLAS thread spins ~0.1 s after it returns).

    .venv/bin/python scripts/bench_transport_ab.py --tree before=/tmp/before \\
        --tree after=. --repeats 40 [--trace DIR]

A tree is a checkout of this repository (e.g. ``git archive <commit> | tar -x -C DIR``); its
services run with their working directory there, which Python puts before the installed
package. The client side (the request, the in-process loop) is this checkout's. With
``--trace DIR`` each graph traces to ``DIR/<name>.txt`` (``common.trace``) and the script
prints the medians of the hops of the run's path (one line per hop).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def _after(ev, i, pred):
    for j in range(i + 1, len(ev)):
        if pred(ev[j]):
            return j
    return None


def hops(path) -> dict[str, list[float]]:
    """Milliseconds of each hop of a traced run's path, every occurrence."""
    from common.trace import read_trace

    ev = sorted(read_trace(path))
    out: dict[str, list[float]] = {}

    def add(name, i, pred):
        j = _after(ev, i, pred)
        if j is not None:
            out.setdefault(name, []).append(1e3 * (ev[j][0] - ev[i][0]))

    for i, (_, proc, what, key) in enumerate(ev):
        if proc == "planner" and what == "q.recv" and key.endswith("/planner/run"):
            add("planner: RunRequest in -> first ScanRequest out", i,
                lambda e: e[1] == "planner" and e[2] == "req.send")
        elif proc == "planner" and what == "req.send" and key.endswith("/scan/request"):
            add("planner -> scanner (query)", i, lambda e: e[1] == "scanner" and e[2] == "q.recv")
        elif proc == "scanner" and what == "pub.done" and "/scan/" in key:
            add("scanner -> fusion (scan)", i,
                lambda e, k=key: e[1] == "fusion" and e[2] == "sub.recv" and e[3] == k)
        elif proc == "fusion" and what == "pub.done" and key.endswith("/cloud"):
            add("fusion -> grasp (cloud)", i,
                lambda e, k=key: e[1] == "grasp" and e[2] == "sub.recv" and e[3] == k)
        elif proc == "grasp" and what == "pub.done" and key.endswith(("/patches", "/grasps")):
            add(f"grasp -> planner ({key.rsplit('/', 1)[1]})", i,
                lambda e, k=key: e[1] == "planner" and e[2] == "sub.recv" and e[3] == k)
        elif proc == "planner" and what == "sub.decoded" and key.endswith("/grasps"):
            run = key.split("/")[2]
            add("planner: grasps decoded -> next ScanRequest or result", i,
                lambda e, r=run: e[1] == "planner" and (
                    (e[2] == "req.send" and e[3].endswith("/scan/request")) or
                    (e[2] == "pub.enc" and e[3].endswith(f"{r}/result"))))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", action="append", required=True, metavar="NAME=DIR",
                   help="a code tree to start the services from (repeat)")
    p.add_argument("--repeats", type=int, default=40, help="timed runs per tree (40)")
    p.add_argument("--object", default="block")
    p.add_argument("--trace", default=None, metavar="DIR", help="trace each graph to DIR")
    p.add_argument("--settle", type=float, default=None, metavar="S",
                   help="before each timed run, wait up to S seconds for this process and "
                        "the graphs to go quiet (services.bench.distributed.settle; default "
                        "its SETTLE_MAX_S; 0: not at all, the measure before session 14)")
    a = p.parse_args(argv)

    from common.params import LoopParams, PerceptionParams
    from common.transport import open_session
    from common.zenoh_config import make_config
    from services.bench.distributed import SETTLE_MAX_S, settle
    from services.commands.scan import scanner_from_args
    from services.planner.loop import initial_rows, run_search
    from services.planner.planner import make_strategy
    from services.recorder.main import wait_recording_closed
    from services.runtime.demo import run_request_from_args
    from services.runtime.stack import (
        demo_config,
        make_run_id,
        request_run,
        start_stack,
        wait_ready,
    )

    trees = [t.split("=", 1) for t in a.tree]
    if any(len(t) != 2 or not Path(t[1], "services").is_dir() for t in trees):
        p.error(f"--tree: expected NAME=DIR with DIR a checkout, got {a.tree}")
    here, stacks = os.getcwd(), {}
    print(f"load before {os.getloadavg()}, {os.cpu_count()} cores", flush=True)
    try:
        for name, tree in trees:
            os.chdir(tree)
            if a.trace:
                os.environ["NBV_TRACE"] = str(Path(a.trace, f"{name}.txt").resolve())
            try:
                out = tempfile.mkdtemp(prefix=f"nbv-ab-{name}-")
                stacks[name] = start_stack(demo_config(out_dir=out, obj=a.object), "WARNING")
            finally:
                os.chdir(here)
                os.environ.pop("NBV_TRACE", None)
        with ExitStack() as es:
            sessions = {}
            for name, st in stacks.items():
                sessions[name] = es.enter_context(open_session(
                    make_config(mode="client", connect=[st.endpoint]), wait_connected_s=10))
                wait_ready(sessions[name], st.keys, 60, st.check)
            scanner = scanner_from_args(argparse.Namespace(object=a.object, seed=0))
            row = initial_rows(scanner.view_sphere, "0")[0]
            loop, perception = LoopParams(), PerceptionParams()
            ns = argparse.Namespace(initial="0", strategy="seed", seed=0, threshold=None,
                                    max_views=None)
            runs: dict[str, list] = {n: [] for n in stacks}
            wait_s = SETTLE_MAX_S if a.settle is None else a.settle
            pids = [os.getpid()] + [c.pid for st in stacks.values() for c in st.children]

            for k in range(a.repeats + 1):  # the first round untimed
                order = list(stacks) if k % 2 == 0 else list(stacks)[::-1]
                for name in order:
                    settle(pids, max_s=wait_s)
                    t = time.perf_counter()
                    run_search(scanner, row, make_strategy("seed", loop, 0), loop, perception,
                               run_id=f"ab-local-{k}")
                    local = time.perf_counter() - t
                    req = run_request_from_args(ns, make_run_id(f"ab-{name}-{k}"))
                    settle(pids, max_s=wait_s)
                    t = time.perf_counter()
                    request_run(sessions[name], stacks[name].keys, req, 120,
                                check=stacks[name].check)
                    remote = time.perf_counter() - t
                    wait_recording_closed(sessions[name], stacks[name].keys, req.run_id, 30)
                    if k:
                        runs[name].append((remote, remote / local, local))
    finally:
        for st in stacks.values():
            st.stop()
    print(f"load after {os.getloadavg()}")
    for name, r in runs.items():
        x = np.array(r)
        print(f"{name}: in process {1e3 * np.median(x[:, 2]):.1f} ms, over the services "
              f"{1e3 * np.median(x[:, 0]):.1f} ms, paired ratio {np.median(x[:, 1]):.3f} "
              f"(quartiles {np.percentile(x[:, 1], 25):.2f}-{np.percentile(x[:, 1], 75):.2f}, "
              f"{len(x)} runs)")
    if a.trace:
        per = {name: hops(Path(a.trace, f"{name}.txt")) for name in stacks}
        names = list(dict.fromkeys(h for d in per.values() for h in d))
        print("hops, ms (median / mean per tree):")
        for h in names:
            cells = "  ".join(f"{n} {np.median(per[n][h]):5.2f} / {np.mean(per[n][h]):5.2f}"
                              if per[n].get(h) else f"{n} -" for n in stacks)
            print(f"  {h:55s} {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
