"""A fleet on one host (issue 14): R robot cells, each a scanner with its own robot id and
object, and K workers of each pooled service (fusion, grasp, planner) around one router;
concurrent grasp searches, each compared with the in-process loop, and every scan audited
from the run logs (``nbv bench --fleet``, ``tests/test_fleet.py``).

Every process is a real child (``python -m services.runtime.cli``) on a free loopback port,
multicast off, all writing their run logs under one directory (the pool's survivors resume
from it) and their stderr to ``<log_dir>/<instance>.log`` (where a takeover is logged).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RobotCell", "FleetRun", "Fleet", "fleet_cells", "fleet_runs", "reference",
           "audit", "same_search", "run_concurrently", "bench_fleet", "POOLED"]

#: The services that form pools (K workers each).
POOLED = ("fusion", "grasp", "planner")
_DATA_OBJECTS = (
    ("ycb-meshes/YcbFoamBrick/textured_simple_reoriented.obj", ()),
    ("ycb-meshes/YcbGelatinBox/textured_simple_reoriented.obj", ()),
    ("ycb-meshes/YcbPottedMeatCan/textured_simple_reoriented.obj", ()),
    ("ycb-meshes/YcbTomatoSoupCan/textured_simple_reoriented.obj", ()),
    ("stanford-bunny-mesh/bun_zipper_res3.ply", ("--up", "y")),
    ("stanford-bunny-mesh/bun_zipper_res4.ply", ("--up", "y")),
)
#: Cross-process tolerance on grasp points and qualities (open3d's threaded sums).
TOL = 1e-9


@dataclass(frozen=True)
class RobotCell:
    """One robot: its id, the object in front of its scanner and the scanner's flags."""

    robot: str
    source: str
    seed: int = 0
    extra: tuple = ()

    def scanner_argv(self) -> list[str]:
        return ["--robot", self.robot, "--object", self.source, "--seed", str(self.seed),
                *self.extra]

    def scanner(self):
        """The in-process :class:`Scanner` the service builds from the same flags."""
        from common.params_cli import scanner_params_from_args
        from services.scanner.main import add_args
        from services.scanner.scanner import Scanner

        parser = argparse.ArgumentParser()
        add_args(parser)
        return Scanner.from_params(scanner_params_from_args(parser.parse_args(
            self.scanner_argv())))


def alive_counts(session, keys) -> dict[str, int]:
    """``{service: live instances}`` from one liveliness listing."""
    from collections import Counter

    from common.transport import list_alive

    return dict(Counter(a.service for a in list_alive(session, 1.0, keys=keys)))


@dataclass(frozen=True)
class FleetRun:
    run_id: str
    cell: RobotCell
    initial_azimuth_deg: float
    object: str = ""
    #: ``None``: the planner's default (``LoopParams.criterion``)
    criterion: str | None = None

    def request(self):
        from common.messages import RunRequest
        return RunRequest(self.run_id, object=self.object, robot=self.cell.robot,
                          initial_azimuth_deg=self.initial_azimuth_deg,
                          criterion=self.criterion)


def fleet_cells(n: int, data_dir: str | os.PathLike | None = None) -> list[RobotCell]:
    """``n`` robots with different objects: the built-in block and stone, then the meshes of
    ``data_dir`` (``$NBV_DATA_DIR``) that exist; beyond those, the same objects again under
    another scanner seed (another noise and pose error)."""
    data_dir = data_dir or os.environ.get("NBV_DATA_DIR")
    sources = [("block", ()), ("stone", ())]
    if data_dir:
        sources += [(str(Path(data_dir) / rel), extra) for rel, extra in _DATA_OBJECTS
                    if (Path(data_dir) / rel).is_file()]
    return [RobotCell(f"cell{k}", sources[k % len(sources)][0], seed=k // len(sources),
                      extra=tuple(sources[k % len(sources)][1])) for k in range(n)]


def fleet_runs(cells: list[RobotCell], n_runs: int, tag: str = "run",
               criterion: str | None = None) -> list[FleetRun]:
    """``n_runs`` runs spread over the robots (round robin), from azimuth 0 then 90 then 180
    ... on each robot's successive runs; objects named as each scanner names them;
    ``criterion`` ``None``: the planner's default."""
    names = {c.robot: c.scanner().name for c in cells}
    out = []
    for k in range(n_runs):
        cell = cells[k % len(cells)]
        az = 90.0 * ((k // len(cells)) % 4)
        out.append(FleetRun(f"{tag}-{cell.robot}-{k}", cell, az, names[cell.robot],
                            criterion))
    return out


def reference(run: FleetRun):
    """The in-process loop's ``RunResult`` for ``run`` (services/planner/loop.py run_search),
    with the perception defaults the grasp and fusion services run with."""
    from common.params import PerceptionParams
    from services.planner.loop import run_search
    from services.planner.planner import make_strategy
    from services.planner.requests import initial_row, loop_params

    req = run.request()
    scanner = run.cell.scanner()
    loop = loop_params(req)
    row = initial_row(scanner.view_sphere, req)
    perception = PerceptionParams(executable_search=loop.criterion == "executable")
    return run_search(scanner, row, make_strategy(req.strategy, loop, seed=req.seed), loop,
                      perception, run_id=run.run_id).result


def same_search(got, ref, tol: float = TOL) -> bool:
    """Same views (ids), same success, same grasp points and quality within ``tol``."""
    import numpy as np

    if [v["id"] for v in got.views] != [v["id"] for v in ref.views] or \
            got.success != ref.success:
        return False
    if ref.grasp is None or got.grasp is None:
        return ref.grasp is None and got.grasp is None
    return bool(np.allclose(got.grasp.p1, ref.grasp.p1, rtol=0, atol=tol) and
                np.allclose(got.grasp.p2, ref.grasp.p2, rtol=0, atol=tol) and
                abs(got.grasp.quality - ref.grasp.quality) <= tol)


def audit(run_log, run_id: str, result) -> dict:
    """What the run logs say about one run's scans.

    ``captures``/``fused``: ``view_id -> count`` from scanner.log / fusion.log ``scan``
    records; ``graspsets``: ``views tuple -> count`` from grasp.log; ``lost``: views of the
    result never captured, or captured and never fused; ``duplicated``: extra captures, extra
    fusions and extra grasp answers; ``fusion_workers``/``grasp_workers``: who processed them,
    in order.
    """
    from common.runlog import log_path, read_records

    def records(service):
        path = log_path(run_log, run_id, service)
        return read_records(path) if path.exists() else []

    captures: dict = {}
    replays = 0
    for r in records("scanner"):
        if r.kind == "scan":
            captures[r.data["view_id"]] = captures.get(r.data["view_id"], 0) + 1
        elif r.kind == "replay":
            replays += 1
    fused: dict = {}
    fusion_workers = []
    for r in records("fusion"):
        if r.kind == "scan":
            fused[r.data["view_id"]] = fused.get(r.data["view_id"], 0) + 1
            fusion_workers.append(r.data.get("worker", "?"))
    graspsets: dict = {}
    grasp_workers = []
    for r in records("grasp"):
        if r.kind == "grasps":
            key = tuple(r.data["views"])
            graspsets[key] = graspsets.get(key, 0) + 1
            grasp_workers.append(r.data.get("worker", "?"))
    views = [v["id"] for v in result.views]
    lost = sum(1 for v in views if captures.get(v, 0) == 0 or fused.get(v, 0) == 0)
    duplicated = (sum(c - 1 for c in captures.values() if c > 1) +
                  sum(c - 1 for c in fused.values() if c > 1) +
                  sum(c - 1 for c in graspsets.values() if c > 1) +
                  sum(1 for v in captures if v not in views))
    return {"captures": captures, "replays": replays, "fused": fused, "graspsets": graspsets,
            "lost": lost, "duplicated": duplicated, "fusion_workers": fusion_workers,
            "grasp_workers": grasp_workers}


@dataclass
class Fleet:
    """The router, one scanner per cell and ``workers`` of each pooled service, as children.

    Instances are named ``<service>-<k>`` (``--instance``); scanners ``scanner-<robot>``.
    """

    cells: list
    workers: int = 2
    run_log: Path | None = None
    log_dir: Path | None = None
    planner_args: tuple = ("--retry-interval", "3.0", "--stage-timeout", "60")
    #: e.g. ``("--no-executable",)`` for runs judged by the report's Q only (faster)
    grasp_args: tuple = ()
    log_level: str = "WARNING"
    endpoint: str = ""
    procs: dict = field(default_factory=dict)
    argv: dict = field(default_factory=dict)
    _tmp: object = None

    def __post_init__(self):
        if self.run_log is None or self.log_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="nbv-fleet-")
            base = Path(self._tmp.name)
            self.run_log = self.run_log or base / "runlog"
            self.log_dir = self.log_dir or base / "logs"
        Path(self.log_dir).mkdir(parents=True, exist_ok=True)

    def _spawn(self, name: str, args: list[str]) -> None:
        from services.runtime.supervisor import _die_with_parent_fn

        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("ZENOH_CONFIG", None)
        self.argv[name] = list(args)
        err = open(Path(self.log_dir) / f"{name}.log", "ab")
        try:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "services.runtime.cli", *args],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env,
                preexec_fn=_die_with_parent_fn())
        finally:
            err.close()

    def start(self, timeout_s: float = 120.0) -> Fleet:
        from services.runtime.stack import _free_endpoint

        self.endpoint = self.endpoint or _free_endpoint()
        self._spawn("router", ["router", "--listen", self.endpoint, "--log-level",
                               self.log_level])
        _wait_port(self.endpoint, 20.0)
        common = ["--connect", self.endpoint, "--log-level", self.log_level, "--run-log",
                  str(self.run_log)]
        for cell in self.cells:
            self._spawn(f"scanner-{cell.robot}", ["serve", "scanner", *common, "--instance",
                                                  f"scanner-{cell.robot}",
                                                  *cell.scanner_argv()])
        for service in POOLED:
            for k in range(self.workers):
                extra = list({"planner": self.planner_args,
                              "grasp": self.grasp_args}.get(service, ()))
                self._spawn(f"{service}-{k}", ["serve", service, *common, "--instance",
                                               f"{service}-{k}", *extra])
        return self

    def expected(self) -> dict:
        return {"scanner": len(self.cells), **{s: self.workers for s in POOLED}}

    def wait_ready(self, session, keys, timeout_s: float = 120.0) -> None:
        """Until every child is alive (liveliness) and each robot's scanner serves views."""
        from common.scanner_client import fetch_views
        from common.transport import TransportError

        deadline = time.monotonic() + timeout_s
        want = self.expected()
        while True:
            self.check()
            alive = alive_counts(session, keys)
            if all(alive.get(s, 0) >= n for s, n in want.items()):
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"fleet: expected {want} alive, got {alive}")
            time.sleep(0.2)
        for cell in self.cells:
            while True:
                try:
                    fetch_views(session, keys, 2.0, cell.robot)
                    break
                except TransportError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)

    def check(self) -> None:
        """``RuntimeError`` naming a child that exited on its own."""
        for name, p in self.procs.items():
            if p.poll() is not None and not getattr(p, "killed_on_purpose", False):
                raise RuntimeError(f"fleet: {name} exited with {p.returncode}: "
                                   f"{self.stderr(name)[-2000:]}")

    def restart(self, name: str) -> None:
        """Start ``name`` again with its arguments (after :meth:`kill` or a crash)."""
        if self.procs[name].poll() is None:
            raise RuntimeError(f"fleet: {name} is still running")
        self._spawn(name, self.argv[name])

    def terminate(self, name: str, timeout_s: float = 10.0) -> int:
        """SIGTERM one child, wait for it; its exit code."""
        p = self.procs[name]
        p.killed_on_purpose = True
        p.send_signal(signal.SIGTERM)
        return p.wait(timeout_s)

    def kill(self, name: str) -> None:
        """``kill -9`` one child and reap it."""
        p = self.procs[name]
        p.killed_on_purpose = True
        p.send_signal(signal.SIGKILL)
        p.wait(10)

    def stderr(self, name: str) -> str:
        path = Path(self.log_dir) / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def cpu_s(self) -> float:
        """CPU seconds (user + system) used so far by the live children."""
        return sum(self.cpu_by_service().values())

    def cpu_by_service(self) -> dict:
        """``{router, scanner, fusion, grasp, planner: CPU seconds so far}`` (live children)."""
        tick = os.sysconf("SC_CLK_TCK")
        out: dict = {}
        for name, p in self.procs.items():
            try:
                fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            kind = name.split("-", 1)[0]
            out[kind] = out.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / tick
        return out

    def stop(self, grace_s: float = 2.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def _wait_port(endpoint: str, timeout_s: float) -> None:
    import socket

    from services.runtime.supervisor import router_address

    host, port = router_address(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"fleet: the router on {endpoint} did not listen") from None
            time.sleep(0.05)


def run_concurrently(session, keys, runs: list[FleetRun], timeout_s: float = 300.0,
                     on_start=None) -> dict:
    """Send every run at once (a thread each); ``{run_id: (RunResult, seconds)}``.

    ``on_start()`` is called once every request was sent (e.g. to kill workers mid-test)."""
    from services.runtime.stack import request_run

    out: dict = {}
    errors: dict = {}

    def one(run: FleetRun) -> None:
        t0 = time.perf_counter()
        try:
            out[run.run_id] = (request_run(session, keys, run.request(), timeout_s),
                               time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001 - reported below with the run id
            errors[run.run_id] = exc

    threads = [threading.Thread(target=one, args=(r,), daemon=True) for r in runs]
    for t in threads:
        t.start()
    if on_start is not None:
        on_start()
    for t in threads:
        t.join(timeout_s + 30)
    if errors:
        raise RuntimeError(f"fleet: runs failed to complete: {errors}")
    return out


def bench_fleet(robots: int = 8, workers: int = 2, runs: int | None = None,
                criterion: str | None = None, log_level: str = "WARNING", out=None) -> dict:
    """R robots, K workers of each pooled service, ``runs`` (default 2 R) concurrent
    searches; the figures of issue 14, point 4 (seconds, CPU seconds). ``criterion``
    ``None``: the planner's default; ``"report"`` also turns the grasp workers'
    executable-grasp search off (``--no-executable``)."""
    import numpy as np

    from common.keys import KeySpace
    from common.transport import open_session
    from common.zenoh_config import make_config

    keys = KeySpace()
    cells = fleet_cells(robots)
    plan = fleet_runs(cells, runs or 2 * robots, tag=f"bench{os.getpid()}", criterion=criterion)
    refs = {r.run_id: reference(r) for r in plan}
    grasp_args = ("--no-executable",) if criterion == "report" else ()
    with Fleet(cells, workers, log_level=log_level, grasp_args=grasp_args) as fleet, \
            open_session(make_config(mode="client", connect=[fleet.endpoint]),
                         wait_connected_s=10.0) as session:
        fleet.wait_ready(session, keys)
        cpu0, t0 = fleet.cpu_by_service(), time.perf_counter()
        results = run_concurrently(session, keys, plan)
        wall, cpu1 = time.perf_counter() - t0, fleet.cpu_by_service()
        by_service = {k: (cpu1[k] - cpu0.get(k, 0.0)) / len(plan) for k in cpu1}
        cpu = sum(cpu1.values()) - sum(cpu0.values())
        audits = {rid: audit(fleet.run_log, rid, res) for rid, (res, _) in results.items()}
        log_bytes = {s: sum(p.stat().st_size for p in Path(fleet.run_log).glob(f"*/{s}.log"))
                     / len(plan) for s in ("scanner", "fusion", "grasp", "planner")}
    times = sorted(s for _, s in results.values())
    from services.planner.requests import loop_params

    doc = {"robots": robots, "workers": workers, "runs": len(plan),
           "criterion": loop_params(plan[0].request()).criterion,
           "runs_per_min": 60.0 * len(plan) / wall, "wall_s": wall,
           "p50_s": float(np.percentile(times, 50)), "p95_s": float(np.percentile(times, 95)),
           "cpu_s_per_run": cpu / len(plan),
           "cpu_s_per_run_by_service": by_service,
           "views_per_run": sum(len(res.views) for res, _ in results.values()) / len(plan),
           "run_log_bytes_per_run": log_bytes,
           "scans_lost": sum(a["lost"] for a in audits.values()),
           "scans_duplicated": sum(a["duplicated"] for a in audits.values()),
           "equal_in_process": sum(same_search(res, refs[rid])
                                   for rid, (res, _) in results.items()),
           "success": sum(res.success for res, _ in results.values()),
           "cores": os.cpu_count()}
    print(f"fleet: {robots} robots, {workers} workers per service, {len(plan)} runs "
          f"(criterion {doc['criterion']}) on "
          f"{doc['cores']} cores: {doc['runs_per_min']:.1f} runs/min, p50 {doc['p50_s']:.1f} s, "
          f"p95 {doc['p95_s']:.1f} s, {doc['cpu_s_per_run']:.2f} CPU s/run, "
          f"{doc['equal_in_process']}/{len(plan)} equal to the in-process loop, "
          f"{doc['scans_lost']} scans lost, {doc['scans_duplicated']} duplicated",
          file=out or sys.stderr)
    return doc


def client_main(argv: list[str] | None = None) -> int:
    """``python -m services.bench.fleet --connect EP --robots R --runs N --tag T --expect
    service=count,...``: wait for the fleet, send the runs of :func:`fleet_runs` at once,
    print ``sent`` on stderr once they are, then one JSON line ``{run_id: {success, views,
    quality, p1, p2, reason}}`` on stdout (a client inside a network namespace)."""
    import json

    from common.keys import KeySpace
    from common.transport import open_session
    from common.zenoh_config import make_config

    p = argparse.ArgumentParser(prog="python -m services.bench.fleet")
    p.add_argument("--connect", required=True)
    p.add_argument("--robots", type=int, required=True)
    p.add_argument("--runs", type=int, required=True)
    p.add_argument("--tag", default="run")
    p.add_argument("--criterion", default=None, choices=("report", "executable"))
    p.add_argument("--expect", default="", help="service=count,... alive before sending")
    p.add_argument("--timeout", type=float, default=240.0)
    a = p.parse_args(argv)
    keys = KeySpace()
    want = {k: int(v) for k, v in (x.split("=") for x in a.expect.split(",") if x)}
    plan = fleet_runs(fleet_cells(a.robots), a.runs, a.tag, a.criterion)
    with open_session(make_config(mode="client", connect=[a.connect]),
                      wait_connected_s=10.0) as session:
        deadline = time.monotonic() + a.timeout
        while True:
            alive = alive_counts(session, keys)
            if all(alive.get(s, 0) >= n for s, n in want.items()):
                break
            if time.monotonic() > deadline:
                print(f"fleet client: expected {want} alive, got {alive}", file=sys.stderr)
                return 2
            time.sleep(0.2)
        time.sleep(1.0)  # the pools' members see each other (common.pool.READY_DELAY_S)
        results = run_concurrently(session, keys, plan, a.timeout,
                                   on_start=lambda: print("sent", file=sys.stderr, flush=True))
    print(json.dumps({rid: {"success": r.success, "reason": r.reason,
                            "views": [v["id"] for v in r.views],
                            "quality": None if r.grasp is None else r.grasp.quality,
                            "p1": None if r.grasp is None else r.grasp.p1.tolist(),
                            "p2": None if r.grasp is None else r.grasp.p2.tolist()}
                      for rid, (r, _) in results.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(client_main())
