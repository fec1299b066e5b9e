"""`nbv up` with router + echo: every process gone within 2 s of a signal, no orphans."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from helpers_zenoh import (
    ENTRY,
    Proc,
    client_config,
    free_port,
    loopback,
    pid_running,
    wait_until,
)

from common.config import load_config
from common.transport import list_alive, open_session
from services.runtime.cli import SERVICES
from services.runtime.supervisor import THREAD_ENV, check_services, router_address

pytestmark = pytest.mark.integration


def up_config(tmp_path, endpoint: str, supervisor: str = "",
              echo_args: str = '"--log-level", "WARNING"') -> str:
    # The runtime's own entry point keeps these tests independent of other command modules.
    path = tmp_path / "up.toml"
    path.write_text(f'[router]\nendpoint = "{endpoint}"\n'
                    f'[supervisor]\nentry_module = "{ENTRY}"\ngrace_s = 1.0\n{supervisor}'
                    f'[services.echo]\nargs = [{echo_args}]\n')
    return str(path)


def start_up(tmp_path, *extra: str, supervisor: str = ""):
    """Start `nbv up --json` with router + echo; return (Proc, endpoint, child pids)."""
    ep = loopback(free_port())
    proc = Proc(["up", "--config", up_config(tmp_path, ep, supervisor), "--services", "echo",
                 "--json", *extra], stdout=subprocess.PIPE)
    line = proc.popen.stdout.readline()
    assert line, f"nbv up printed nothing: {proc.stderr_text()}"
    summary = json.loads(line)
    pids = {c["name"]: c["pid"] for c in summary["children"]}
    assert set(pids) == {"router", "echo"} and summary["router"] == ep
    return proc, ep, pids


def wait_alive(ep: str, proc: Proc) -> dict:
    """``{service: pid}`` once the router and echo have liveliness tokens and answer who they are.

    A loaded machine can miss an info reply inside one listing's timeout; the pid is then
    unknown (None) for that listing, so we list again rather than compare a missing pid.
    """
    with open_session(client_config(ep), wait_connected_s=10) as s:

        def alive():
            assert proc.popen.poll() is None, proc.stderr_text()
            found = {a.service: a.pid for a in list_alive(s, 1.0)}
            known = {name for name, pid in found.items() if pid is not None}
            return found if {"router", "echo"} <= known else None
        return wait_until(alive, 20, what="router and echo to be alive")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_to_up_stops_every_process_within_2_s(tmp_path, sig):
    proc, ep, pids = start_up(tmp_path)
    with proc:
        alive = wait_alive(ep, proc)
        assert alive["echo"] == pids["echo"] and alive["router"] == pids["router"]
        assert all(os.getpgid(p) == p for p in pids.values())  # each in its own group
        t0 = time.monotonic()
        proc.popen.send_signal(sig)
        rc = proc.popen.wait(10)
        elapsed = time.monotonic() - t0
        assert rc == 0, proc.stderr_text()
        assert elapsed < 2.0, f"nbv up took {elapsed:.2f} s to stop"
        assert not [n for n, p in pids.items() if pid_running(p)], "orphans left"
        assert "still running" not in proc.stderr_text()  # exited cleanly, no SIGKILL needed


def _environ(pid: int) -> dict:
    raw = open(f"/proc/{pid}/environ", "rb").read().split(b"\0")
    return dict(e.decode().split("=", 1) for e in raw if b"=" in e)


@pytest.mark.parametrize(("threads", "preset", "want"), [
    (None, None, "1"),   # the default config: one compute thread per child
    (0, None, None),     # 0: the libraries' own defaults, nothing set
    (3, "2", "2"),       # a variable the user set wins over the config
])
def test_children_get_the_configured_compute_threads(tmp_path, monkeypatch, threads, preset,
                                                     want):
    for k in THREAD_ENV:
        monkeypatch.delenv(k, raising=False)
    if preset is not None:
        monkeypatch.setenv("OMP_NUM_THREADS", preset)
    proc, ep, pids = start_up(tmp_path, supervisor="" if threads is None
                              else f"threads = {threads}\n")
    with proc:
        env = _environ(pids["echo"])
        assert env.get("OMP_NUM_THREADS") == want
        if preset is None:
            assert [env.get(k) for k in THREAD_ENV] == [want] * len(THREAD_ENV)
        proc.popen.send_signal(signal.SIGTERM)
        proc.popen.wait(10)


def test_children_die_with_a_killed_supervisor(tmp_path):
    proc, ep, pids = start_up(tmp_path)
    with proc:
        wait_alive(ep, proc)
        proc.popen.kill()  # no chance to forward anything: PR_SET_PDEATHSIG must do it
        proc.popen.wait(5)
        wait_until(lambda: not any(pid_running(p) for p in pids.values()), 2.0,
                   what="children of the killed supervisor to exit")


def test_a_crashed_child_stops_the_rest_and_up_exits_1(tmp_path):
    # restart = "never": the behaviour of nbv up before the restart policy, exactly
    proc, ep, pids = start_up(tmp_path, supervisor='restart = "never"\n')
    with proc:
        wait_alive(ep, proc)
        os.kill(pids["echo"], signal.SIGKILL)
        assert proc.popen.wait(10) == 1
        assert f"echo (pid {pids['echo']}) exited with code -9" in proc.stderr_text()
        assert not pid_running(pids["router"])


def test_up_refuses_services_whose_modules_are_missing_before_starting_anything():
    registry = {**SERVICES, "ghost": "services.ghost.main:main"}
    with pytest.raises(ValueError, match=r"cannot start ghost \(services.ghost.main\): "
                                         "module not found"):
        check_services(["echo", "ghost"], registry)
    check_services(["echo", "planner"], SERVICES)  # every registered service exists now


def test_service_checks_and_endpoint_parsing():
    check_services(["echo"], SERVICES)
    with pytest.raises(ValueError, match=r"unknown service\(s\) \['lidar'\]"):
        check_services(["echo", "lidar"], SERVICES)
    assert router_address("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert router_address("tcp/[::1]:7000") == ("::1", 7000)
    with pytest.raises(ValueError, match="expected tcp/<host>:<port>"):
        router_address("udp/127.0.0.1:7447")
    assert set(load_config().services) <= set(SERVICES)  # every configured service registered


def test_up_refuses_a_router_port_that_is_already_taken(tmp_path):
    import socket

    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        ep = loopback(squatter.getsockname()[1])
        proc = Proc(["up", "--config", up_config(tmp_path, ep), "--services", "echo", "--json"],
                    stdout=subprocess.PIPE)
        with proc:
            assert proc.popen.wait(30) == 1
            report = json.loads(proc.popen.stdout.read())
            assert report["children"] == []
            assert f"something already listens on {ep}" in report["error"]
