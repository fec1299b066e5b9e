"""Hostile input from outside (issue 13), over real processes on one loopback router: the
array descriptors that once crashed the codec are counted and reported naming the field; a
run id that would leave the recorder's folder writes nothing outside it; junk on a live run's
scan key does not end the run, which takes the views and grasp of an undisturbed run.

The outside client here shares only ``zenoh`` and ``msgpack`` with the services for what it
sends: payloads are raw msgpack (``encode`` would refuse a bad run id itself).
"""

from __future__ import annotations

import queue
import threading
import time

import msgpack
import numpy as np
import pytest
from helpers_zenoh import client_config, free_port, loopback, start_router, start_service

from common.codec import DecodeError, _to_wire, decode
from common.keys import KeySpace
from common.messages import ErrorReport, FusedCloud, RunRequest, RunResult, Scan, ViewDecision
from common.transport import list_alive, open_session, subscribe

pytestmark = pytest.mark.integration

K = KeySpace()
SEED = 0
#: The payloads of issue 13, point 1: array descriptors that reached numpy unguarded.
DESCRIPTORS = [("(1000000000,)f8", b""), (",", b""), ("S0", b""), ({}, b""), ([], b"")]


class Reports:
    """Every ErrorReport on ``nbv/*/error`` (a callback subscriber: never pushes back)."""

    def __init__(self, session):
        self.items: list[ErrorReport] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(K.error(), self._on)

    def _on(self, sample) -> None:
        try:
            r = decode(sample.payload.to_bytes(), ErrorReport)
        except DecodeError:
            return
        with self._lock:
            self.items.append(r)

    def where(self, pred) -> list[ErrorReport]:
        with self._lock:
            return [r for r in self.items if pred(r)]

    def wait(self, pred, n: int, timeout_s: float = 20.0) -> list[ErrorReport]:
        deadline = time.monotonic() + timeout_s
        while len(self.where(pred)) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.where(pred)


def _scan(run_id: str, view_id: int = 1) -> Scan:
    pts = np.random.default_rng(1).uniform(-0.02, 0.02, (50, 3))
    return Scan(run_id=run_id, object="block", view_id=view_id, azimuth_deg=0.0,
                elevation_deg=45.0, points=pts, T_world_sensor=np.eye(4),
                view_direction=np.array([0.0, 0.0, 1.0]))


def _cloud(run_id: str) -> FusedCloud:
    pts = np.random.default_rng(1).uniform(-0.02, 0.02, (50, 3))
    return FusedCloud(run_id=run_id, object="block", views=[1], points=pts,
                      view_dirs=np.tile([0.0, 0.0, 1.0], (50, 1)))


def _result(run_id: str) -> RunResult:
    return RunResult(run_id=run_id, object="block", success=False, reason="x", views=[],
                     quality_after=[])


def _with_array(msg, field: str, nd, raw: bytes) -> bytes:
    wire = _to_wire(msg)
    wire["f"][field] = {"nd": nd, "s": [0], "b": raw}
    return msgpack.packb(wire, use_bin_type=True)


def _inputs(session) -> dict:
    return {a.service: a.inputs or {} for a in list_alive(session, 1.0, keys=K)}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    out = tmp / "recordings" / "inner"
    ep = loopback(free_port())
    args = {"scanner": ["--object", "block", "--seed", str(SEED)],
            "fusion": [], "grasp": [],
            "planner": ["--step-delay", "1.0", "--stage-timeout", "20"],
            "recorder": ["--out-dir", str(out), "--nice", "0", "--no-idle"]}
    with start_router(ep):
        procs = {n: start_service(n, ep, "--log-level", "WARNING", *a) for n, a in args.items()}
        try:
            with open_session(client_config(ep), wait_connected_s=5) as session:
                from services.runtime.demo import wait_ready
                wait_ready(session, K, 60.0)
                yield {"session": session, "reports": Reports(session), "tmp": tmp, "out": out,
                       "procs": procs}
        finally:
            died = {n: p.popen.poll() for n, p in procs.items()}
            for p in procs.values():
                p.__exit__(None, None, None)
    assert died == dict.fromkeys(args), died


@pytest.mark.parametrize(("service", "sub_key", "key", "template", "field"), [
    ("fusion", K.scans(), K.scan("desc", 1), _scan("desc"), "Scan.points"),
    ("fusion", K.result(), K.result("desc"), _result("desc"), None),
    ("grasp", K.fused_cloud(), K.fused_cloud("desc"), _cloud("desc"), "FusedCloud.points"),
])
def test_each_malformed_array_descriptor_is_counted_and_reported_naming_the_field(
        stack, service, sub_key, key, template, field):
    import zenoh

    session, reports = stack["session"], stack["reports"]
    if field is None:  # RunResult's only arrays are in its nested Grasp
        wire_field, field = "grasp", "Grasp.p1"
        grasp = _to_wire(_grasp())
        payloads = []
        for nd, raw in DESCRIPTORS:
            g = {**grasp, "f": {**grasp["f"], "p1": {"nd": nd, "s": [0], "b": raw}}}
            wire = _to_wire(template)
            wire["f"][wire_field] = g
            payloads.append(msgpack.packb(wire, use_bin_type=True))
    else:
        payloads = [_with_array(template, field.split(".")[1], nd, raw) for nd, raw in DESCRIPTORS]
    before = _inputs(session)[service].get(sub_key, {})
    n0 = len(reports.where(lambda r: r.service == service and r.key == key))
    for p in payloads:
        session.put(key, p, congestion_control=zenoh.CongestionControl.BLOCK)
    got = reports.wait(lambda r: r.service == service and r.key == key, n0 + len(payloads))[n0:]
    deadline = time.monotonic() + 10
    while True:
        after = _inputs(session)[service][sub_key]
        if after["received"] - before.get("received", 0) >= len(payloads) or \
                time.monotonic() > deadline:
            break
        time.sleep(0.1)
    delta = {k: after[k] - before.get(k, 0) for k in after}
    assert delta == {"received": 5, "handled": 0, "rejected": 5, "failed": 0}, delta
    assert len(got) == 5, [r.error for r in got]
    for r in got:
        assert r.outcome == "rejected" and f"{field}: expected dtype float64, got" in r.error, \
            r.error


def _grasp():
    from common.messages import Grasp
    return Grasp(p1=np.zeros(3), p2=np.array([0.02, 0, 0]), n1=np.array([-1.0, 0, 0]),
                 n2=np.array([1.0, 0, 0]), width=0.02, quality=0.5)


def test_run_ids_that_leave_the_recorders_folder_write_nothing_outside_it(stack):
    import zenoh

    session, reports, tmp = stack["session"], stack["reports"], stack["tmp"]
    absolute = tmp / "absolute-escape"
    bad = ["../outside-escape", "..", str(absolute), "a/../../x"]
    for run_id in bad:
        wire = _to_wire(_scan("placeholder", 3))
        wire["f"]["run_id"] = run_id
        session.put(K.scan("esc", 3), msgpack.packb(wire, use_bin_type=True),
                    congestion_control=zenoh.CongestionControl.BLOCK)
    # and a RegistrationReport (no run id field: the recorder takes it from the key) on '..'
    from common.messages import RegistrationReport
    from common.transport import publish
    report = RegistrationReport(view_id=3, accepted=True, reason="r", rule="first",
                                n_points=50, correspondences=0, mean_error_mm=None, fitness=1.0,
                                T_world_sensor=np.eye(4))
    publish(session, "nbv/fusion/../registration", report)
    got = reports.wait(lambda r: r.service == "recorder" and
                       r.key in (K.scan("esc", 3), "nbv/fusion/../registration"), len(bad) + 1)
    texts = [r.error for r in got]
    assert len(got) == len(bad) + 1, texts
    assert all("run id" in t or "run_id" in t for t in texts), texts
    outside = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*.rrd")
                     if not p.is_relative_to(stack["out"]))
    assert outside == [], outside
    assert not (stack["out"].parent / "outside-escape").exists()
    assert not absolute.exists()


def _run(session, run_id: str, disturb=None) -> tuple[RunResult, object]:
    """One run (block from azimuth 0, seed 0: views 1 and 9); ``disturb(run_id)`` runs after
    the first decision, while the run is live (the planner pauses 1 s between steps).
    Returns the result and what ``disturb`` returned."""
    from services.runtime.demo import request_run

    decisions: queue.Queue = queue.Queue()
    done: dict = {}
    out = None
    with subscribe(session, K.decision(run_id), decisions.put, ViewDecision):
        t = threading.Thread(target=lambda: done.update(r=request_run(
            session, K, RunRequest(run_id, seed=SEED), timeout_s=90)), daemon=True)
        t.start()
        decisions.get(timeout=60)
        if disturb is not None:
            assert "r" not in done, "the run ended before the junk was sent: no test"
            out = disturb(run_id)
        t.join(90)
    return done["r"], out


def test_junk_on_a_live_runs_scan_key_leaves_its_views_and_grasp_as_undisturbed(stack):
    import zenoh

    session, reports = stack["session"], stack["reports"]
    reference, _ = _run(session, "calm")
    assert reference.success and len(reference.views) >= 2, reference.reason
    junk = [b"junk", b"\xc1", *[_with_array(_scan("x", 999), "points", nd, raw)
                                 for nd, raw in DESCRIPTORS]]

    def disturb(run_id: str) -> list[ErrorReport]:
        key = K.scan(run_id, 999)
        for p in junk:
            session.put(key, p, congestion_control=zenoh.CongestionControl.BLOCK)
        return reports.wait(lambda r: r.service == "fusion" and r.key == key, len(junk),
                            timeout_s=5.0)

    disturbed, answered = _run(session, "stormy", disturb)
    # fusion answered every junk sample while the run was in progress ...
    assert len(answered) == len(junk), [r.error for r in answered]
    assert all(r.outcome == "rejected" for r in answered)
    # ... and the run went on exactly as the undisturbed one
    assert disturbed.success, disturbed.reason
    assert [v["id"] for v in disturbed.views] == [v["id"] for v in reference.views]
    np.testing.assert_allclose(disturbed.quality_after, reference.quality_after, atol=1e-9)
    np.testing.assert_allclose(disturbed.grasp.p1, reference.grasp.p1, atol=1e-9)
    np.testing.assert_allclose(disturbed.grasp.p2, reference.grasp.p2, atol=1e-9)
    print(f"\nhostile: run 'stormy' took views {[v['id'] for v in disturbed.views]} (Q "
          f"{disturbed.grasp.quality:.6f}) with {len(junk)} junk samples on "
          f"{K.scan('stormy', 999)} after its first decision, as the undisturbed run")
