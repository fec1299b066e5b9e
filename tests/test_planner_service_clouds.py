"""The planner service's fused-cloud input (issue 11): a model-strategy run pairs fusion's
cloud with the grasps of the same views, whichever arrives first, in a bounded cache; a seed
run does not subscribe to clouds. Real Zenoh: a router in this process and client sessions
on a free loopback port (multicast off)."""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np
import pytest
from helpers_zenoh import wait_subscribed, wait_until

from common.keys import KeySpace
from common.messages import FusedCloud, RunRequest
from common.service import ServiceContext
from common.transport import publish
from services.planner.main import CLOUDS_KEPT, RunFailed, _Inbox, _Runs

pytestmark = pytest.mark.integration

K = KeySpace("clouds")


def context(session) -> ServiceContext:
    return ServiceContext("planner", "test", "0", session, K, argparse.Namespace(),
                          logging.getLogger("test-planner"), threading.Event())


def cloud(run_id: str, views, n: int = 5) -> FusedCloud:
    rng = np.random.default_rng(len(views))
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    return FusedCloud(run_id, "block", list(views), rng.normal(size=(n, 3)) * 0.01, d)


def test_the_cloud_of_the_step_is_found_before_or_after_its_grasps(client_pair):
    planner, fusion = client_pair
    inbox = _Inbox(context(planner), "r1", clouds=True)
    try:
        wait_subscribed(fusion, [K.fused_cloud("r1")], 10)
        # fusion publishes the cloud before the report (and so before the grasps): waiting
        publish(fusion, K.fused_cloud("r1"), cloud("r1", [1]))
        wait_until(lambda: (1,) in inbox.clouds, 10, what="the first cloud cached")
        got = inbox.take_cloud([1], timeout_s=10)
        assert got.views == [1] and got.points.shape == (5, 3)
        # ... or after them (another fusion worker, a re-sent step): the wait finds it
        timer = threading.Timer(0.3, publish, (fusion, K.fused_cloud("r1"), cloud("r1", [1, 9])))
        timer.start()
        t0 = time.monotonic()
        got = inbox.take_cloud([1, 9], timeout_s=20)
        assert got.views == [1, 9] and time.monotonic() - t0 >= 0.25
        # a cloud of other views (stale, or the same views fused in another order) is not it
        publish(fusion, K.fused_cloud("r1"), cloud("r1", [9, 1]))
        with pytest.raises(RunFailed, match=r"fusion did not publish the fused cloud of views "
                                             r"\[1, 9, 4\] on clouds/fusion/r1/cloud within "
                                             r"0.5 s"):
            inbox.take_cloud([1, 9, 4], timeout_s=0.5)
    finally:
        inbox.close()


def test_clouds_nobody_asks_for_are_bounded(client_pair):
    planner, fusion = client_pair
    inbox = _Inbox(context(planner), "r2", clouds=True)
    try:
        wait_subscribed(fusion, [K.fused_cloud("r2")], 10)
        n = CLOUDS_KEPT + 3
        for k in range(n):
            publish(fusion, K.fused_cloud("r2"), cloud("r2", list(range(1, k + 2))))
        last = tuple(range(1, n + 1))
        wait_until(lambda: last in inbox.clouds, 10, what="the last cloud cached")
        assert len(inbox.clouds) == CLOUDS_KEPT  # the oldest were forgotten
        assert (1,) not in inbox.clouds
        assert inbox.take_cloud(list(last), timeout_s=5).views == list(last)
        # another run's cloud is not this run's
        publish(fusion, K.fused_cloud("other"), cloud("other", [1, 2, 3, 4, 5, 6, 7, 8]))
        time.sleep(0.3)
        assert all(c.run_id == "r2" for c in inbox.clouds._items.values())
    finally:
        inbox.close()


def test_a_seed_run_does_not_subscribe_to_clouds(client_pair):
    planner, _ = client_pair
    ctx = context(planner)
    inbox = _Inbox(ctx, "r3")
    try:
        assert inbox.clouds is None and FusedCloud not in inbox.keys
        assert K.fused_cloud() not in ctx.input_counts()
    finally:
        inbox.close()
    inbox = _Inbox(ctx, "r4", clouds=True)
    try:
        assert K.fused_cloud() in ctx.input_counts()
    finally:
        inbox.close()


def test_the_planner_service_accepts_every_strategy_and_names_them_for_a_bad_one():
    for name in ("seed", "random", "ig", "antipodal"):
        runs = _Runs()
        assert runs.accept(RunRequest(f"r-{name}", strategy=name)).run_id == f"r-{name}"
        assert runs.pending.get_nowait().strategy == name
    runs = _Runs()
    with pytest.raises(ValueError, match=r"strategy: expected one of seed, random, ig, "
                                         r"antipodal .*got 'nope'"):
        runs.accept(RunRequest("r-nope", strategy="nope"))
