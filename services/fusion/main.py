"""``nbv serve fusion``: register and fuse every published scan, one model per run.

* subscribes ``<prefix>/scan/*/*`` (``Scan``), runs :func:`services.fusion.fusion.fuse_scan`
  on the run's :class:`FusionState` (the same call :func:`services.planner.pipeline.perceive`
  makes in process);
* publishes the ``FusedCloud`` on ``<prefix>/fusion/<run>/cloud`` when the scan was accepted,
  then the ``RegistrationReport`` on ``<prefix>/fusion/<run>/registration`` for every scan;
* subscribes ``<prefix>/planner/*/result`` and forgets a run's model when its result arrives.

A malformed scan or a core failure (``ValueError``) is reported on ``<prefix>/fusion/error``
by the transport layer and the service carries on; the run's model is left as it was.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import OrderedDict

from common.messages import RunResult, Scan, now
from services.runtime.service import ServiceContext, service_main

__all__ = ["main", "setup", "RunStates"]


class RunStates:
    """``run_id -> FusionState``, the oldest forgotten beyond ``capacity`` runs."""

    def __init__(self, capacity: int = 16):
        if capacity < 1:
            raise ValueError(f"--max-runs: expected at least 1, got {capacity}")
        self.capacity = capacity
        self._states: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, run_id: str):
        with self._lock:
            return self._states.get(run_id)

    def put(self, run_id: str, state) -> None:
        with self._lock:
            self._states[run_id] = state
            self._states.move_to_end(run_id)
            while len(self._states) > self.capacity:
                self._states.popitem(last=False)

    def forget(self, run_id: str) -> bool:
        with self._lock:
            return self._states.pop(run_id, None) is not None

    def __len__(self) -> int:
        with self._lock:
            return len(self._states)


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("fusion")
    g.add_argument("--max-runs", type=int, default=16,
                   help="models kept at once; the oldest run is forgotten beyond (16)")


def setup(ctx: ServiceContext) -> None:
    from services.fusion.fusion import fuse_scan
    from services.planner.pipeline import PerceptionParams

    params = PerceptionParams().registration
    states = RunStates(ctx.args.max_runs)

    def on_scan(scan: Scan) -> None:
        t0 = time.perf_counter()
        state, report = fuse_scan(states.get(scan.run_id), scan, params)
        if report.accepted:
            states.put(scan.run_id, state)
            ctx.publish(ctx.keys.fused_cloud(scan.run_id),
                        state.to_message(scan.run_id, scan.object, report, stamp=now()))
        ctx.publish(ctx.keys.registration(scan.run_id), report)
        ctx.log.debug("run %s view %d: %s (%s) in %.1f ms", scan.run_id, scan.view_id,
                      "accepted" if report.accepted else "rejected", report.rule,
                      1e3 * (time.perf_counter() - t0))

    def on_result(result: RunResult) -> None:
        if states.forget(result.run_id):
            ctx.log.debug("run %s ended; model forgotten", result.run_id)

    ctx.subscribe(ctx.keys.scans(), on_scan, Scan)
    ctx.subscribe(ctx.keys.result(), on_result, RunResult)


main = service_main("fusion", setup, add_args=add_args,
                    description="Register and fuse published scans; publish the fused cloud "
                                "and a registration report per scan.")

if __name__ == "__main__":
    raise SystemExit(main())
