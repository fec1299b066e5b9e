"""``nbv up --secure`` (issue 13, point 4): one command writes (or reuses) the PKI and the ACL
and starts the router and every service with its own identity; a forged ``best`` / ``result``
from any non-planner identity never reaches ``examples/robot_controller.py``, nor makes
fusion forget the run; a client without a certificate cannot connect at all. Also: plain-text
listeners on a non-loopback address are warned about loudly.

Real processes: ``nbv up --secure`` on a free ``tls/127.0.0.1`` port; the controller as its
own process with the ``controller`` identity; forgers and the operator in this process.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers_zenoh import REPO, Proc, child_env, free_port, wait_until

from common.keys import KeySpace
from common.messages import Grasp, RunRequest, RunResult, ViewDecision
from common.security import apply, tls_config
from common.transport import TransportError, open_session, publish, subscribe
from common.zenoh_config import make_config

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(shutil.which("openssl") is None,
                                 reason="the `openssl` command is not on PATH: no PKI")]

K = KeySpace()
RUN = "secure-1"
FORGERS = ("grasp", "fusion", "scanner", "recorder", "operator", "controller")
#: The forged grasp of issue 13: a "FINAL" grasp at (510, 500, 500) mm.
FORGED_MM = (510.0, 500.0, 500.0)


def _forged_grasp() -> Grasp:
    c = np.array(FORGED_MM) / 1e3
    return Grasp(p1=c - [0.01, 0, 0], p2=c + [0.01, 0, 0], n1=np.array([-1.0, 0, 0]),
                 n2=np.array([1.0, 0, 0]), width=0.02, quality=0.999)


def _client(pki_dir, name: str, endpoint: str):
    return apply(make_config(mode="client", connect=[endpoint]),
                 tls_config("client", pki_dir, name))


def _toml(path, endpoint: str, out_dir) -> str:
    path.write_text(f'''[router]
endpoint = "{endpoint}"
[services.scanner]
args = ["--object", "block", "--seed", "0"]
[services.fusion]
args = []
[services.grasp]
args = []
[services.planner]
args = ["--step-delay", "1.0", "--require", "scanner,fusion,grasp", "--stage-timeout", "20"]
[services.recorder]
args = ["--out-dir", "{out_dir}", "--nice", "0", "--no-idle"]
''')
    return str(path)


@pytest.fixture(scope="module")
def secure_up(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    cfg = _toml(tmp / "nbv.toml", f"tcp/127.0.0.1:{port}", tmp / "runs")
    pki = tmp / "pki"
    up = Proc(["up", "--secure", "--pki", str(pki), "--config", cfg, "--log-level", "WARNING"])
    endpoint = f"tls/127.0.0.1:{port}"
    try:
        wait_until(lambda: up.popen.poll() is not None or (pki / "zenoh-controller.json5")
                   .is_file(), 30, what="the PKI")
        assert up.popen.poll() is None, up.stderr_text()

        def accepting() -> bool:
            assert up.popen.poll() is None, up.stderr_text()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                return True
            except OSError:
                return False

        wait_until(accepting, 30, what="the TLS router")
        with open_session(_client(pki, "operator", endpoint), wait_connected_s=20) as op:
            from services.runtime.demo import wait_ready
            wait_ready(op, K, 60.0)
            yield {"op": op, "pki": pki, "endpoint": endpoint, "up": up, "tmp": tmp,
                   "port": port}
    finally:
        up.stop()
        up.__exit__(None, None, None)


def test_nbv_up_secure_writes_the_pki_and_starts_every_service_with_its_identity(secure_up):
    from common.transport import list_alive

    pki = secure_up["pki"]
    for name in ("router", "scanner", "fusion", "grasp", "planner", "recorder", "operator",
                 "controller"):
        assert (pki / f"{name}.pem").is_file() and (pki / f"zenoh-{name}.json5").is_file()
    alive = {a.service for a in list_alive(secure_up["op"], 1.0, keys=K)}
    assert {"router", "scanner", "fusion", "grasp", "planner", "recorder"} <= alive
    # each child was given its own identity's config
    cmdlines = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                cmdlines.append(open(f"/proc/{p}/cmdline", "rb").read().split(b"\0"))
            except OSError:
                pass
    for name in ("scanner", "fusion", "grasp", "planner", "recorder"):
        want = str(pki / f"zenoh-{name}.json5").encode()
        assert any(b"serve" in c and name.encode() in c and want in c for c in cmdlines), name


def test_a_client_without_a_certificate_cannot_connect(secure_up):
    plain = make_config(mode="client", connect=[f"tcp/127.0.0.1:{secure_up['port']}"])
    with pytest.raises(TransportError):
        with open_session(plain, wait_connected_s=2.0):
            pass
    no_cert = apply(make_config(mode="client", connect=[secure_up["endpoint"]]),
                    {"transport/link/tls/root_ca_certificate": str(secure_up["pki"] /
                                                                   "ca.pem")})
    with pytest.raises(TransportError):
        with open_session(no_cert, wait_connected_s=2.0):
            pass


def test_forged_best_and_result_never_reach_the_controller(secure_up):
    op, pki, endpoint = secure_up["op"], secure_up["pki"], secure_up["endpoint"]
    controller = subprocess.Popen(
        [sys.executable, str(REPO / "examples" / "robot_controller.py"), "--connect", endpoint,
         "--config", str(pki / "zenoh-controller.json5"), "--run", RUN, "--once"],
        cwd=REPO, env=child_env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    forgers = {}
    try:
        line = controller.stderr.readline()
        assert "waiting for grasps" in line, line
        for name in FORGERS:
            s = open_session(_client(pki, name, endpoint), wait_connected_s=10)
            forgers[name] = (s, s.__enter__())
        heard = {name: [] for name in FORGERS}  # forgers may read: they hear the genuine one
        subs = [subscribe(s, K.result(RUN), heard[name].append, RunResult)
                for name, (_, s) in forgers.items()]
        time.sleep(0.5)  # the controller's and forgers' subscriptions reach the router

        def forge() -> None:
            for _, s in forgers.values():
                publish(s, K.best_grasp(RUN), _forged_grasp())
                publish(s, K.result(RUN), RunResult(RUN, "block", True, "forged", [], [0.999],
                                                    grasp=_forged_grasp()))

        forge()  # before the run: on an open bus the controller would act on this and exit
        time.sleep(0.5)
        assert controller.poll() is None, controller.stdout.read()
        decisions = []
        result: dict = {}
        with subscribe(op, K.decision(RUN), decisions.append, ViewDecision):
            from services.runtime.demo import request_run
            t = threading.Thread(target=lambda: result.update(r=request_run(
                op, K, RunRequest(RUN, seed=0), timeout_s=60)), daemon=True)
            t.start()
            wait_until(lambda: decisions, 30, what="the first decision")
            forge()  # mid-run: a forged result would make fusion forget the run's model
            t.join(60)
        genuine = result["r"]
        out, _ = controller.communicate(timeout=20)
    finally:
        if controller.poll() is None:
            controller.kill()
            controller.wait()
        for s in locals().get("subs", []):
            s.close()
        for cm, _ in forgers.values():
            cm.__exit__(None, None, None)
    from common.grasp_pose import gripper_pose

    assert genuine.success and genuine.reason != "forged", genuine.reason
    assert [v["id"] for v in genuine.views] == [1, 9]  # fusion kept the model: 2 views fused
    x, y, z = (1e3 * c for c in gripper_pose(genuine.grasp)["position"])
    lines = [ln for ln in out.splitlines() if ln.strip()]
    print(f"\nsecure: controller printed {lines}")
    assert controller.returncode == 0, out
    assert "forged" not in out and "510.0" not in out, out
    assert lines[-1].startswith(f"FINAL grasp, quality {genuine.grasp.quality:.3f}: position "
                                f"({x:.1f}, {y:.1f}, {z:.1f}) mm"), lines
    # the forgers were connected and authenticated (each read the genuine result): what
    # stopped their puts was the access control, not a broken link. Each hears its own two
    # forgeries (zenoh delivers a put to the same session's subscribers locally), none of the
    # other forgers' (dropped at the router).
    for name in FORGERS:
        reasons = [r.reason for r in heard[name]]
        assert (reasons.count(genuine.reason), reasons.count("forged"), len(reasons)) == \
            (1, 2, 3), (name, reasons)


def test_a_reused_pki_is_not_rewritten_and_an_unusable_one_is_refused(tmp_path):
    from services.runtime.secure import ensure_pki

    first = ensure_pki(tmp_path / "pki", "tls/127.0.0.1:7447")
    stamp = (tmp_path / "pki" / "ca.pem").stat().st_mtime_ns
    again = ensure_pki(tmp_path / "pki", "tls/127.0.0.1:7447")
    assert (first["created"], again["created"]) == (True, False)
    assert (tmp_path / "pki" / "ca.pem").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="does not name the host '10.9.8.7'"):
        ensure_pki(tmp_path / "pki", "tls/10.9.8.7:7447")
    (tmp_path / "pki" / "grasp.key").unlink()
    with pytest.raises(ValueError, match="grasp: missing grasp.key"):
        ensure_pki(tmp_path / "pki", "tls/127.0.0.1:7447")
    assert ensure_pki(tmp_path / "pki", "tls/127.0.0.1:7447", renew=True)["created"]


# -- plain text on a non-loopback address: a loud warning ----------------------------------
#: TEST-NET-1 (RFC 5737): not on this host, so nothing ever listens there; the process warns
#: before it tries, then fails to bind.
UNREACHABLE = "192.0.2.1"


def _run_cli(*args: str, timeout_s: float = 15.0) -> tuple[int | None, str]:
    """``(exit code, stderr)`` of ``nbv ARGS``; SIGTERM after ``timeout_s`` (code None)."""
    proc = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", *args], cwd=REPO,
                            env=child_env(), stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
        return proc.returncode, err
    except subprocess.TimeoutExpired:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        return None, err


def test_nbv_serve_and_router_warn_loudly_on_a_non_loopback_address_without_tls():
    port = free_port()
    rc, err = _run_cli("serve", "echo", "--mode", "peer", "--listen",
                       f"tcp/{UNREACHABLE}:{port}", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert f"NBV ECHO LISTENS ON tcp/{UNREACHABLE}:{port} WITHOUT TLS" in err, err
    assert "nbv up --secure" in err
    assert rc == 1, (rc, err)  # and then zenoh could not listen there (a failure, not usage)
    rc, err = _run_cli("router", "--listen", f"tcp/{UNREACHABLE}:{port}")
    assert f"NBV ROUTER LISTENS ON tcp/{UNREACHABLE}:{port} WITHOUT TLS" in err, err
    rc, err = _run_cli("serve", "echo", "--connect", f"tcp/127.0.0.1:{free_port()}",
                       timeout_s=3.0)
    assert "WITHOUT TLS" not in err, err  # a client listens nowhere


def test_nbv_up_warns_loudly_for_a_plain_router_on_a_non_loopback_address():
    port = free_port()
    # an unknown service stops `nbv up` right after the warning: nothing is started
    rc, err = _run_cli("up", "--services", "lidar", "--listen", f"tcp/{UNREACHABLE}:{port}")
    assert f"NBV UP: THE ROUTER LISTENS ON tcp/{UNREACHABLE}:{port} WITHOUT TLS" in err, err
    assert rc == 2 and "unknown service(s) ['lidar']" in err, (rc, err)
    rc, err = _run_cli("up", "--services", "lidar", "--listen", f"tcp/127.0.0.1:{port}")
    assert rc == 2 and "WITHOUT TLS" not in err, err


def test_loopback_and_tls_listeners_are_not_warned_about():
    from common.exposure import plaintext_listeners

    assert plaintext_listeners(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1",
                                "tls/0.0.0.0:7447", "quic/10.0.0.5:7447",
                                "unixsock-stream//tmp/x"]) == []
    assert plaintext_listeners(["tcp/0.0.0.0:7447", "udp/10.0.0.5:7447", "tcp/[::]:7447",
                                "ws/host.lab:80", "tcp/127.0.0.1:1"]) == \
        ["tcp/0.0.0.0:7447", "udp/10.0.0.5:7447", "tcp/[::]:7447", "ws/host.lab:80"]
