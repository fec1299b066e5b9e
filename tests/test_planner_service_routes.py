"""The planner service's shared inputs (issue 14, transport cost): one subscription per
declared input for all its runs, declared once, each sample handed to the inbox of the run its
key names; nothing of another run is decoded or counted. Real Zenoh: a router in this process
and client sessions on a free loopback port (multicast off)."""

from __future__ import annotations

import argparse
import logging
import threading

import numpy as np
import pytest
from helpers_zenoh import router_with_clients, wait_subscribed, wait_until

from common.keys import KeySpace
from common.messages import ErrorReport, GraspSet, RegistrationReport, now
from common.service import ServiceContext
from common.transport import Dispatcher, publish
from services.planner.main import RunFailed, Shared, _Inbox, _Routes

pytestmark = pytest.mark.integration

K = KeySpace("routes")


@pytest.fixture
def planner():
    with router_with_clients(2) as (_, (session, pipeline)):
        ctx = ServiceContext("planner", "test", "0", session, K, argparse.Namespace(),
                             logging.getLogger("test-planner"), threading.Event())
        dispatcher = Dispatcher("test planner inputs")
        routes = _Routes(ctx, dispatcher)
        try:
            yield ctx, Shared(None, None, dispatcher, routes), pipeline
        finally:
            ctx.close()
            dispatcher.close()


def report(view_id: int) -> RegistrationReport:
    return RegistrationReport(view_id, True, "ok", "test", 10, 10, 0.1, 1.0, np.eye(4))


def received(ctx, key: str) -> int:
    return ctx.input_counts().get(key, {}).get("received", 0)


def test_runs_share_the_subscriptions_and_each_gets_only_its_own_samples(planner):
    ctx, shared, pipeline = planner
    subs_before = len(ctx._subscriptions)
    a, b = _Inbox(ctx, "ra", shared=shared), _Inbox(ctx, "rb", shared=shared)
    try:
        assert not a._subs and not b._subs  # no subscription of their own
        assert len(ctx._subscriptions) == subs_before
        assert shared.routes.runs() == ["ra", "rb"]
        assert {"ra", "rb"} <= set(ctx.current_runs())  # nbv status shows them
        wait_subscribed(pipeline, [K.registration("ra"), K.grasps("rb")], 10)
        publish(pipeline, K.registration("gone"), report(7))  # no inbox: dropped undecoded
        publish(pipeline, K.registration("rb"), report(2))
        publish(pipeline, K.registration("ra"), report(1))
        assert a.take(RegistrationReport, "fusion", "a report", 10).view_id == 1
        assert b.take(RegistrationReport, "fusion", "a report", 10).view_id == 2
        wait_until(lambda: received(ctx, K.registration()) == 2, 10, what="two counted")
        assert a.queues[RegistrationReport].empty() and b.queues[RegistrationReport].empty()
        assert a.queues[GraspSet].empty()
        # an error about a's step ends a, not b (every inbox sees it, keeps its own)
        a.expect(1, 1)
        b.expect(2, 1)
        publish(pipeline, K.error("fusion"),
                ErrorReport("fusion", K.scan("ra", 1), "boom", now(), "failed", [1]))

        def a_failed():
            try:
                a.check()
            except RunFailed as exc:
                return str(exc)
            return None

        text = wait_until(a_failed, 10, what="run a to fail")
        assert text == f"fusion failed on {K.scan('ra', 1)}: boom"
        b.check()  # not b's
    finally:
        a.close()
        b.close()
    assert shared.routes.runs() == []
    n = received(ctx, K.registration())
    publish(pipeline, K.registration("ra"), report(1))  # ended: dropped, not counted
    c = _Inbox(ctx, "rc", shared=shared)  # a later run is fed through the same subscription
    try:
        publish(pipeline, K.registration("rc"), report(3))
        assert c.take(RegistrationReport, "fusion", "a report", 10).view_id == 3
        assert received(ctx, K.registration()) == n + 1
    finally:
        c.close()


def test_junk_on_a_live_runs_key_is_counted_and_reported_and_the_run_waits_on(planner):
    ctx, shared, pipeline = planner
    a = _Inbox(ctx, "rj", shared=shared)
    try:
        wait_subscribed(pipeline, [K.patches("rj")], 10)
        pipeline.put(K.patches("rj"), b"\x00 not msgpack")
        wait_until(lambda: ctx.input_counts().get(K.patches(), {}).get("rejected") == 1, 10,
                   what="the junk sample counted as rejected")
        a.check()  # a rejected sample is anyone's junk: the run goes on
        with pytest.raises(RunFailed, match=r"grasp did not publish patches on "
                                            r"routes/grasp/rj/patches within 0.3 s"):
            a.take(next(t for t in a.queues if t.__name__ == "Patches"), "grasp", "patches",
                   0.3)
    finally:
        a.close()
