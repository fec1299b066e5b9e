"""Several hosts, for real (issue 6, item 6): Linux network namespaces joined by veth pairs.

Three namespaces made (and removed) by the test, with private addresses that exist only in
them: ``<ns>r`` holds a bridge ``br0`` at 10.231.7.1/24 and ``nbv router --listen
tcp/10.231.7.1:7447``; ``<ns>s`` (10.231.7.2) the scanner; ``<ns>c`` (10.231.7.3) fusion,
grasp, planner, recorder and the client (`nbv demo --connect`). The host's own interfaces
and routes are never touched: every link is created inside a test namespace (``ip -n``).

Two searches: one undisturbed, one during which the router is killed and started again; both
must end with the grasp the in-process loop finds. Skips, saying why, where network
namespaces cannot be made (not root, no ``ip``, a container without CAP_SYS_ADMIN).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest
from helpers_zenoh import ENTRY, REPO, child_env

pytestmark = pytest.mark.integration

SUBNET = "10.231.7"
ROUTER_IP, SCANNER_IP, COMPUTE_IP = f"{SUBNET}.1", f"{SUBNET}.2", f"{SUBNET}.3"
ENDPOINT = f"tcp/{ROUTER_IP}:7447"
SEED = 0
#: The stone reaches this quality at its 10th view: a search long enough to restart the
#: router in the middle of it.
OBJECT, THRESHOLD = "stone", 0.795


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check,
                          timeout=10)


def netns_unavailable() -> str | None:
    """Why namespaces cannot be used here, or ``None``."""
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_SYS_ADMIN); running as uid " \
               f"{os.geteuid()}"
    probe = f"nbvprobe{os.getpid()}"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


class Net:
    """The three namespaces, their links, and the processes started in them."""

    def __init__(self):
        tag = f"nbv{os.getpid() % 100000}"
        self.r, self.s, self.c = f"{tag}r", f"{tag}s", f"{tag}c"
        self.procs: list[tuple[str, subprocess.Popen, object]] = []

    def create(self) -> None:
        for ns in (self.r, self.s, self.c):
            ip("netns", "add", ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("-n", self.r, "link", "add", "br0", "type", "bridge")
        ip("-n", self.r, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        ip("-n", self.r, "link", "set", "br0", "up")
        for ns, addr, end in ((self.s, SCANNER_IP, "vs"), (self.c, COMPUTE_IP, "vc")):
            # Made inside the router's namespace with the peer moved straight into ``ns``.
            ip("-n", self.r, "link", "add", f"{end}0", "type", "veth", "peer", "name",
               f"{end}1", "netns", ns)
            ip("-n", self.r, "link", "set", f"{end}0", "master", "br0", "up")
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", f"{end}1")
            ip("-n", ns, "link", "set", f"{end}1", "up")

    def start(self, ns: str, name: str, *args: str, stdout=subprocess.DEVNULL):
        err = tempfile.TemporaryFile()
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", ENTRY, *args],
                             cwd=REPO, env=child_env(), stdin=subprocess.DEVNULL,
                             stdout=stdout, stderr=err)
        self.procs.append((name, p, err))
        return p

    def stderr(self, p) -> str:
        for _, q, err in self.procs:
            if q is p:
                err.seek(0)
                return err.read().decode("utf-8", errors="replace")
        return ""

    def start_router(self):
        p = self.start(self.r, "router", "router", "--listen", ENDPOINT, "--log-level",
                       "WARNING")
        deadline = time.monotonic() + 20
        while True:
            probe = subprocess.run(["ip", "netns", "exec", self.c, sys.executable, "-c",
                                    f"import socket; socket.create_connection(('{ROUTER_IP}'"
                                    ", 7447), timeout=0.5)"], capture_output=True, timeout=10)
            if probe.returncode == 0:
                return p
            assert p.poll() is None, f"router exited: {self.stderr(p)}"
            assert time.monotonic() < deadline, "the router's port never accepted"
            time.sleep(0.1)

    def close(self) -> None:
        for _, p, _err in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for _, p, err in reversed(self.procs):
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            err.close()
        for ns in (self.r, self.s, self.c):
            ip("netns", "del", ns, check=False)


def in_process_reference():
    import argparse

    from common.params import LoopParams, PerceptionParams
    from services.commands.scan import scanner_from_args
    from services.planner.loop import run_search
    from services.planner.planner import make_strategy

    scanner = scanner_from_args(argparse.Namespace(object=OBJECT, seed=SEED))
    row = scanner.view_sphere.index_of((0.0, 45.0))
    loop = LoopParams(criterion="report", quality_threshold=THRESHOLD)
    return run_search(scanner, row, make_strategy("seed", loop), loop,
                      PerceptionParams()).result


def demo(net: Net):
    return net.start(net.c, "demo", "demo", "--connect", ENDPOINT, "--json", "--seed",
                     str(SEED), "--criterion", "report", "--threshold", str(THRESHOLD),
                     "--timeout", "90",
                     stdout=subprocess.PIPE)


def finish(net: Net, p) -> dict:
    out, _ = p.communicate(timeout=150)
    assert p.returncode == 0, f"demo exited {p.returncode}: {net.stderr(p)[-3000:]}"
    return json.loads(out)


def assert_same(doc: dict, ref) -> None:
    assert doc["success"] and doc["grasp"] is not None, doc["reason"]
    assert [v["id"] for v in doc["views"]] == [v["id"] for v in ref.views]
    assert abs(doc["grasp"]["quality"] - ref.grasp.quality) <= 1e-9


def test_a_search_across_namespaces_survives_a_router_restart(tmp_path):
    why = netns_unavailable()
    if why is not None:
        pytest.skip(f"network namespaces unavailable: {why}")
    ref = in_process_reference()
    net = Net()
    try:
        net.create()
        t0 = time.perf_counter()
        router = net.start_router()
        connect = ["--connect", ENDPOINT, "--log-level", "INFO"]
        net.start(net.s, "scanner", "serve", "scanner", *connect, "--object", OBJECT,
                  "--seed", str(SEED))
        for name in ("fusion", "grasp"):
            net.start(net.c, name, "serve", name, *connect)
        # --step-delay spreads the search over seconds, so the router kill below lands inside
        # it even when a search alone would take well under a second (an idle machine).
        net.start(net.c, "planner", "serve", "planner", *connect, "--retry-interval",
                  str(RETRY_S), "--step-delay", str(STEP_DELAY_S))
        net.start(net.c, "recorder", "serve", "recorder", *connect, "--out-dir",
                  str(tmp_path / "runs"))
        first = finish(net, demo(net))
        t_first = time.perf_counter() - t0
        assert_same(first, ref)

        t1 = time.perf_counter()
        p = demo(net)
        deadline = time.monotonic() + 60
        while "; run demo-" not in net.stderr(p):
            assert p.poll() is None, net.stderr(p)
            assert time.monotonic() < deadline, "the second demo never started its run"
            time.sleep(0.02)
        # Into the search by a share of an undisturbed one, so the kill lands mid-run on a
        # slow machine too (checked below against the run's own duration).
        delay_s = RESTART_SHARE * first["run_s"]
        time.sleep(delay_s)
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        t_down = time.perf_counter()
        router = net.start_router()
        down_s = time.perf_counter() - t_down
        second = finish(net, p)
        t_second = time.perf_counter() - t1
        print(f"\nnetns: 3 namespaces, router at {ENDPOINT}; first search "
              f"{first['run_s']:.2f} s ({t_first:.1f} s with start-up), second search "
              f"{second['run_s']:.2f} s with the router killed {delay_s:.2f} s into it "
              f"and back after {down_s:.1f} s ({t_second:.1f} s in all); "
              f"{len(second['views'])} views, grasp quality {second['grasp']['quality']:.3f}")
        assert_same(second, ref)
        assert second["run_s"] > delay_s + 0.1, "the router restart missed the search"
        dead = [(n, q.returncode) for n, q, _ in net.procs if n not in ("demo", "router")
                and q.poll() is not None]
        assert dead == []
        log = "\n".join(net.stderr(q) for n, q, _ in net.procs if n == "planner")
        print(f"netns: the planner asked the scanner again {log.count('asking again')} "
              f"time(s) while no scanner was reachable, and re-sent "
              f"{log.count('re-sending')} step(s) whose answer was lost")
    except Exception:
        for n, q, _ in net.procs:  # what each host said, to see where the run stalled
            print(f"--- {n} (pid {q.pid})\n{net.stderr(q)[-3000:]}")
        raise
    finally:
        net.close()
    left = ip("netns", "list").stdout
    assert net.r not in left and net.s not in left and net.c not in left


#: The planner re-sends a step not answered within this (the default, 10 s, would make the
#: disturbed search take 10 s longer; the behaviour is the same).
RETRY_S = 3.0
#: Pause between the planner's steps, seconds (the search takes ~10 views).
STEP_DELAY_S = 0.3
#: When to kill the router, as a share of the undisturbed search's duration.
RESTART_SHARE = 0.4


#: A fourth namespace for the pool test: a second compute host.
SECOND_IP = f"{SUBNET}.4"


class PoolNet(Net):
    """:class:`Net` plus ``<ns>d`` (10.231.7.4), a second compute host on the bridge."""

    def __init__(self):
        super().__init__()
        self.d = self.r[:-1] + "d"

    def create(self) -> None:
        super().create()
        ip("netns", "add", self.d)
        ip("-n", self.d, "link", "set", "lo", "up")
        ip("-n", self.r, "link", "add", "vd0", "type", "veth", "peer", "name", "vd1", "netns",
           self.d)
        ip("-n", self.r, "link", "set", "vd0", "master", "br0", "up")
        ip("-n", self.d, "addr", "add", f"{SECOND_IP}/24", "dev", "vd1")
        ip("-n", self.d, "link", "set", "vd1", "up")

    def close(self) -> None:
        super().close()
        ip("netns", "del", self.d, check=False)


def test_a_pool_across_two_namespaces_survives_losing_a_worker_of_each_kind(tmp_path):
    """Issue 14: two robots' scanners in one namespace, a fusion, grasp and planner worker in
    each of two compute namespaces (one run-log directory: the namespaces share the
    filesystem, as hosts would share a network filesystem); six concurrent runs, and the
    fusion and grasp workers owning most of them killed (-9) while the runs are in progress.
    Every run ends with the in-process loop's grasp, no scan lost or done twice, and the
    survivors took the runs over."""
    why = netns_unavailable()
    if why is not None:
        pytest.skip(f"network namespaces unavailable: {why}")
    from common.pool import hrw_owner
    from services.bench.fleet import audit, fleet_cells, fleet_runs, reference

    cells = fleet_cells(2, data_dir="")  # block and stone: built in, no data needed
    plan = fleet_runs(cells, 6, "netns-pool", "report")
    refs = {r.run_id: reference(r) for r in plan}
    run_log = tmp_path / "runlog"
    net = PoolNet()
    hosts = {"c": None, "d": None}
    try:
        net.create()
        hosts = {"c": net.c, "d": net.d}
        net.start_router()
        common = ["--connect", ENDPOINT, "--log-level", "WARNING", "--run-log", str(run_log)]
        for cell in cells:
            net.start(net.s, f"scanner-{cell.robot}", "serve", "scanner", *common,
                      "--instance", f"scanner-{cell.robot}", *cell.scanner_argv())
        workers = {}
        for host, ns in hosts.items():
            for service in ("fusion", "grasp", "planner"):
                extra = {"planner": ["--retry-interval", "1.0", "--step-delay", "1.0"],
                         "grasp": ["--no-executable"]}.get(service, [])
                workers[f"{service}-{host}"] = net.start(
                    ns, f"{service}-{host}", "serve", service, *common, "--instance",
                    f"{service}-{host}", *extra)
        # the client: a process in the compute namespace (Net.start runs `nbv` commands)
        err = tempfile.TemporaryFile()
        client = subprocess.Popen(
            ["ip", "netns", "exec", net.c, sys.executable, "-m", "services.bench.fleet",
             "--connect", ENDPOINT, "--robots", "2", "--runs", "6", "--tag", "netns-pool",
             "--criterion", "report",
             "--expect", "scanner=2,fusion=2,grasp=2,planner=2"],
            cwd=REPO, env=dict(child_env(), NBV_DATA_DIR=""), stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=err)
        net.procs.append(("client", client, err))
        ids = [r.run_id for r in plan]

        # the fusion and grasp workers of the longest run (the stone's from azimuth 180, 7 views
        # under session 12's defaults): in progress when the kill lands, whatever the others do
        longest = max(ids, key=lambda i: len(refs[i].views))
        assert len(refs[longest].views) >= 4
        victims = [hrw_owner(longest, [f"{service}-{h}" for h in hosts])
                   for service in ("fusion", "grasp")]
        deadline = time.monotonic() + 120
        while "sent" not in net.stderr(client):
            assert client.poll() is None, net.stderr(client)
            assert time.monotonic() < deadline, "the client never sent its runs"
            time.sleep(0.05)
        # kill once the victims have taken the longest run's first step (the run logs are on
        # the shared filesystem) and before it ends (1 s between steps, 4 or more views)
        from common.runlog import log_path, read_records

        class _First:
            views = ()

        def first_step_done() -> bool:
            a = audit(run_log, longest, _First)
            return victims[0] in a["fusion_workers"] and victims[1] in a["grasp_workers"]

        while not first_step_done():
            assert client.poll() is None, net.stderr(client)
            assert time.monotonic() < deadline, "the longest run never took its first step"
            time.sleep(0.05)
        planner_log = log_path(run_log, longest, "planner")
        assert not any(r.kind == "result" for r in read_records(planner_log))
        for v in victims:
            workers[v].send_signal(signal.SIGKILL)
            workers[v].wait(5)
        out, _ = client.communicate(timeout=240)
        assert client.returncode == 0, net.stderr(client)[-3000:]
        got = json.loads(out)
        for run in plan:
            g, ref = got[run.run_id], refs[run.run_id]
            assert g["success"] and ref.success, g["reason"]
            assert g["views"] == [v["id"] for v in ref.views], (run.run_id, g, ref.views)
            assert abs(g["quality"] - ref.grasp.quality) <= 1e-9
            assert max(abs(x - y) for x, y in zip(g["p1"] + g["p2"],
                                                  [*ref.grasp.p1, *ref.grasp.p2],
                                                  strict=True)) <= 1e-9

            class _R:  # what audit() reads of a RunResult
                views = [{"id": v} for v in g["views"]]

            a = audit(run_log, run.run_id, _R)
            assert (a["lost"], a["duplicated"]) == (0, 0), (run.run_id, a)
        takeovers = {v: sum(net.stderr(q).count(f"taking over run {longest} from {v}")
                            for n, q, _ in net.procs if n.split("-")[0] == v.split("-")[0])
                     for v in victims}
        print(f"\nnetns pool: 4 namespaces, workers in {net.c} and {net.d}; killed "
              f"{victims} mid-run; takeovers logged by the survivors: {takeovers}")
        assert all(takeovers.values()), takeovers
    except Exception:
        for n, q, _ in net.procs:
            print(f"--- {n} (pid {q.pid})\n{net.stderr(q)[-3000:]}")
        raise
    finally:
        net.close()
    left = ip("netns", "list").stdout
    assert not any(ns in left for ns in (net.r, net.s, net.c, net.d))
