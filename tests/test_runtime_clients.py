"""Issue 15 points 2, 3, 4, 7 and 8 with real processes and real zenoh on loopback:

* clients started before the router (a service, ``nbv watch``, the robot controller, ``nbv
  echo``) wait for it, and without one exit 1 after ``--wait-router`` naming the endpoint
  (the same code for ``demo``, ``serve``, ``status``, ``watch``, ``echo``, the controller);
* ``nbv watch`` and the controller keep listening, run after run; ``--once`` stops at the first;
* ``nbv echo KEY`` decodes and prints every message; ``nbv status`` shows each service's
  parameters, current runs and what the scanner holds;
* a service keeps a run log by default (``runs/`` in its working directory), none with
  ``--no-run-log``;
* ``nbv demo --initial id:99`` is a usage error (2) that starts no run and leaves no recording.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers_zenoh import (
    ENTRY,
    REPO,
    Child,
    child_env,
    client_config,
    free_port,
    loopback,
    start_router,
    wait_subscribed,
    wait_until,
)

from common.keys import KeySpace
from common.messages import Grasp, RunResult, Scan, ScanRequest
from common.transport import RemoteError, list_alive, open_session, publish, request

pytestmark = pytest.mark.integration

K = KeySpace()
CONTROLLER = str(REPO / "examples" / "robot_controller.py")


Client = Child  # stdout and stderr captured, readable while it runs


def grasp(q: float) -> Grasp:
    return Grasp(p1=np.array([0.0, -0.02, 0.03]), p2=np.array([0.0, 0.02, 0.03]),
                 n1=np.array([0.0, -1.0, 0.0]), n2=np.array([0.0, 1.0, 0.0]), width=0.04,
                 q_friction=q, q_distance=q, quality=q, mu_min=0.1)


def result(run_id: str, g: Grasp | None) -> RunResult:
    return RunResult(run_id=run_id, object="block", success=g is not None,
                     reason="test" if g else "no grasp (test)",
                     views=[{"id": 1, "azimuth_deg": 0.0, "elevation_deg": 45.0}],
                     quality_after=[g.quality if g else 0.0], grasp=g)


def test_clients_started_before_the_router_wait_for_it_and_keep_listening():
    ep = loopback(free_port())
    w = ["--connect", ep, "--wait-router", "120"]
    with Client.nbv("watch", "--json", *w) as watch, \
            Client.nbv("watch", "--json", "--once", *w) as watch_once, \
            Client([sys.executable, CONTROLLER, *w]) as controller, \
            Client([sys.executable, CONTROLLER, "--once", *w]) as controller_once, \
            Client.nbv("serve", "echo", "--instance", "early", *w) as service:
        clients = (watch, watch_once, controller, controller_once, service)
        # each one says it waits, and keeps waiting (no exit, no traceback)
        for c in clients:
            wait_until(lambda c=c: "waiting up to 120 s" in c.stderr()
                       or c.popen.poll() is not None, 60, what="the 'waiting' message")
        time.sleep(1.0)  # a few failed attempts later, still waiting
        for c in clients:
            assert c.popen.poll() is None, c.stderr()
            assert "Traceback" not in c.stderr() and ep in c.stderr(), c.stderr()
        with start_router(ep), open_session(client_config(ep), wait_connected_s=10) as s:
            wait_until(lambda: any(a.instance == "early" for a in list_alive(s, 1.0)), 60,
                       what="the service started before the router")
            wait_subscribed(s, [K.best_grasp("a"), K.result("a")], 30)
            for c in (watch, watch_once, controller, controller_once):
                wait_until(lambda c=c: "waiting for grasps" in c.stderr(), 30,
                           what="the clients' subscriptions")
            # subscriptions reach the router one by one: each client's must be known
            time.sleep(0.5)
            publish(s, K.best_grasp("a"), grasp(0.5))
            publish(s, K.best_grasp("a"), grasp(0.8))
            # (the example controller prints improvements from its subscription's thread and
            # results from the main one: no order across the two keys; let them arrive first)
            wait_until(lambda: controller.stdout().count("improved") == 2
                       and controller_once.stdout().count("improved") == 2, 30,
                       what="the controllers' two improvements of run a")
            publish(s, K.result("a"), result("a", grasp(0.8)))
            for c in (watch_once, controller_once):
                assert c.popen.wait(30) == 0, c.stderr()
            # the long-running ones are still there for the next run
            wait_until(lambda: '"final"' in watch.stdout(), 30, what="watch's first final")
            wait_until(lambda: "FINAL" in controller.stdout(), 30, what="the first FINAL")
            assert watch.popen.poll() is None and controller.popen.poll() is None
            publish(s, K.best_grasp("b"), grasp(0.3))
            # best grasps and results are two keys on two subscription threads: a result
            # without a grasp has nothing to wait for, so let the improvement print first
            wait_until(lambda: watch.stdout().count('"improved"') == 3, 30,
                       what="watch's improvement of run b")
            publish(s, K.result("b"), result("b", None))
            wait_until(lambda: watch.stdout().count('"final"') == 2, 30,
                       what="watch's second final")
            wait_until(lambda: "run b: no grasp" in controller.stdout(), 30,
                       what="the controller's second result")
            assert watch.stop() == 0 and controller.stop() == 0
            assert service.stop() == 0
    docs = [json.loads(line) for line in watch.stdout().splitlines()]
    assert [(d["kind"], d["run_id"]) for d in docs] == [
        ("improved", "a"), ("improved", "a"), ("final", "a"), ("improved", "b"), ("final", "b")]
    assert [d["grasp"]["quality"] for d in docs[:3]] == [0.5, 0.8, 0.8]
    assert docs[-1]["success"] is False and docs[-1]["grasp"] is None
    once = [json.loads(line) for line in watch_once.stdout().splitlines()]
    assert [d["kind"] for d in once] == ["improved", "improved", "final"]
    lines = controller.stdout().splitlines()
    assert [ln.split(" grasp")[0] for ln in lines[:3]] == ["improved", "improved", "FINAL"]
    assert lines[-1].startswith("run b: no grasp") and lines[2].startswith("FINAL grasp, quality "
                                                                          "0.800: position")


def test_no_router_is_exit_1_naming_the_endpoint_for_every_client(tmp_path):
    ep = loopback(free_port())
    w = ["--connect", ep, "--wait-router", "1"]
    t0 = time.monotonic()
    cases = {
        "serve": Client.nbv("serve", "echo", *w),
        "watch": Client.nbv("watch", *w),
        "status": Client.nbv("status", *w),
        "echo": Client.nbv("echo", "nbv/**", *w),
        "controller": Client([sys.executable, CONTROLLER, *w]),
        "real_sensor": Client([sys.executable, str(REPO / "examples" / "real_sensor.py"), *w]),
        "demo": Client.nbv("demo", "--connect", ep, "--wait-router", "1", "--out-dir",
                           str(tmp_path / "runs")),
    }
    try:
        codes = {name: c.popen.wait(60) for name, c in cases.items()}
        elapsed = time.monotonic() - t0
        errs = {name: c.stderr() for name, c in cases.items()}
    finally:
        for c in cases.values():
            c.__exit__(None, None, None)
    print(f"\nno router: exit codes {codes} in {elapsed:.1f} s")
    assert codes == dict.fromkeys(cases, 1), errs
    for name, err in errs.items():
        assert f"expected a router at ['{ep}'], none reachable within 1 s" in err, (name, err)
        assert "waiting up to 1 s" in err and "Traceback" not in err, (name, err)
    assert not (tmp_path / "runs").exists()


def test_a_wait_of_0_fails_at_once():
    ep = loopback(free_port())
    t0 = time.monotonic()
    with Client.nbv("watch", "--connect", ep, "--wait-router", "0") as c:
        assert c.popen.wait(30) == 1
        assert "none reachable (not waiting: --wait-router 0)" in c.stderr(), c.stderr()
    assert time.monotonic() - t0 < 20


@pytest.fixture(scope="module")
def scanner_cwd(tmp_path_factory):
    """A router and a scanner started by hand in a temporary working directory, without
    ``--run-log`` and without ``$NBV_RUN_LOG`` (as a user would start it); a second scanner
    under another prefix with ``--no-run-log``."""
    ep = loopback(free_port())
    cwd = tmp_path_factory.mktemp("scanner-cwd")
    cwd2 = tmp_path_factory.mktemp("scanner-no-log")
    env = child_env()
    env.pop("NBV_RUN_LOG", None)
    with start_router(ep) as router, \
            Client.nbv("serve", "scanner", "--connect", ep, "--object", "block", "--seed", "3",
                       cwd=cwd, env=env) as scanner, \
            Client.nbv("serve", "scanner", "--connect", ep, "--prefix", "nbv2", "--object",
                       "block", "--no-run-log", cwd=cwd2, env=env) as scanner2, \
            open_session(client_config(ep), wait_connected_s=10) as session:

        def both_up() -> bool:
            for c in (scanner, scanner2):
                assert c.popen.poll() is None, c.stderr()
            return ({a.pid for a in list_alive(session, 1.0, keys=KeySpace("nbv2"))}
                    >= {scanner2.popen.pid} and "scanner" in
                    {a.service for a in list_alive(session, 1.0)})

        wait_until(both_up, 60, what="both scanners")
        yield {"ep": ep, "session": session, "cwd": cwd, "cwd2": cwd2, "router": router,
               "scanner": scanner}


def scan_request(run_id: str, az: float = 0.0, el: float = 45.0, view_id: int = 1,
                 rid: str = "q1") -> ScanRequest:
    return ScanRequest(run_id, "block", view_id, az, el, seed=0, request_id=rid)


def test_a_hand_started_service_keeps_a_run_log_by_default(scanner_cwd):
    s = scanner_cwd["session"]
    request(s, K.scan_request(), scan_request("logged"), Scan, timeout_s=30)
    request(s, KeySpace("nbv2").scan_request(), scan_request("unlogged"), Scan, timeout_s=30)
    log = scanner_cwd["cwd"] / "runs" / "logged" / "scanner.log"
    wait_until(log.is_file, 10, what=str(log))
    assert log.stat().st_size > 0
    assert not (scanner_cwd["cwd2"] / "runs").exists()
    from common.runlog import log_path, read_records
    assert [r.kind for r in read_records(log_path(scanner_cwd["cwd"] / "runs", "logged",
                                                  "scanner"))][:1] == ["scan"]


def test_a_view_below_the_table_is_refused_by_the_scanner_service(scanner_cwd):
    s = scanner_cwd["session"]
    with pytest.raises(RemoteError, match=r"expected an elevation >= 0 deg .* got -45"):
        request(s, K.scan_request(), scan_request("below", 0.0, -45.0, -1), Scan, timeout_s=30)
    scan = request(s, K.scan_request(), scan_request("after", 370.0, 45.0, -1), Scan,
                   timeout_s=30)  # the service carries on; 370 is 10
    assert scan.azimuth_deg == pytest.approx(10.0) and scan.view_id == -1


def test_status_shows_parameters_current_runs_and_the_held_object(scanner_cwd):
    s = scanner_cwd["session"]
    request(s, K.scan_request(), scan_request("current", rid="q2"), Scan, timeout_s=30)
    t_input = time.monotonic()  # just after the scanner took its input
    ep = scanner_cwd["ep"]
    done = subprocess.run([sys.executable, "-m", ENTRY, "status", "--json", "--connect", ep,
                           "--timeout", "5"], cwd=REPO, env=child_env(), capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    scanner = next(e for e in doc["services"] if e["service"] == "scanner")
    assert scanner["pid"] == scanner_cwd["scanner"].popen.pid
    p = scanner["params"]
    assert (p["object"], p["seed"], p["sensor"], p["sphere"]) == ("block", 3, "laser", "report17")
    assert p["run_log"] == "runs" and "connect" not in p and "wait_router" not in p
    assert "current" in scanner["runs"]  # its input arrived within the last 10 s
    assert doc["scanner"] == {"object": "block", "sphere": "report17", "views": 17}
    text = subprocess.run([sys.executable, "-m", ENTRY, "status", "--connect", ep, "--timeout",
                           "5"], cwd=REPO, env=child_env(), capture_output=True, text=True,
                          timeout=60)
    assert text.returncode == 0, text.stderr
    table, _, details = text.stdout.partition("\n\n")
    assert table.splitlines()[0].split() == ["SERVICE", "INSTANCE", "VERSION", "PID", "UP",
                                              "RESTARTS"]
    assert "holds block (17 views on sphere report17); runs: current" in details, details
    assert "object=block" in text.stdout and "seed=3" in text.stdout
    # the current run drops out once no input came for CURRENT_RUN_S (10 s), not before
    from common.transport import CURRENT_RUN_S

    def scanner_runs():
        a = next((a for a in list_alive(s, 2.0) if a.service == "scanner"), None)
        return None if a is None or a.runs is None else a.runs
    wait_until(lambda: scanner_runs() == [], 60, interval_s=0.5, what="no current run")
    assert time.monotonic() - t_input > CURRENT_RUN_S - 2.0  # 2 s for the reply's way back


def test_echo_decodes_and_prints_every_message(scanner_cwd):
    s, ep = scanner_cwd["session"], scanner_cwd["ep"]
    key = "nbv/scan/echoed/**"
    with Client.nbv("echo", key, "--connect", ep, "--json", "--count", "3") as js, \
            Client.nbv("echo", key, "--connect", ep, "--count", "3") as text, \
            Client.nbv("echo", key, "--connect", ep, "--json", "--full", "--count", "1") as full:
        for c in (js, text, full):
            wait_until(lambda c=c: "listening on" in c.stderr(), 60, what="echo listening")
        wait_subscribed(s, ["nbv/scan/echoed/1"], 30)
        time.sleep(0.5)  # the three subscriptions reach the router one by one
        scan = request(s, K.scan_request(), scan_request("echoed"), Scan, timeout_s=30)
        # the scanner itself publishes the scan on nbv/scan/echoed/1; then two more
        s.put("nbv/scan/echoed/raw", b'{"hello": [1, 2]}', encoding="application/json")
        s.put("nbv/scan/echoed/junk", b"\x00\x01not msgpack")
        for c in (js, text, full):
            assert c.popen.wait(30) == 0, c.stderr()
    docs = [json.loads(line) for line in js.stdout().splitlines()]
    assert [d["type"] for d in docs] == ["Scan", "json", "bytes"], docs
    assert docs[0]["key"] == "nbv/scan/echoed/1"
    assert docs[0]["msg"]["points"] == {"dtype": "float64", "shape": [len(scan.points), 3]}
    assert docs[0]["msg"]["view_id"] == 1 and docs[0]["msg"]["run_id"] == "echoed"
    assert docs[1]["msg"] == {"hello": [1, 2]} and docs[2]["size"] == 13
    lines = text.stdout().splitlines()
    assert lines[0].startswith("nbv/scan/echoed/1 Scan run_id='echoed' object='block' "
                               "view_id=1 "), lines[0]
    assert f"points=float64[{len(scan.points)}x3]" in lines[0]
    got = json.loads(full.stdout())
    np.testing.assert_array_equal(np.array(got["msg"]["points"]), scan.points)


def test_echo_of_a_bad_key_expression_is_a_usage_error(scanner_cwd):
    done = subprocess.run([sys.executable, "-m", ENTRY, "echo", "nbv/**/x**y", "--connect",
                           scanner_cwd["ep"], "--timeout", "1"], cwd=REPO, env=child_env(),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "KEY: expected a key expression" in done.stderr, \
        done.stderr


def test_demo_with_an_unknown_initial_view_is_a_usage_error_and_leaves_no_recording(tmp_path):
    out = tmp_path / "runs"
    bad = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--initial", "id:x",
                          "--out-dir", str(out)], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--initial: expected id:N" in bad.stderr, bad.stderr
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--initial", "id:99",
                           "--out-dir", str(out)], cwd=REPO, env=child_env(),
                          capture_output=True, text=True, timeout=300)
    print(f"\ndemo --initial id:99: exit {done.returncode} in {time.monotonic() - t0:.1f} s")
    assert done.returncode == 2, done.stderr
    assert "--initial id:99: expected one of the view ids of block's sphere report17" \
        in done.stderr, done.stderr
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()], \
        sorted(out.rglob("*"))


def test_a_bad_flag_value_is_a_usage_error_2(scanner_cwd):
    env = child_env()
    usage = subprocess.run([sys.executable, "-m", "services.cli", "watch", "--no-such-flag"],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2
    usage = subprocess.run([sys.executable, "-m", "services.cli", "serve", "planner",
                            "--connect", scanner_cwd["ep"], "--scan-timeout", "-1"], cwd=REPO,
                           env=env, capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "--scan-timeout" in usage.stderr, usage.stderr
    assert os.environ.get("NBV_RUN_LOG") == "off"  # conftest: tests keep out of the repo
