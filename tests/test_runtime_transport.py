"""common.transport over a real loopback router (in this process) and client sessions."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from helpers_zenoh import client_config, free_port, loopback, wait_until

from common.codec import encode
from common.keys import KeySpace
from common.messages import ErrorReport, Scan, ScanRequest
from common.transport import (
    AliveWatch,
    Dispatcher,
    NoResponderError,
    Publisher,
    RemoteError,
    RequestTimeoutError,
    ServiceUnavailableError,
    TransportError,
    declare_alive,
    list_alive,
    open_session,
    publish,
    qos_for,
    request,
    serve_queryable,
    subscribe,
    wait_connected,
    wait_for,
)
from common.zenoh_config import make_config

pytestmark = pytest.mark.integration

K = KeySpace("t")


@pytest.fixture(scope="module")
def endpoint():
    ep = loopback(free_port())
    with open_session(make_config(mode="router", listen=[ep])):
        yield ep


@pytest.fixture(scope="module")
def pair(endpoint):
    """Two client sessions through the router: (a, b)."""
    with open_session(client_config(endpoint), wait_connected_s=5) as a, \
            open_session(client_config(endpoint), wait_connected_s=5) as b:
        yield a, b


def scan(n=5, view_id=3) -> Scan:
    rng = np.random.default_rng(view_id)
    return Scan("r1", "block", view_id, 45.0, 30.0, rng.normal(size=(n, 3)), np.eye(4),
                np.array([0.0, 0.0, 1.0]), stamp=1.5)


def req(view_id=1) -> ScanRequest:
    return ScanRequest("r1", "block", view_id, 90.0, 45.0, request_id=f"q{view_id}")


def settle(seconds=0.3):
    """Declarations need a moment to reach the router and come back."""
    time.sleep(seconds)


def test_publisher_to_wildcard_subscriber_keeps_arrays_exact(pair):
    a, b = pair
    got = []
    with subscribe(b, K.scans(), got.append, Scan):
        settle()
        with Publisher(a, K.scan("r1", 3), Scan) as pub:
            sent = [scan(100, v) for v in (3, 4, 5)]
            for s in sent:
                pub.put(s)
            wait_until(lambda: len(got) == 3, 5, what="3 scans")
    assert [s.view_id for s in got] == [3, 4, 5]  # in order
    np.testing.assert_array_equal(got[1].points, sent[1].points)
    assert got[1].points.dtype == np.float64 and got[1].stamp == 1.5


def test_publisher_refuses_the_wrong_type(pair):
    a, _ = pair
    with Publisher(a, K.scan("r1", 1), Scan) as pub, \
            pytest.raises(TypeError, match="expected a Scan, got ScanRequest"):
        pub.put(req())


def test_qos_blocks_for_clouds_and_drops_only_error_reports():
    assert qos_for(Scan).congestion == "block" and qos_for(Scan).reliable
    assert qos_for("FusedCloud").congestion == "block"
    assert qos_for(ErrorReport("s", "k", "e")).congestion == "drop"
    assert qos_for(Scan).zenoh_kwargs()["congestion_control"] == zenoh.CongestionControl.BLOCK


def test_bad_samples_are_reported_and_the_subscriber_keeps_going(pair):
    a, b = pair
    got, errors = [], []
    error_key = K.error("unit")

    def handler(msg):
        if msg.view_id == 666:
            raise RuntimeError("boom")
        got.append(msg)

    with subscribe(a, K.error(), errors.append, ErrorReport), \
            subscribe(b, K.scans(), handler, Scan, error_key=error_key, service="unit"):
        settle()
        publish(a, K.scan("r1", 1), scan(view_id=1))
        a.put(K.scan("r1", 2), b"\x93not msgpack")
        publish(a, K.scan("r1", 3), req(3))                  # wrong type
        publish(a, K.scan("r1", 666), scan(view_id=666))     # handler raises
        publish(a, K.scan("r1", 4), scan(view_id=4))
        wait_until(lambda: len(got) == 2 and len(errors) == 3, 5, what="2 scans + 3 errors")
    assert [s.view_id for s in got] == [1, 4]
    by_key = {e.key: e for e in errors}
    assert "expected msgpack" in by_key[K.scan("r1", 2)].error
    assert "expected a Scan message, got ScanRequest" in by_key[K.scan("r1", 3)].error
    assert "RuntimeError: boom" in by_key[K.scan("r1", 666)].error
    assert all(e.service == "unit" and e.stamp > 0 for e in errors)


def test_queryable_answers_every_query(pair):
    a, b = pair
    key = K.echo_request()

    def handler(r: ScanRequest):
        if r.view_id == 13:
            raise ValueError("unlucky view")
        if r.view_id == 14:
            return None
        return scan(view_id=r.view_id)

    with serve_queryable(b, key, handler, ScanRequest, service="unit"):
        settle()
        reply = request(a, key, req(7), Scan, timeout_s=5)
        assert isinstance(reply, Scan) and reply.view_id == 7
        with pytest.raises(RemoteError, match="expected a ScanRequest message, got Scan") as info:
            request(a, key, scan(), Scan, timeout_s=5)
        assert "unit on t/echo/request" in info.value.text
        with pytest.raises(RemoteError, match="expected msgpack, got undecodable bytes"):
            request(a, key, b"\x01\x02", Scan, timeout_s=5)
        with pytest.raises(RemoteError, match="ValueError: unlucky view"):
            request(a, key, req(13), Scan, timeout_s=5)
        with pytest.raises(RemoteError, match="expected a registered message, got NoneType"):
            request(a, key, req(14), Scan, timeout_s=5)
        no_payload = [r.err.payload.to_bytes().decode() for r in a.get(key, timeout=5)]
        assert no_payload and "expected a ScanRequest payload, got no payload" in no_payload[0]
        with pytest.raises(TransportError, match="reply could not be used.*expected a "
                                                 "ScanRequest message, got Scan"):
            request(a, key, req(8), ScanRequest, timeout_s=5)
        assert request(a, key, req(9), Scan, timeout_s=5).view_id == 9  # still serving


def test_request_timeout_names_the_key_and_the_timeout(pair):
    a, b = pair
    key = "t/slow/request"
    release = threading.Event()

    def slow(r):
        release.wait(5)
        return r

    with serve_queryable(b, key, slow, ScanRequest):
        settle()
        t0 = time.monotonic()
        with pytest.raises(RequestTimeoutError, match=r"t/slow/request: no reply within the "
                                                      r"0.4 s timeout") as info:
            request(a, key, req(), ScanRequest, timeout_s=0.4)
        assert 0.35 <= time.monotonic() - t0 < 3.0
        assert isinstance(info.value, TimeoutError)
        release.set()


def test_no_queryable_is_an_immediate_clear_error(pair):
    a, _ = pair
    t0 = time.monotonic()
    with pytest.raises(NoResponderError, match=r"t/nobody/home: no queryable answered"):
        request(a, "t/nobody/home", req(), timeout_s=5)
    assert time.monotonic() - t0 < 2.0


def test_liveliness_lists_versions_and_wait_for_names_the_missing(pair):
    a, b = pair
    handle = declare_alive(b, "echo", "inst-1", "9.9.9", keys=K)
    try:
        alive = wait_for(a, ["echo"], 5, keys=K)
        assert [(x.service, x.instance, x.version) for x in alive] == [("echo", "inst-1", "9.9.9")]
        assert alive[0].key == "t/alive/echo/inst-1" and alive[0].pid > 0
        t0 = time.monotonic()
        with pytest.raises(ServiceUnavailableError, match=r"expected service\(s\) scanner, "
                                                          r"planner .*alive: echo") as info:
            wait_for(a, ["echo", "scanner", "planner"], 0.5, keys=K)
        assert info.value.missing == ["scanner", "planner"]
        assert 0.45 <= time.monotonic() - t0 < 3.0
    finally:
        handle.close()
    wait_until(lambda: not list_alive(a, 1.0, keys=K), 5, what="the token to go")


def test_alive_watch_follows_tokens_without_asking(pair):
    a, b = pair
    early = declare_alive(b, "echo", "early", keys=K)  # before the watch: seen through history
    held: list = []
    watch = AliveWatch(a, K)
    try:
        watch.wait(["echo"], 5)
        late = declare_alive(b, "fusion", "late", keys=K)
        watch.wait(["echo", "fusion"], 5)
        assert watch.services() == ["echo", "fusion"]
        late.close()
        wait_until(lambda: watch.services() == ["echo"], 5, what="fusion's token to go")
        t0 = time.monotonic()
        with pytest.raises(ServiceUnavailableError, match=r"expected service\(s\) fusion .*"
                                                          r"alive: echo") as info:
            watch.wait(["echo", "fusion"], 0.3)
        assert info.value.missing == ["fusion"] and 0.25 <= time.monotonic() - t0 < 3.0
        # a waiter wakes when the token appears (kept: a token lives as long as its handle)
        threading.Timer(0.2, lambda: held.append(declare_alive(b, "grasp", "g", keys=K))).start()
        t0 = time.monotonic()
        watch.wait(["grasp"], 10)
        assert time.monotonic() - t0 < 5.0
    finally:
        watch.close()
        early.close()
        for h in held:
            h.close()


def test_subscriptions_sharing_a_dispatcher_use_its_one_thread(pair):
    a, b = pair
    dispatcher = Dispatcher("test dispatcher")
    got, threads = [], set()

    def on(msg, key):
        threads.add(threading.get_ident())
        got.append((key, msg.view_id))

    subs = [subscribe(a, f"t/disp/{i}/*", on, Scan, with_key=True, dispatcher=dispatcher)
            for i in range(5)]
    try:
        assert not [t for t in threading.enumerate() if t.name.startswith("sub t/disp/")]
        settle()
        for k in range(20):
            publish(b, f"t/disp/{k % 5}/x", scan(view_id=k))
        wait_until(lambda: len(got) == 20, 10, what="all 20 samples")
        for i in range(5):  # each subscription's samples in the order they were sent
            assert [v for key, v in got if key == f"t/disp/{i}/x"] == list(range(i, 20, 5))
        assert len(threads) == 1 and threading.main_thread().ident not in threads
        assert sum(s.counts["handled"] for s in subs) == 20
    finally:
        for sub in subs:
            sub.close()
    dispatcher.close()
    dispatcher.put(lambda item: got.append(item), "late")  # closed: dropped, never blocks
    assert len(got) == 20


def test_open_session_names_the_unreachable_endpoint():
    dead = loopback(free_port())
    with pytest.raises(TransportError, match=dead.replace(".", r"\.")):
        with open_session(client_config(dead)):
            pass


def test_peer_mode_default_reaches_another_peer_through_the_router(endpoint):
    """The peer defaults (loopback listen + gossip) do form a working mesh, given time."""
    got = []
    with open_session(make_config(mode="peer", connect=[endpoint])) as a, \
            open_session(make_config(mode="peer", connect=[endpoint])) as b:
        assert wait_connected(a, 5) and wait_connected(b, 5)
        with subscribe(b, "t/peer/**", got.append, ScanRequest):

            def delivered():
                a.put("t/peer/x", encode(req(5)))
                return got
            wait_until(delivered, 10, interval_s=0.1, what="a peer-to-peer sample")
    assert got[0].view_id == 5
