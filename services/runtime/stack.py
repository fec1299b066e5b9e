"""A running process set for a grasp search: the router and the pipeline services, started as
children (:func:`start_stack`) or found behind a router (:func:`connect_stack`), and the client
calls a search needs (:func:`wait_ready`, :func:`request_run`)."""

from __future__ import annotations

import queue
import signal
import socket
import time
import uuid
from dataclasses import dataclass, replace

__all__ = ["demo_config", "Stack", "start_stack", "connect_stack", "wait_ready", "request_run",
           "make_run_id"]


def _free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def demo_config(config_path=None, *, endpoint: str | None = None, obj: str = "block",
                seed: int = 0, out_dir: str = "runs"):
    """The ``nbv up`` config of a demo: the (default) config on ``endpoint`` (default: a free
    loopback port) with the scanner holding ``obj`` at ``seed`` and the recorder writing to
    ``out_dir``. Flags are appended, so they win over the config's own."""
    from common.config import ServiceSpec, load_config
    from common.zenoh_config import check_endpoint

    config = load_config(config_path)
    log = ["--run-log", str(out_dir)]
    extra = {"scanner": ["--object", obj, "--seed", str(int(seed)), *log],
             "fusion": log, "grasp": log, "planner": log,
             "recorder": ["--out-dir", str(out_dir)]}
    services = dict(config.services)
    from services.registry import pipeline

    for name in pipeline():
        spec = services.get(name, ServiceSpec(name))
        services[name] = replace(spec, enabled=True, args=(*spec.args, *extra.get(name, ())))
    router = replace(config.router, endpoint=check_endpoint(endpoint or _free_endpoint()))
    return replace(config, router=router, services=services)


@dataclass
class Stack:
    """A started process set (:class:`Supervisor`), or none (``sup=None``: services that run
    elsewhere), and how to reach it."""

    sup: object | None
    endpoint: str
    keys: object
    stop_signal: int | None = None

    @property
    def children(self) -> list:
        return [] if self.sup is None else self.sup.children

    @property
    def signalled(self) -> int | None:
        return self.stop_signal if self.sup is None else self.sup.stop_signal

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` on a stop signal, ``RuntimeError`` if a child died."""
        if self.signalled is not None:
            raise KeyboardInterrupt(signal.Signals(self.signalled).name)
        for child in self.children:
            rc = child.proc.poll()
            if rc is not None:
                raise RuntimeError(f"{child.name} (pid {child.pid}) exited with code {rc}")

    def stop(self) -> None:
        if self.sup is not None:
            self.sup.stop(self.sup.stop_signal or signal.SIGTERM)


def connect_stack(endpoint: str, prefix: str = "nbv") -> Stack:
    """A :class:`Stack` for services already running behind the router at ``endpoint``."""
    from common.keys import KeySpace
    from common.zenoh_config import check_endpoint

    stack = Stack(None, check_endpoint(endpoint), KeySpace(prefix))

    def on_signal(signum, _frame):
        stack.stop_signal = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stack


def start_stack(config, log_level: str = "WARNING") -> Stack:
    """Start the router and the pipeline (``services.registry.pipeline()``), before any zenoh
    session (``preexec_fn`` needs a single-threaded parent). SIGINT/SIGTERM set
    ``sup.stop_signal``; call :meth:`Stack.stop`."""
    from common.keys import KeySpace
    from services.registry import entries, pipeline
    from services.runtime.supervisor import Supervisor

    sup = Supervisor(config, list(pipeline()), entries(), log_level)
    sup.install_handlers()
    try:
        sup.start()
    except RuntimeError:
        sup.stop()
        raise
    return Stack(sup, config.router.endpoint, KeySpace(config.prefix))


def _deadline_loop(timeout_s: float, what: str, check=None, interval_s: float = 0.05):
    """Yield until the caller breaks; ``TimeoutError`` naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        if check is not None:
            check()
        yield
        if time.monotonic() >= deadline:
            raise TimeoutError(f"expected {what} within {timeout_s:g} s")
        time.sleep(interval_s)


def wait_ready(session, keys, timeout_s: float = 30.0, check=None, robot: str = "") -> None:
    """Wait until every pipeline service is alive, the scanner (of ``robot``) serves its
    views and the recorder answers (its subscription is declared before its status
    queryable).

    Raises
    ------
    TimeoutError
        Naming what was still missing after ``timeout_s``.
    """
    from common.scanner_client import fetch_views
    from common.transport import TransportError, list_alive
    from services.recorder.main import fetch_recordings
    from services.registry import pipeline

    missing = "every service"
    # A listing, not a liveliness subscriber (common.transport.AliveWatch): with one declared
    # in the caller's session, later liveliness queries of that session came back empty at
    # times (tests/test_reliability_hostile.py failed 1-2 of 5 runs; zenoh 1.x, not
    # understood), and the caller's session is not ours to change.
    try:
        for _ in _deadline_loop(timeout_s, "the services to be ready", check):
            alive = {a.service for a in list_alive(session, 1.0, keys=keys)}
            absent = [s for s in pipeline() if s not in alive]
            if absent:
                missing = f"service(s) {', '.join(absent)} (alive: {sorted(alive)})"
                continue
            try:
                fetch_views(session, keys, 2.0, robot)
                fetch_recordings(session, keys, 2.0)
            except TransportError as exc:
                missing = str(exc)
                continue
            return
    except TimeoutError as exc:
        raise TimeoutError(f"{exc}; still missing: {missing}") from None


def make_run_id(tag: str = "run") -> str:
    return f"{tag}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


def request_run(session, keys, req, timeout_s: float = 120.0, on_best=None, check=None):
    """Send ``req`` to the planner and return the run's ``RunResult``.

    The result subscription is declared before the request, so it cannot be missed. A planner
    whose queryable is not declared yet (``NoResponderError``) is retried until the deadline.
    """
    from common.messages import Grasp, RunRequest, RunResult
    from common.transport import NoResponderError, request, subscribe

    results: queue.Queue = queue.Queue()
    with subscribe(session, keys.result(req.run_id), results.put, RunResult), \
            subscribe(session, keys.best_grasp(req.run_id), on_best or (lambda g: None), Grasp):
        for _ in _deadline_loop(min(timeout_s, 10.0), "the planner to accept the run", check):
            try:
                request(session, keys.run_request(), req, RunRequest, timeout_s=10.0)
                break
            except NoResponderError:
                continue
        for _ in _deadline_loop(timeout_s, f"the result of run {req.run_id} on "
                                           f"{keys.result(req.run_id)}", check, 0.0):
            try:
                return results.get(timeout=0.05)
            except queue.Empty:
                continue
