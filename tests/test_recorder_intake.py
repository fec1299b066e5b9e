"""The recorder's intake: zenoh's callback only queues, a worker at the lowest priority draws.

Real zenoh sessions through a router on loopback (tests/helpers_zenoh.py); the handler stands
in for drawing (a slow one), so the test can tell the intake from the drawing.
"""

from __future__ import annotations

import os
import threading
import time
import types

import pytest

from common import messages as m
from common.transport import publish
from services.recorder.main import _KeyedSubscription
from tests.helpers_zenoh import router_with_clients, wait_until

pytestmark = pytest.mark.integration

KEY = "nbvtest/intake/**"


def _ctx(session):
    return types.SimpleNamespace(session=session, name="recorder", error_key="nbvtest/error")


def _report(i: int) -> m.ErrorReport:
    return m.ErrorReport(service="test", key=f"k{i}", error=f"message {i}", stamp=m.now(),
                         outcome="failed", views=[])


class _Slow:
    """A handler that takes ``delay_s`` per message and keeps their order."""

    def __init__(self, delay_s: float):
        self.delay_s, self.seen, self.threads = delay_s, [], set()
        self.release = threading.Event()

    def __call__(self, key, msg):
        self.release.wait(10.0)
        time.sleep(self.delay_s)
        self.threads.add(threading.get_native_id())
        self.seen.append(msg.error)


def test_intake_queues_while_the_drawing_is_held_and_nothing_is_lost():
    with router_with_clients(2) as (_, (pub, rec)):
        handler = _Slow(0.01)
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=False, nice=0)
        try:
            time.sleep(0.3)  # the subscription reaches the router
            for i in range(30):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            # The drawing is held on the first: the other 29 still arrive (zenoh's threads
            # never wait for the drawing).
            wait_until(lambda: sub.pending() == 29, 10.0, what="29 samples queued")
            assert handler.seen == []
            handler.release.set()
            wait_until(lambda: sub.counts["handled"] == 30, 10.0, what="30 samples drawn")
            assert handler.seen == [f"message {i}" for i in range(30)]
            assert sub.counts["received"] == 30 and sub.pending() == 0
        finally:
            sub.close()


def test_a_full_queue_holds_the_intake_back_without_dropping():
    with router_with_clients(2) as (_, (pub, rec)):
        handler = _Slow(0.005)
        handler.release.set()
        one = len(__import__("common.codec", fromlist=["encode"]).encode(_report(0)))
        # Room for about two samples: the callback waits for the worker past that.
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, max_bytes=2 * one + 8, idle=False)
        try:
            time.sleep(0.3)
            for i in range(25):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            wait_until(lambda: sub.counts["handled"] == 25, 15.0, what="25 samples drawn")
            assert handler.seen == [f"message {i}" for i in range(25)]
        finally:
            sub.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_the_drawing_runs_in_sched_idle_and_the_intake_does_not():
    with router_with_clients(2) as (_, (pub, rec)):
        handler = _Slow(0.0)
        handler.release.set()
        intake = set()
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=True)
        original = sub._intake

        def spy(sample):
            intake.add(threading.get_native_id())
            original(sample)

        sub._sub.undeclare()
        sub._sub = rec.declare_subscriber(KEY, spy)
        try:
            assert sub.priority == "idle"
            time.sleep(0.3)
            for i in range(3):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            wait_until(lambda: sub.counts["handled"] == 3, 10.0, what="3 samples drawn")
            (worker,) = handler.threads
            assert worker == sub._thread.native_id
            assert os.sched_getscheduler(worker) == os.SCHED_IDLE
            assert intake and all(os.sched_getscheduler(t) != os.SCHED_IDLE for t in intake)
        finally:
            sub.close()


def test_close_draws_what_was_received_before_it():
    with router_with_clients(2) as (_, (pub, rec)):
        handler = _Slow(0.02)
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=False)
        time.sleep(0.3)
        for i in range(10):
            publish(pub, f"nbvtest/intake/{i}", _report(i))
        wait_until(lambda: sub.pending() == 9, 10.0, what="9 samples queued (one drawing)")
        handler.release.set()
        sub.close(timeout_s=5.0)
        assert handler.seen == [f"message {i}" for i in range(10)]


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_a_drawing_that_falls_behind_leaves_sched_idle_until_it_has_caught_up():
    from common.codec import encode

    with router_with_clients(2) as (_, (pub, rec)):
        policies = []

        class Noting(_Slow):
            def __call__(self, key, msg):
                super().__call__(key, msg)
                policies.append(os.sched_getscheduler(0))

        handler = Noting(0.0)
        one = len(encode(_report(0)))
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=True, nice=5,
                                 behind_bytes=3 * one, behind_s=60.0)
        try:
            time.sleep(0.3)
            for i in range(10):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            wait_until(lambda: sub.pending() == 9, 10.0, what="9 samples queued")
            handler.release.set()
            wait_until(lambda: sub.counts["handled"] == 10, 10.0, what="10 samples drawn")
            assert sub.catch_ups == 1
            # drawn at SCHED_OTHER (nice 5) while more than three samples waited
            assert policies[1] == os.SCHED_OTHER
            publish(pub, "nbvtest/intake/last", _report(10))
            wait_until(lambda: sub.counts["handled"] == 11, 10.0, what="the 11th drawn")
            assert policies[-1] == os.SCHED_IDLE and sub.priority == "idle"
            assert handler.seen == [f"message {i}" for i in range(11)]
        finally:
            sub.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_a_starved_drawing_is_lifted_by_the_watchdog_without_running_first():
    # A drawing that cannot run (here: held in its handler, as SCHED_IDLE on a busy host
    # holds it off the cores) is moved out of SCHED_IDLE once a sample has waited behind_s.
    with router_with_clients(2) as (_, (pub, rec)):
        started = []

        class Starting(_Slow):
            """Starts a thread while lifted, as a new recording starts Rerun's threads."""

            def __call__(self, key, msg):
                super().__call__(key, msg)
                if len(self.seen) == 2:
                    t = threading.Thread(target=time.sleep, args=(30,), daemon=True)
                    t.start()
                    started.append(t.native_id)

        handler = Starting(0.0)
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=True, nice=5, behind_s=0.3)
        try:
            time.sleep(0.3)
            for i in range(4):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            wait_until(lambda: sub.pending() == 3, 10.0, what="3 samples queued")
            wait_until(lambda: sub.catch_ups == 1, 5.0, what="the watchdog's catch-up")
            assert os.sched_getscheduler(sub._thread.native_id) == os.SCHED_OTHER
            assert os.getpriority(os.PRIO_PROCESS, sub._thread.native_id) == 5
            assert handler.seen == []  # lifted while the drawing had not run at all
            handler.release.set()
            wait_until(lambda: sub.counts["handled"] == 4, 10.0, what="4 samples drawn")
            wait_until(lambda: sub.priority == "idle", 5.0, what="back to idle")
            assert handler.seen == [f"message {i}" for i in range(4)]
            # the thread the drawing started while lifted went back to idle with it
            assert os.sched_getscheduler(started[0]) == os.SCHED_IDLE
            publish(pub, "nbvtest/intake/last", _report(4))
            wait_until(lambda: sub.counts["handled"] == 5, 10.0, what="the 5th drawn")
            assert os.sched_getscheduler(sub._thread.native_id) == os.SCHED_IDLE
        finally:
            sub.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_going_back_to_idle_leaves_other_threads_alone_at_nice_0():
    # --nice 0: the lifted drawing still runs at nice 1, so a thread someone else started
    # meanwhile (nice 0, normal policy) is not taken for one of the drawing's
    with router_with_clients(2) as (_, (pub, rec)):
        handler = _Slow(0.0)
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=True, nice=0, behind_s=0.3)
        other = threading.Thread(target=time.sleep, args=(30,), daemon=True)
        other.start()
        try:
            time.sleep(0.3)
            for i in range(3):
                publish(pub, f"nbvtest/intake/{i}", _report(i))
            wait_until(lambda: sub.catch_ups == 1, 5.0, what="the watchdog's catch-up")
            assert os.getpriority(os.PRIO_PROCESS, sub._thread.native_id) == 1
            handler.release.set()
            wait_until(lambda: sub.counts["handled"] == 3, 10.0, what="3 samples drawn")
            wait_until(lambda: sub.priority == "idle", 5.0, what="back to idle")
            assert os.sched_getscheduler(sub._thread.native_id) == os.SCHED_IDLE
            assert os.sched_getscheduler(other.native_id) == os.SCHED_OTHER
        finally:
            sub.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_close_lifts_an_idle_drawing_for_good():
    # a stopping recorder has the supervisor's grace period, not the cores' idle time: its
    # drawing (and the Rerun threads it started) leave SCHED_IDLE at close and stay out
    with router_with_clients(2) as (_, (pub, rec)):
        entered = threading.Event()

        class Held(_Slow):
            def __call__(self, key, msg):
                entered.set()
                super().__call__(key, msg)

        handler = Held(0.0)
        sub = _KeyedSubscription(_ctx(rec), KEY, handler, idle=True, nice=5, behind_s=60.0)
        worker = sub._thread.native_id
        assert os.sched_getscheduler(worker) == os.SCHED_IDLE and sub.priority == "idle"
        time.sleep(0.3)
        publish(pub, "nbvtest/intake/0", _report(0))
        assert entered.wait(10.0), "the drawing never took the sample"
        closer = threading.Thread(target=sub.close, kwargs={"timeout_s": 5.0})
        closer.start()
        wait_until(lambda: sub.priority.startswith("nice"), 5.0, what="the drawing lifted")
        assert os.sched_getscheduler(worker) == os.SCHED_OTHER
        handler.release.set()
        closer.join(10.0)
        assert not closer.is_alive() and handler.seen == ["message 0"]
        assert sub.priority.startswith("nice") and not sub._thread.is_alive()
        assert sub.catch_ups == 0  # stopping is not falling behind
