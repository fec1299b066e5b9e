"""``nbv serve grasp``: grasping patches and ranked two-finger grasps on every fused cloud.

* subscribes ``<prefix>/fusion/*/cloud`` (``FusedCloud``) and runs
  :func:`services.perception.pipeline.grasp_stage` on its points and view directions (the call
  the in-process loop makes);
* publishes ``Patches`` on ``<prefix>/grasp/<run>/patches``, then ``GraspSet`` on
  ``<prefix>/grasp/<run>/grasps``, both built by ``patches_message`` / ``grasp_set_message``.

Several grasp services form a pool (:mod:`common.pool`): each cloud is answered by the one
instance that owns its run; a survivor taking over a dead owner's run answers from the run
log what was answered before. A run's ``RunResult`` ends its ownership and its cached answers.

A cloud the cores refuse (``ValueError``) is reported on ``<prefix>/grasp/error`` and the
service carries on. A cloud of views already answered is answered again from memory or, after
a restart, from ``--run-log DIR/<run>/grasp.log`` (docs/reliability.md, section 2).
"""

from __future__ import annotations

import argparse

from common.messages import FusedCloud, RunResult
from common.params_cli import perception_params_from_args
from common.service import MAX_RUNS, ServiceContext, service_main
from services.grasp.interface import DECLARATION

__all__ = ["main", "setup", "Answers"]


def add_args(parser: argparse.ArgumentParser) -> None:
    from common.params_cli import add_perception_args
    add_perception_args(parser)
    from common.runlog import add_run_log_arg
    add_run_log_arg(parser.add_argument_group("crash safety"))


class Answers:
    """``(Patches, GraspSet)`` already computed, by run and fused views.

    A cloud that arrives again (fusion answering a retried step) gets the same answer without
    recomputing; with a run log the answers are in ``<run_log>/<run_id>/grasp.log``, read the
    first time a run is seen, so a restarted grasp service answers its old clouds the same.
    """

    def __init__(self, root=None, max_runs: int = MAX_RUNS, worker: str = ""):
        from common.cache import BoundedCache

        self.root, self.max_runs, self.worker = root, max_runs, worker
        self._runs = BoundedCache(max_runs, "--max-runs")

    def _log(self, run_id: str):
        from common.runlog import RunLog
        return None if self.root is None else RunLog(self.root, run_id, "grasp")

    def _run(self, run_id: str) -> dict:
        def from_log() -> dict:
            log = self._log(run_id)
            if log is not None:
                log.repair()  # its last writer (a dead pool member) may have died mid-write
            records = log.records() if log is not None and log.exists() else []
            return {tuple(r.data["views"]): (r.msgs["patches"], r.msgs["grasps"])
                    for r in records if r.kind == "grasps"}

        return self._runs.get_or_put(run_id, from_log)

    def get(self, run_id: str, views) -> tuple | None:
        return self._run(run_id).get(tuple(int(v) for v in views))

    def forget(self, run_id: str) -> None:
        self._runs.pop(run_id)

    def put(self, run_id: str, views, patches, grasp_set) -> None:
        views = [int(v) for v in views]
        log = self._log(run_id)
        if log is not None:
            log.append("grasps", {"views": views, "worker": self.worker}, patches=patches,
                       grasps=grasp_set)
        self._run(run_id)[tuple(views)] = (patches, grasp_set)


def setup(ctx: ServiceContext) -> None:
    from common.pool import Pool
    from common.runlog import default_root
    from services.grasp.stage import grasp_set_message, grasp_stage, patches_message

    params = perception_params_from_args(ctx.args)
    answers = Answers(default_root(ctx.args.run_log), worker=ctx.instance)
    pool = Pool(ctx.session, ctx.keys, ctx.name, ctx.instance, logger=ctx.log)
    ctx.on_close(pool.close)
    from common.cache import BoundedCache
    ended = BoundedCache(4096, "ended runs")  # a late cloud of one is stale (see fusion)

    def on_cloud(cloud: FusedCloud) -> None:
        if cloud.points.shape[0] == 0:  # fusion never publishes one: junk, not a model
            raise ValueError("FusedCloud.points: expected a fused model of at least one "
                             "point, got 0 points")
        if cloud.run_id in ended:
            ctx.log.info("run %s, views %s: the run has ended; ignoring a late cloud",
                         cloud.run_id, cloud.views)
            return
        if not pool.owns(cloud.run_id):
            ctx.log.debug("run %s, views %s: another grasp service owns the run (%s)",
                          cloud.run_id, cloud.views, pool.owner(cloud.run_id))
            return
        done = answers.get(cloud.run_id, cloud.views)
        if done is not None:
            ctx.log.info("run %s, views %s: seen before; answering again", cloud.run_id,
                         cloud.views)
            ctx.publish(ctx.keys.patches(cloud.run_id), done[0])
            ctx.publish(ctx.keys.grasps(cloud.run_id), done[1])
            return
        patches, evaluation, timings = grasp_stage(cloud.points, cloud.view_dirs, params)
        n_views = len(cloud.views)
        patches_msg = patches_message(cloud.run_id, n_views, patches)
        grasps_msg = grasp_set_message(cloud.run_id, n_views, cloud.points.shape[0],
                                       patches.centres.shape[0], evaluation, params.top_k)
        ctx.publish(ctx.keys.patches(cloud.run_id), patches_msg)
        ctx.publish(ctx.keys.grasps(cloud.run_id), grasps_msg)
        # Logged after publishing, off the planner's path: a crash in between loses nothing
        # (the planner re-sends the step and the stage, deterministic, answers the same).
        answers.put(cloud.run_id, cloud.views, patches_msg, grasps_msg)
        ctx.log.debug("run %s, %d views: %d patches, %d force-closure grasps (%s)",
                      cloud.run_id, n_views, patches.centres.shape[0],
                      evaluation.force_closure,
                      ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))

    def on_result(result: RunResult) -> None:
        ended.put(result.run_id, True)
        answers.forget(result.run_id)
        pool.release(result.run_id)

    def mine(key: str) -> bool:  # before decoding: the run id is the key's
        run_id = ctx.keys.run_of(key)
        return run_id is None or (run_id not in ended and pool.owns(run_id))

    ctx.subscribe_declared(DECLARATION, {"fused_cloud": on_cloud, "result": on_result},
                           key_filters={"fused_cloud": mine})


main = service_main("grasp", setup, add_args=add_args,
                    description="Find grasping patches and rank two-finger grasps on each "
                                "fused cloud.")

if __name__ == "__main__":
    raise SystemExit(main())
