"""``nbv serve grasp``: grasping patches and ranked two-finger grasps on every fused cloud.

* subscribes ``<prefix>/fusion/*/cloud`` (``FusedCloud``) and runs
  :func:`services.planner.pipeline.grasp_stage` on its points and view directions (the call
  the in-process loop makes);
* publishes ``Patches`` on ``<prefix>/grasp/<run>/patches``, then ``GraspSet`` on
  ``<prefix>/grasp/<run>/grasps``, both built by ``patches_message`` / ``grasp_set_message``.

A cloud the cores refuse (``ValueError``) is reported on ``<prefix>/grasp/error`` and the
service carries on.
"""

from __future__ import annotations

import argparse
import dataclasses

from common.messages import FusedCloud
from services.runtime.service import ServiceContext, service_main

__all__ = ["main", "setup", "perception_from_args"]


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("grasp")
    g.add_argument("--mu", type=float, default=None,
                   help="friction coefficient (default: services.grasp.grasps.GraspParams)")
    g.add_argument("--top-k", type=int, default=10, help="grasps kept per GraspSet (10)")


def perception_from_args(args: argparse.Namespace):
    """The :class:`PerceptionParams` the grasp stage runs with (defaults unless flagged)."""
    from services.planner.pipeline import PerceptionParams

    base = PerceptionParams()
    if args.top_k < 1:
        raise ValueError(f"--top-k: expected at least 1, got {args.top_k}")
    grasps = base.grasps if args.mu is None else dataclasses.replace(base.grasps, mu=args.mu)
    return dataclasses.replace(base, grasps=grasps, top_k=args.top_k)


def setup(ctx: ServiceContext) -> None:
    from services.planner.pipeline import grasp_set_message, grasp_stage, patches_message

    params = perception_from_args(ctx.args)

    def on_cloud(cloud: FusedCloud) -> None:
        patches, evaluation, timings = grasp_stage(cloud.points, cloud.view_dirs, params)
        n_views = len(cloud.views)
        ctx.publish(ctx.keys.patches(cloud.run_id),
                    patches_message(cloud.run_id, n_views, patches))
        ctx.publish(ctx.keys.grasps(cloud.run_id),
                    grasp_set_message(cloud.run_id, n_views, cloud.points.shape[0],
                                      patches.centres.shape[0], evaluation, params.top_k))
        ctx.log.debug("run %s, %d views: %d patches, %d force-closure grasps (%s)",
                      cloud.run_id, n_views, patches.centres.shape[0],
                      evaluation.force_closure,
                      ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))

    ctx.subscribe(ctx.keys.fused_cloud(), on_cloud, FusedCloud)


main = service_main("grasp", setup, add_args=add_args,
                    description="Find grasping patches and rank two-finger grasps on each "
                                "fused cloud.")

if __name__ == "__main__":
    raise SystemExit(main())
