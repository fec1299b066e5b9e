"""The same grasp search over the services and in process: where the transport costs
(``nbv bench --distributed``)."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from services.runtime.demo import run_request_from_args
from services.runtime.stack import demo_config, make_run_id, request_run, start_stack, wait_ready

__all__ = ["bench_distributed"]


#: Issue 14's target: one run through the services within this factor of the in-process loop.
TARGET_RATIO = 1.2
#: The pipeline's processes in a trace (``common.trace``); the recorder and the client are not
#: on the path from request to result.
_PIPELINE = ("scanner", "fusion", "grasp", "planner")


def breakdown(events: list, t0: float, t1: float, run_id: str) -> dict:
    """Where one distributed run's wall time went, from a :mod:`common.trace` trace: the
    events of ``run_id`` between ``t0`` (request sent) and ``t1`` (result received), ms.

    ``capture_ms``: the scanner from a scan request to encoding its scan; ``fusion_ms`` /
    ``grasp_ms``: from a decoded input to encoding the first output (the stage, its run-log
    writes included); ``encode_ms`` / ``decode_ms``: the pipeline processes' encoding and
    decoding, summed (a few overlap other work: the planner decodes a registration report
    while grasp computes); ``other_ms``: the rest of the wall time -- router hops, thread
    wake-ups, the planner's own work and run-log writes outside the stages.
    """
    ev = [e for e in events if t0 <= e[0] <= t1]
    out = {"total_ms": 1e3 * (t1 - t0), "capture_ms": 0.0, "fusion_ms": 0.0, "grasp_ms": 0.0,
           "encode_ms": 0.0, "decode_ms": 0.0}
    open_at: dict = {}
    for t, proc, what, key in ev:
        if proc not in _PIPELINE:
            continue
        mine = run_id in key
        if what in ("pub.enc", "sub.recv"):
            open_at[(proc, what, key)] = t
        elif what == "pub.done" and (proc, "pub.enc", key) in open_at:
            out["encode_ms"] += 1e3 * (t - open_at.pop((proc, "pub.enc", key)))
        elif what == "sub.decoded" and (proc, "sub.recv", key) in open_at:
            out["decode_ms"] += 1e3 * (t - open_at.pop((proc, "sub.recv", key)))
        if proc == "scanner" and what == "q.recv" and "/request" in key:
            open_at[("scanner", "stage")] = t
        elif proc in ("fusion", "grasp") and what == "sub.decoded" and mine and \
                ("/scan/" in key or key.endswith("/cloud")):
            open_at[(proc, "stage")] = t
        if what == "pub.enc" and mine and (proc, "stage") in open_at:
            name = "capture_ms" if proc == "scanner" else f"{proc}_ms"
            out[name] += 1e3 * (t - open_at.pop((proc, "stage")))
    out["other_ms"] = out["total_ms"] - sum(out[k] for k in ("capture_ms", "fusion_ms",
                                                              "grasp_ms", "encode_ms",
                                                              "decode_ms"))
    return out


def cpu_s(pid: int, skip_tid: int | None = None) -> float | None:
    """CPU seconds (user + system) the threads of process ``pid`` have run so far, from
    ``/proc/<pid>/task/*/schedstat`` (nanoseconds; Linux only: ``None`` elsewhere or for a
    process that is gone), without thread ``skip_tid``'s. A thread that exits in between is
    missed; the services' threads live as long as their process."""
    total, found = 0, False
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tasks:
        if skip_tid is not None and tid == str(skip_tid):
            continue
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
            found = True
        except (OSError, ValueError, IndexError):
            continue
    return total / 1e9 if found else None


#: :func:`settle`: a window of this many seconds ...
SETTLE_WINDOW_S = 0.02
#: ... in which the benchmark's processes together ran less than this share of one core ...
SETTLE_BUSY = 0.1
#: ... waited for at most this long (then timed anyway; also the pause where /proc is absent).
SETTLE_MAX_S = 1.0


def settle(pids, window_s: float = SETTLE_WINDOW_S, busy: float = SETTLE_BUSY,
           max_s: float = SETTLE_MAX_S) -> float:
    """Wait until the processes ``pids`` (this one among them: its calling thread is not
    counted) have together run less than ``busy`` of one core over ``window_s``, or
    ``max_s`` has passed; the seconds waited (0 at once for ``max_s <= 0``: no settling).

    Each side of an alternating benchmark then starts on cores the other side has left: the
    in-process loop's numpy (OpenBLAS) worker threads spin for about 0.1 s after its last
    matrix call, a full core of two, and started at once the services' run shared the host
    with them (docs/deploy.md, "Transport cost", session 14). Where ``/proc`` is absent, a
    plain pause of ``max_s``.
    """
    if max_s <= 0:
        return 0.0
    me = threading.get_native_id()
    t0 = time.perf_counter()

    def used() -> float | None:
        total = 0.0
        for pid in pids:
            c = cpu_s(pid, me if pid == os.getpid() else None)
            if c is None and pid == os.getpid():
                return None
            total += c or 0.0
        return total

    before = used()
    if before is None:
        time.sleep(max_s)
        return max_s
    while time.perf_counter() - t0 < max_s:
        time.sleep(window_s)
        now = used()
        if now - before < busy * window_s:
            break
        before = now
    return time.perf_counter() - t0


def _cpu_of(children) -> dict:
    return {c.name: cpu_s(c.pid) for c in children}


def _cpu_delta(before: dict, after: dict) -> dict:
    """Milliseconds of CPU per child between two :func:`_cpu_of` readings."""
    return {name: 1e3 * (after[name] - t0) for name, t0 in before.items()
            if t0 is not None and after.get(name) is not None}


def _local_breakdown(trace, capture_s: list, wall_s: float) -> dict:
    """The in-process run's account in :func:`breakdown`'s terms (ms)."""
    fusion = sum(t.get("fusion_ms", 0.0) for t in trace.timings_ms)
    grasp = sum(v for t in trace.timings_ms for k, v in t.items() if k != "fusion_ms")
    capture = 1e3 * sum(capture_s)
    return {"total_ms": 1e3 * wall_s, "capture_ms": capture, "fusion_ms": fusion,
            "grasp_ms": grasp, "encode_ms": 0.0, "decode_ms": 0.0,
            "other_ms": 1e3 * wall_s - capture - fusion - grasp}


def bench_distributed(obj: str = "block", initial: str = "0", seed: int = 0, repeats: int = 9,
                      out_dir: str | None = None, log_level: str = "WARNING", out=None,
                      threads: int | None = None, trace: bool = True,
                      settle_max_s: float = SETTLE_MAX_S) -> dict:
    """Wall time of one grasp search over the services (after start-up) beside the same search
    in process; prints a table on ``out`` (default stderr, so that a caller's ``--json`` stays
    one object) and returns the figures (seconds, medians over ``repeats``).

    Both sides run once untimed first (the scanner builds its ray-casting scene on the first
    capture), then alternate, so a shared host's changing load hits both alike; before each
    timed run the benchmark's processes are let :func:`settle` (up to ``settle_max_s``; 0:
    not at all, the old measure), so that neither side runs on the other's leftover threads
    (``settle_ms``: the medians waited before each side).
    ``distributed_s`` is RunRequest sent -> RunResult received; ``recorded_s`` also waits for
    the recorder to close the ``.rrd``; ``ratio`` is the median of the runs' paired ratios.
    ``threads``: the services' ``supervisor.threads`` (``None``: the config's).
    ``trace``: also trace the services (:mod:`common.trace`) and return the median
    :func:`breakdown` of the distributed runs beside the in-process runs' (``breakdown``).
    ``cpu_ms`` (Linux): CPU per run, medians -- ``in_process`` (this process, all threads),
    ``services`` (each child during the run, the router included), ``path`` (their sum
    without the recorder); ``cpu_ratio`` the median of the paired ratios. When the cores are
    shared with other work, a run's wall time follows its CPU, so ``cpu_ratio`` is the
    ratio's floor there (docs/deploy.md, "Transport cost").
    """
    import dataclasses
    import tempfile

    import numpy as np

    from common import trace as tracing
    from common.params import LoopParams, PerceptionParams
    from common.transport import open_session
    from common.zenoh_config import make_config
    from services.commands.scan import scanner_from_args
    from services.planner.loop import initial_rows, run_search
    from services.planner.planner import make_strategy
    from services.recorder.main import wait_recording_closed

    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="nbv-bench-")
        out_dir = tmp.name
    config = demo_config(obj=obj, seed=seed, out_dir=out_dir)
    if threads is not None:
        config = dataclasses.replace(config, supervisor=dataclasses.replace(
            config.supervisor, threads=int(threads)))
    trace_path = os.path.join(out_dir, "trace.txt") if trace else None
    saved = os.environ.get(tracing.TRACE_ENV)
    if trace_path:
        os.environ[tracing.TRACE_ENV] = trace_path  # the children trace from their start
        tracing.start(trace_path)
    try:
        stack = start_stack(config, log_level)
    finally:
        if trace_path:
            if saved is None:
                os.environ.pop(tracing.TRACE_ENV, None)
            else:
                os.environ[tracing.TRACE_ENV] = saved
    windows, local_parts, cpu_local, cpu_remote = [], [], [], []
    try:
        with open_session(make_config(mode="client", connect=[stack.endpoint]),
                          wait_connected_s=10.0) as session:
            # Timing starts once the children have booted: they would share the cores.
            wait_ready(session, stack.keys, 60.0, stack.check)
            scanner = scanner_from_args(argparse.Namespace(object=obj, seed=seed))
            row = initial_rows(scanner.view_sphere, initial)[0]
            loop, perception = LoopParams(), PerceptionParams()
            ns = argparse.Namespace(initial=initial, strategy="seed", seed=seed, threshold=None,
                                    max_views=None)
            local, remote, recorded = [], [], []
            capture = scanner.capture
            captures: list = []

            def timed_capture(*a, **kw):
                t = time.perf_counter()
                try:
                    return capture(*a, **kw)
                finally:
                    captures.append(time.perf_counter() - t)

            scanner.capture = timed_capture
            pids = [os.getpid()] + [ch.pid for ch in stack.children]
            settled: dict = {"in_process": [], "distributed": []}

            def quiet(side: str) -> None:
                if settle_max_s > 0:
                    settled[side].append(settle(pids, max_s=settle_max_s))

            # Alternate the two so that a shared host's changing load hits both alike.
            for k in range(repeats + 1):
                captures.clear()
                quiet("in_process")
                t, c = time.perf_counter(), time.process_time()
                trace = run_search(scanner, row, make_strategy("seed", loop, seed), loop,
                                   perception, run_id=f"bench-local-{k}")
                local.append(time.perf_counter() - t)
                cpu_local.append(1e3 * (time.process_time() - c))
                local_parts.append(_local_breakdown(trace, list(captures), local[-1]))
                req = run_request_from_args(ns, make_run_id(f"bench{k}"))
                quiet("distributed")
                c = _cpu_of(stack.children)
                t = time.perf_counter()
                result = request_run(session, stack.keys, req, 120.0, check=stack.check)
                remote.append(time.perf_counter() - t)
                cpu_remote.append(_cpu_delta(c, _cpu_of(stack.children)))
                windows.append((t, t + remote[-1], req.run_id))
                wait_recording_closed(session, stack.keys, req.run_id, 30.0)
                recorded.append(time.perf_counter() - t)
                if [v["id"] for v in result.views] != [v["id"] for v in trace.result.views]:
                    raise RuntimeError(f"bench: distributed views {result.views} differ from "
                                       f"in-process {trace.result.views}")
        parts = []
        if trace_path:
            tracing.stop()
            time.sleep(0.2)  # the services' last lines of the last run
            events = sorted(tracing.read_trace(trace_path))
            parts = [breakdown(events, t0, t1, run_id) for t0, t1, run_id in windows]
    finally:
        stack.stop()
        if tmp is not None:
            tmp.cleanup()
    med = {name: float(np.median(v[1:])) for name, v in
           (("in_process_s", local), ("distributed_s", remote), ("recorded_s", recorded))}
    ratio = float(np.median([r / loc for r, loc in zip(remote[1:], local[1:], strict=True)]))
    doc = {"object": obj, "initial": initial, "seed": seed, "repeats": repeats,
           "views": len(trace.result.views), **med, "ratio": ratio,
           "target_ratio": TARGET_RATIO, "cores": os.cpu_count(),
           "threads": config.supervisor.threads, "settle_max_s": settle_max_s}
    if settle_max_s > 0:
        doc["settle_ms"] = {side: 1e3 * float(np.median(v[1:])) for side, v in settled.items()}
    runs = cpu_remote[1:]
    if runs and all(runs):
        names = [n for n in runs[0] if all(n in r for r in runs)]
        path = [n for n in names if n != "recorder"]
        doc["cpu_ms"] = {
            "in_process": float(np.median(cpu_local[1:])),
            "services": {n: float(np.median([r[n] for r in runs])) for n in names},
            "path": float(np.median([sum(r[n] for n in path) for r in runs]))}
        doc["cpu_ratio"] = float(np.median([sum(r[n] for n in path) / loc for r, loc in
                                            zip(runs, cpu_local[1:], strict=True)]))
    if parts:
        keys = list(parts[0])
        doc["breakdown"] = {
            "in_process": {k: float(np.median([p[k] for p in local_parts[1:]])) for k in keys},
            "distributed": {k: float(np.median([p[k] for p in parts[1:]])) for k in keys}}
    out = out or sys.stderr
    print(f"grasp search on {obj} from {initial} ({doc['views']} views, median of {repeats}, "
          f"{doc['cores']} cores, {doc['threads'] or 'default'} thread(s) per service):",
          file=out)
    print(f"  in process          {1e3 * med['in_process_s']:8.1f} ms", file=out)
    print(f"  distributed         {1e3 * med['distributed_s']:8.1f} ms   ratio "
          f"{doc['ratio']:.2f} (target <= {TARGET_RATIO:g}: "
          f"{'met' if doc['ratio'] <= TARGET_RATIO else 'NOT met'})", file=out)
    print(f"  + recording closed  {1e3 * med['recorded_s']:8.1f} ms", file=out)
    if "settle_ms" in doc:
        print(f"  settled before each run (medians): in process "
              f"{doc['settle_ms']['in_process']:.0f} ms, distributed "
              f"{doc['settle_ms']['distributed']:.0f} ms (--settle {settle_max_s:g})", file=out)
    else:
        print("  not settled between runs (--settle 0)", file=out)
    if "cpu_ms" in doc:
        cpu, svc = doc["cpu_ms"], doc["cpu_ms"]["services"]
        parts_text = " + ".join(f"{n} {v:.1f}" for n, v in svc.items() if n != "recorder")
        print(f"  CPU per run (ms, medians): in process {cpu['in_process']:.1f}; over the "
              f"services {cpu['path']:.1f} = {parts_text} (ratio {doc['cpu_ratio']:.2f}; "
              f"the recorder, off the path, {svc.get('recorder', 0.0):.1f} during the run)",
              file=out)
    if parts:
        cols = ("total_ms", "capture_ms", "fusion_ms", "grasp_ms", "encode_ms", "decode_ms",
                "other_ms")
        print("  where the time goes (ms, medians):", file=out)
        print("  " + " ".join(f"{c[:-3]:>9s}" for c in ("side_ms",) + cols), file=out)
        for side in ("in_process", "distributed"):
            b = doc["breakdown"][side]
            print(f"  {side[:9]:>9s} " + " ".join(f"{b[c]:9.1f}" for c in cols), file=out)
    return doc


def main(argv: list[str] | None = None) -> int:
    import json

    p = argparse.ArgumentParser(prog="python -m services.bench.distributed",
                                description="Time one grasp search over the services and in "
                                            "process.")
    p.add_argument("--object", default="block", metavar="SRC")
    p.add_argument("--initial", default="0", metavar="AZ|id:N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=9, help="timed runs per side (9)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="compute threads per service process (supervisor.threads; default: "
                        "the config's, 1; 0: the libraries' defaults)")
    p.add_argument("--settle", type=float, default=SETTLE_MAX_S, metavar="S",
                   help=f"before each timed run, wait up to S seconds for the benchmark's "
                        f"processes to go quiet ({SETTLE_MAX_S:g}; 0: start each run at once, "
                        f"the measure before session 14)")
    p.add_argument("--no-trace", action="store_true",
                   help="do not trace the services (no 'where the time goes' table)")
    p.add_argument("--json", action="store_true", help="also print the figures as JSON")
    args = p.parse_args(argv)
    doc = bench_distributed(args.object, args.initial, args.seed, args.repeats, out=sys.stdout,
                            threads=args.threads, trace=not args.no_trace,
                            settle_max_s=args.settle)
    if args.json:
        print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
