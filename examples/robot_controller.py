"""A robot controller's side of nbv-grasp: listen for grasps, turn them into gripper poses.

Run it next to the services (``nbv up`` or ``nbv demo --listen tcp/127.0.0.1:7447``)::

    python examples/robot_controller.py --connect tcp/127.0.0.1:7447

It subscribes to two keys (``docs/messages.md``):

* ``nbv/planner/<run>/best`` (``Grasp``): the best grasp so far, each time it improves; a
  robot could start moving towards it;
* ``nbv/planner/<run>/result`` (``RunResult``): the final answer; the robot grasps, and
  keeps listening for the next run (Ctrl-C stops it, exit 0). ``--once`` exits after the
  first result instead (code 0 when a grasp was found, 1 when not).

Started before the router it waits for it (``--wait-router S``, 30 s by default), then exits
1 naming the endpoints, like a ROS 2 node waiting for discovery.

Replace ``move_gripper`` with your robot's motion call. Units are metres, world frame (z up,
table at z = 0).
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading

from common.grasp_pose import RunGrasps, gripper_pose
from common.keys import KeySpace
from common.messages import Grasp, RunResult
from common.transport import TransportError, open_session, subscribe
from common.zenoh_config import add_connection_args, add_wait_router_arg, config_from_args

#: The subscription's thread ("improved") and the main thread (the final result) both print:
#: one line at a time, or two lines can interleave.
_OUT = threading.Lock()


def say(text: str) -> None:
    with _OUT:
        print(text, flush=True)


def move_gripper(grasp: Grasp, final: bool) -> None:
    """Where a real controller would command the arm; here we print the target pose."""
    pose = gripper_pose(grasp)  # position, approach, closing (unit vectors), width, T_world_gripper
    x, y, z = (1e3 * c for c in pose["position"])
    say(f"{'FINAL' if final else 'improved'} grasp, quality {grasp.quality:.3f}: "
        f"position ({x:.1f}, {y:.1f}, {z:.1f}) mm, "
        f"approach {[round(c, 3) for c in pose['approach']]}, "
        f"closing {[round(c, 3) for c in pose['closing']]}, "
        f"open to {1e3 * pose['width']:.1f} mm")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_connection_args(parser)  # --connect, --listen, --mode, ... (loopback router by default)
    add_wait_router_arg(parser)  # --wait-router S: wait for a router that is not up yet
    parser.add_argument("--prefix", default="nbv")
    parser.add_argument("--run", default="*", help="one run id, or any run (default)")
    parser.add_argument("--once", action="store_true",
                        help="exit after the first final result instead of listening on")
    args = parser.parse_args(argv)
    keys = KeySpace(args.prefix)

    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops it like Ctrl-C
    results: queue.Queue = queue.Queue()
    runs = RunGrasps()  # shows a run's last improvement before its final grasp

    def on_best(grasp: Grasp, key: str) -> None:
        # an improvement that arrives after its run's final result is stale: not moved to
        runs.improved(keys.run_of(key) or "?", grasp.quality,
                      lambda: move_gripper(grasp, final=False))

    try:
        with open_session(config_from_args(args), wait_connected_s=10.0,
                          wait_router_s=args.wait_router,
                          on_wait=lambda text: print(text, file=sys.stderr, flush=True)) \
                as session, \
                subscribe(session, keys.best_grasp(args.run), on_best, Grasp, with_key=True), \
                subscribe(session, keys.result(args.run), results.put, RunResult):
            print(f"waiting for grasps on {keys.best_grasp(args.run)}", file=sys.stderr,
                  flush=True)
            while True:
                result = results.get()  # blocks until the planner publishes a final result
                runs.finish(result.run_id, None if result.grasp is None else result.grasp.quality)
                if result.grasp is None:
                    say(f"run {result.run_id}: no grasp ({result.reason})")
                else:
                    move_gripper(result.grasp, final=True)
                if args.once:
                    return 0 if result.success else 1
    except KeyboardInterrupt:
        return 130 if args.once else 0
    except TransportError as exc:  # no router within --wait-router, or a link that failed
        print(f"robot_controller: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
