"""``nbv serve fusion``: register and fuse every published scan, one model per run.

* subscribes ``<prefix>/scan/*/*`` (``Scan``), runs :func:`services.fusion.fusion.fuse_scan`
  on the run's :class:`FusionState` (the same call :func:`services.perception.pipeline.perceive`
  makes in process);
* publishes the ``FusedCloud`` on ``<prefix>/fusion/<run>/cloud`` when the scan was accepted,
  then the ``RegistrationReport`` on ``<prefix>/fusion/<run>/registration`` for every scan;
* subscribes ``<prefix>/planner/*/result`` and forgets a run's model when its result arrives.

Several fusion services form a pool (:mod:`common.pool`): each scan is fused by the one
instance that owns its run (rendezvous hashing over the live instances, sticky once claimed);
the others skip it. When the owner dies, the survivor that takes the run over rebuilds its
model from the run log (``--run-log``, a directory every instance can read) when the planner
re-sends the step.

A malformed scan or a core failure (``ValueError``) is reported on ``<prefix>/fusion/error``
by the transport layer and the service carries on; the run's model is left as it was.

A scan of a view already fused in the run (the planner re-sending a step) is answered with the
same report, and the cloud when it is the last view, not fused twice. With ``--run-log DIR``
every scan and report goes to ``DIR/<run>/fusion.log``; a restarted fusion re-fuses a run's
logged scans the first time it hears of the run (docs/reliability.md, section 2).
"""

from __future__ import annotations

import argparse
import time

from common.cache import BoundedCache
from common.messages import RunResult, Scan, now
from common.service import MAX_RUNS, ServiceContext, service_main
from services.fusion.interface import DECLARATION

__all__ = ["main", "setup", "RunStates", "RunModel", "ENDED_RUNS"]

#: Ended run ids remembered, so a late (re-sent) scan of one is ignored.
ENDED_RUNS = 4096


class RunStates:
    """``run_id -> FusionState``, the oldest forgotten beyond ``capacity`` runs."""

    def __init__(self, capacity: int = MAX_RUNS):
        self._states = BoundedCache(capacity, "--max-runs")
        self.capacity = capacity

    def get(self, run_id: str):
        return self._states.get(run_id)

    def put(self, run_id: str, state) -> None:
        self._states.put(run_id, state)

    def forget(self, run_id: str) -> bool:
        return self._states.pop(run_id) is not None

    def __len__(self) -> int:
        return len(self._states)


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("fusion")
    g.add_argument("--max-runs", type=int, default=MAX_RUNS,
                   help=f"models kept at once; the oldest run is forgotten beyond ({MAX_RUNS})")
    from common.params_cli import add_registration_args
    from common.runlog import add_run_log_arg
    add_registration_args(parser)
    add_run_log_arg(parser.add_argument_group("crash safety"))


class RunModel:
    """One run's model plus the report of every scan it was given (by view), so a scan that
    arrives again (the planner retrying a step) is answered again, not fused twice."""

    def __init__(self):
        self.state = None  # services.fusion.fusion.FusionState once a scan was accepted
        self.reports: dict = {}

    @staticmethod
    def view_key(scan: Scan) -> tuple:
        return (int(scan.view_id), float(scan.azimuth_deg), float(scan.elevation_deg))

    def fuse(self, scan: Scan, params):
        from services.fusion.fusion import fuse_scan

        state, report = fuse_scan(self.state, scan, params)
        if report.accepted:
            self.state = state
        self.reports[self.view_key(scan)] = report
        return report

    def cloud_after(self, scan: Scan):
        """``True`` when ``scan`` is the last view fused (its cloud is the current one)."""
        return self.state is not None and self.state.views and \
            self.state.views[-1] == scan.view_id


def setup(ctx: ServiceContext) -> None:
    # The core's imports (open3d and scipy: ~1.4 s) now, before the service says it is ready,
    # not on its first scan: that scan would otherwise outlast a planner's re-send interval.
    import services.fusion.fusion  # noqa: F401
    from common.params_cli import perception_params_from_args
    from common.pool import Pool
    from common.runlog import RunLog, default_root

    params = perception_params_from_args(ctx.args).registration
    pool = Pool(ctx.session, ctx.keys, ctx.name, ctx.instance, logger=ctx.log)
    ctx.on_close(pool.close)
    # Runs whose result came: a scan of theirs still queued (a re-sent step replayed while
    # the run ended; results and scans arrive on two queues) is stale, never a new model.
    ended = BoundedCache(ENDED_RUNS, "ended runs")
    states = RunStates(ctx.args.max_runs)
    root = default_root(ctx.args.run_log)

    def model_of(run_id: str) -> RunModel | None:
        model = states.get(run_id)
        if model is None:
            model = resume(run_id)
            if model is None:
                ended.put(run_id, True)
                return None
            states.put(run_id, model)
        return model

    def resume(run_id: str) -> RunModel | None:
        """Re-fuse the logged scans of a run this process has not seen (after a restart, or
        taking over a dead pool member's run): the cores are deterministic, so the model is
        the one the crashed process held. ``None`` when the log says the run ended."""
        model = RunModel()
        if root is None or not RunLog(root, run_id, "fusion").exists():
            return model
        n = 0
        cut = RunLog(root, run_id, "fusion").repair()  # its last writer may have died mid-write
        if cut:
            ctx.log.warning("run %s: cut a torn record (%d bytes) off the run log", run_id, cut)
        records = RunLog(root, run_id, "fusion").records()
        if records and records[-1].kind == "end":
            return None
        for rec in records:
            if rec.kind == "scan":
                model.fuse(rec.msgs["scan"], params)
                n += 1
        if n:
            ctx.log.info("run %s: resumed from the run log (%d scans re-fused)", run_id, n)
        return model

    def publish_outputs(model: RunModel, scan: Scan, report) -> None:
        if report.accepted and model.cloud_after(scan):
            ctx.publish(ctx.keys.fused_cloud(scan.run_id),
                        model.state.to_message(scan.run_id, scan.object, report, stamp=now()))
        ctx.publish(ctx.keys.registration(scan.run_id), report)

    def on_scan(scan: Scan) -> None:
        if scan.run_id in ended:
            ctx.log.info("run %s view %d: the run has ended; ignoring a late scan",
                         scan.run_id, scan.view_id)
            return
        if not pool.owns(scan.run_id):
            ctx.log.debug("run %s view %d: another fusion owns the run (%s)", scan.run_id,
                          scan.view_id, pool.owner(scan.run_id))
            return
        t0 = time.perf_counter()
        model = model_of(scan.run_id)
        if model is None:
            ctx.log.info("run %s view %d: the run log says the run ended; ignoring a late scan",
                         scan.run_id, scan.view_id)
            return
        done = model.reports.get(RunModel.view_key(scan))
        if done is not None:
            ctx.log.info("run %s view %d: seen before; answering again", scan.run_id,
                         scan.view_id)
            publish_outputs(model, scan, done)
            return
        log = None if root is None else RunLog(root, scan.run_id, "fusion")
        if log is not None:
            log.append("scan", {"view_id": scan.view_id, "worker": ctx.instance}, scan=scan)
        report = model.fuse(scan, params)
        if log is not None:
            log.append("registration", {"view_id": scan.view_id}, report=report)
        publish_outputs(model, scan, report)
        ctx.log.debug("run %s view %d: %s (%s) in %.1f ms", scan.run_id, scan.view_id,
                      "accepted" if report.accepted else "rejected", report.rule,
                      1e3 * (time.perf_counter() - t0))

    def on_result(result: RunResult) -> None:
        ended.put(result.run_id, True)
        if states.forget(result.run_id):
            ctx.log.debug("run %s ended; model forgotten", result.run_id)
        mine = pool.me in pool.holders(result.run_id)
        pool.release(result.run_id)
        log = None if root is None else RunLog(root, result.run_id, "fusion")
        if mine and log is not None and log.exists():
            log.append("end", {"success": result.success})

    def mine(key: str) -> bool:  # before decoding: the run id is the key's
        run_id = ctx.keys.run_of(key)
        return run_id is None or (run_id not in ended and pool.owns(run_id))

    ctx.subscribe_declared(DECLARATION, {"scans": on_scan, "result": on_result},
                           key_filters={"scans": mine})


main = service_main("fusion", setup, add_args=add_args,
                    description="Register and fuse published scans; publish the fused cloud "
                                "and a registration report per scan.")

if __name__ == "__main__":
    raise SystemExit(main())
