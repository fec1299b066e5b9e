"""``nbv watch``: the robot's side. Prints each improved best grasp and each run's final one
as a gripper pose (see also ``examples/robot_controller.py``).

It keeps listening, run after run, until SIGINT/SIGTERM (exit 0), like a robot's node;
``--once`` exits after the first final result (0 if it found a grasp, 1 if not), the old
behaviour. Started before the router, it waits for it (``--wait-router S``, 30 s), then
exits 1 naming the endpoints.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time

from common.grasp_pose import RunGrasps, format_pose, grasp_json

__all__ = ["add_watch_args", "watch"]


def add_watch_args(p: argparse.ArgumentParser) -> None:
    from common.keys import DEFAULT_PREFIX
    from common.zenoh_config import add_connection_args, add_wait_router_arg

    add_connection_args(p)
    add_wait_router_arg(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix ({DEFAULT_PREFIX})")
    p.add_argument("--run", default="*", metavar="RUN_ID", help="one run only (default: any)")
    p.add_argument("--once", action="store_true",
                   help="exit after the first final result (0 if it found a grasp, 1 if not) "
                        "instead of listening for the next runs")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="stop after S seconds without a result: exit 1 if none came at all, "
                        "else 0 (--once: the first result's code) (default: wait)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


def watch(args: argparse.Namespace) -> int:
    """``nbv watch``: print improved best grasps and final results (see the module doc)."""
    from common.keys import KeySpace
    from common.transport import TransportError

    keys = KeySpace(args.prefix)
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    shown = RunGrasps()
    out = threading.Lock()  # improvements and results print from two threads: whole lines

    def show(kind: str, grasp, extra: dict) -> None:
        if args.json:
            text = json.dumps({"kind": kind, **extra, "grasp": grasp_json(grasp)})
        elif grasp is None:
            text = f"{kind}: no grasp; {extra.get('reason', '')}"
        else:
            text = f"{kind}: " + format_pose(grasp)
        with out:
            print(text, flush=True)

    def on_best(grasp, key: str) -> None:
        run_id = keys.run_of(key) or "?"
        # after the run's final result an improvement is stale: not shown
        shown.improved(run_id, grasp.quality,
                       lambda: show("improved", grasp, {"run_id": run_id}))

    try:
        return _watch(args, keys, on_best, show, stop, shown)
    except TransportError as exc:
        if stop["signal"] is not None:
            return 0 if not args.once else 128 + int(stop["signal"])
        print(f"nbv watch: error: {exc}", file=sys.stderr)
        return 1


def _watch(args, keys, on_best, show, stop, shown: RunGrasps) -> int:
    from common.messages import Grasp, RunResult
    from common.transport import open_session, subscribe
    from common.zenoh_config import config_from_args

    results: queue.Queue = queue.Queue()
    with open_session(config_from_args(args), wait_connected_s=10.0,
                      wait_router_s=args.wait_router,
                      on_wait=lambda t: print(f"nbv watch: {t}", file=sys.stderr, flush=True),
                      stop=lambda: stop["signal"] is not None) as session, \
            subscribe(session, keys.best_grasp(args.run), on_best, Grasp, with_key=True), \
            subscribe(session, keys.result(args.run), results.put, RunResult):
        print(f"nbv watch: waiting for grasps on {keys.best_grasp(args.run)}"
              + (" (the first result)" if args.once else " (Ctrl-C to stop)"),
              file=sys.stderr, flush=True)
        finals = 0
        last_rc = 1
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        while stop["signal"] is None:
            try:
                r = results.get(timeout=0.1)
            except queue.Empty:
                if deadline is not None and time.monotonic() > deadline:
                    if finals == 0:
                        print(f"nbv watch: no result within {args.timeout:g} s",
                              file=sys.stderr)
                        return 1
                    print(f"nbv watch: no further result within {args.timeout:g} s; "
                          f"stopping after {finals} run(s)", file=sys.stderr)
                    return 0
                continue
            # the run's last improvement may still be on its way (RunGrasps): "improved"
            # lines precede "final", and later ones for this run are dropped
            shown.finish(r.run_id, None if r.grasp is None else r.grasp.quality)
            show("final", r.grasp, {"run_id": r.run_id, "success": r.success,
                                    "reason": r.reason, "views": len(r.views)})
            finals += 1
            last_rc = 0 if r.success else 1
            if args.once:
                return last_rc
            if args.timeout is not None:
                deadline = time.monotonic() + args.timeout
    return 128 + int(stop["signal"]) if args.once else 0
