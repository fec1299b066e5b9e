"""``nbv up``: start the router and the services as child processes, stop them all together.

Children run ``python -m <entry_module> router|serve <name> ...`` on loopback, each in its own
process group (so a signal reaches anything it spawns) and, on Linux, with
``PR_SET_PDEATHSIG`` so they get SIGTERM if the supervisor itself dies. On SIGINT/SIGTERM the
supervisor forwards the signal to every child, waits ``grace_s`` and SIGKILLs what is left, then
reaps them all: no orphan outlives ``nbv up``.

If a child exits on its own, the restart policy decides (``[supervisor] restart``, per child
``[router] restart`` / ``[services.<name>] restart``):

* ``on-failure`` (the default): a child that failed (non-zero exit code, or killed by a signal)
  is started again with the same command line after ``restart_delay_s``, doubled for each
  restart of it within the last ``restart_window_s`` (capped at ``restart_delay_max_s``); the
  others keep running. A child that would need more than ``restart_max`` restarts within the
  window makes the supervisor give up: it stops the others and ``nbv up`` exits 1 naming it.
* ``never``, or a child that exited 0 (not a failure): the others are stopped and ``nbv up``
  exits 1 naming it.

Every child gets ``NBV_RESTARTS=<n>`` (how many times it has been restarted) in its
environment; it reports that in its liveliness info, which is how ``nbv status`` shows restarts.

The supervisor opens no zenoh session: it stays single-threaded, which ``preexec_fn`` needs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.util
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field

from common.config import RESTARTS_ENV, NbvConfig

__all__ = ["Child", "Supervisor", "check_services", "router_address"]

log = logging.getLogger("nbv.up")

_PR_SET_PDEATHSIG = 1


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen
    #: How many times this child was restarted before this process (0: the first start).
    restarts: int = 0
    #: ``time.monotonic()`` of its restarts within the restart window (for the give-up rule).
    recent: list[float] = field(default_factory=list)
    #: When it failed and is waiting for its restart: ``time.monotonic()`` of that restart.
    restart_at: float | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid


def exit_text(rc: int) -> str:
    """``"code 1"``, or ``"code -9 (SIGKILL)"`` for a child killed by a signal."""
    if rc < 0:
        try:
            return f"code {rc} ({signal.Signals(-rc).name})"
        except ValueError:
            pass
    return f"code {rc}"


def router_address(endpoint: str) -> tuple[str, int]:
    """``(host, port)`` of a ``tcp/<host>:<port>`` or ``tls/<host>:<port>`` endpoint, or
    ``ValueError``."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("#")[0].split("?")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not host or not port.isdigit():
        raise ValueError(f"router endpoint: expected tcp/<host>:<port> or tls/<host>:<port>, "
                         f"got {endpoint!r}")
    return host.strip("[]"), int(port)


def _accepting(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def check_services(names: list[str], registry: dict[str, str]) -> None:
    """Raise ``ValueError`` naming every service that is unknown or whose module is missing."""
    unknown = [n for n in names if n not in registry]
    if unknown:
        raise ValueError(f"unknown service(s) {unknown}: expected some of {sorted(registry)}")
    missing = []
    for name in names:
        module = registry[name].partition(":")[0]
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            missing.append(f"{name} ({module})")
    if missing:
        raise ValueError(f"cannot start {', '.join(missing)}: module not found (not written "
                         "yet?); choose others with --services")


def _die_with_parent_fn():
    """A ``preexec_fn`` asking the kernel to SIGTERM the child when this process dies."""
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    parent = os.getpid()

    def preexec() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


#: The thread-count variables ``supervisor.threads`` sets (OpenMP: open3d and scipy; the BLAS
#: builds numpy and scipy ship).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def child_thread_env(threads: int) -> dict[str, str]:
    """The environment that caps each child's compute threads at ``threads`` (``{}`` for 0);
    the caller lays its own environment over it, so a variable the user set wins."""
    return {} if threads <= 0 else {k: str(int(threads)) for k in THREAD_ENV}


class Supervisor:
    """Start, watch and stop the children of one ``nbv up``.

    Parameters
    ----------
    config : NbvConfig
    services : list of str
        Service names to start (after the router, if ``config.router.start``).
    registry : dict
        ``name -> "module:function"`` (``services.runtime.cli.SERVICES``).
    log_level : str
        Passed to every child as ``--log-level``.
    """

    def __init__(self, config: NbvConfig, services: list[str], registry: dict[str, str],
                 log_level: str = "INFO"):
        check_services(services, registry)
        self.config, self.services, self.log_level = config, list(services), log_level
        self.children: list[Child] = []
        self.stop_signal: int | None = None
        self._sent: set[tuple[int, int]] = set()  # (pid, signal) already forwarded
        self._preexec = _die_with_parent_fn()

    def _base(self) -> list[str]:
        return [sys.executable, "-m", self.config.supervisor.entry_module]

    def _common(self) -> list[str]:
        return ["--prefix", self.config.prefix, "--log-level", self.log_level]

    def _popen(self, argv: list[str], restarts: int) -> subprocess.Popen:
        env = {**child_thread_env(self.config.supervisor.threads), **os.environ,
               RESTARTS_ENV: str(restarts)}
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, process_group=0,
                                preexec_fn=self._preexec, env=env)

    def _spawn(self, name: str, argv: list[str]) -> Child:
        child = Child(name, argv, self._popen(argv, 0))
        self.children.append(child)
        log.info("started %s (pid %d): %s", name, child.pid, " ".join(argv[1:]))
        return child

    def _restart(self, child: Child) -> None:
        """Start ``child``'s command line again, in place (same name, same argv)."""
        old = child.pid
        child.restarts += 1
        child.restart_at = None
        child.proc = self._popen(child.argv, child.restarts)
        log.warning("restarted %s (pid %d, was %d): restart %d", child.name, child.pid, old,
                    child.restarts)

    def start(self) -> None:
        """Start the router (and wait until it accepts connections), then the services."""
        cfg = self.config
        endpoint = cfg.router.endpoint
        if cfg.router.start:
            if _accepting(*router_address(endpoint)):
                raise RuntimeError(f"something already listens on {endpoint}: another router "
                                   "or `nbv up`? choose another with --listen, or set "
                                   "router.start = false to use it")
            router = self._spawn("router", [*self._base(), "router", "--listen", endpoint,
                                            *self._common(), *cfg.router.args])
            self._wait_port(router, endpoint, cfg.supervisor.ready_timeout_s)
        for name in self.services:
            if self.stop_signal is not None:
                return
            spec = cfg.services.get(name)
            extra = list(spec.args) if spec else []
            self._spawn(name, [*self._base(), "serve", name, "--connect", endpoint,
                               *self._common(), *extra])

    def _wait_port(self, router: Child, endpoint: str, timeout_s: float) -> None:
        host, port = router_address(endpoint)
        deadline = time.monotonic() + timeout_s
        while self.stop_signal is None:
            if router.proc.poll() is not None:
                raise RuntimeError(f"router exited with code {router.proc.returncode} before "
                                   f"listening on {endpoint}")
            if _accepting(host, port):
                return
            if time.monotonic() >= deadline:
                raise RuntimeError(f"router did not accept connections on {endpoint} "
                                   f"within {timeout_s:g} s")
            time.sleep(0.05)

    def summary(self) -> dict:
        return {"router": self.config.router.endpoint, "prefix": self.config.prefix,
                "children": [{"name": c.name, "pid": c.pid} for c in self.children]}

    def watch(self, poll_s: float = 0.1) -> str | None:
        """Block until a stop signal (returns ``None``) or a child exits and is not restarted
        (returns why), restarting failed children as the policy says meanwhile."""
        while self.stop_signal is None:
            reason = self.poll()
            if reason is not None:
                return reason
            time.sleep(poll_s)
        return None

    def poll(self, now: float | None = None) -> str | None:
        """One look at every child: schedule the restart of each that failed, start those
        whose backoff is over; return why everything must stop (``None``: it need not)."""
        now = time.monotonic() if now is None else now
        sup = self.config.supervisor
        if self.stop_signal is not None:  # stopping: children exit because they were told to
            return None
        for child in self.children:
            if child.restart_at is not None:
                if now >= child.restart_at and self.stop_signal is None:
                    self._restart(child)
                continue
            rc = child.proc.poll()
            if rc is None:
                continue
            what = f"{child.name} (pid {child.pid}) exited with {exit_text(rc)}"
            if self.config.restart_policy(child.name) == "never":
                return what
            if rc == 0:
                return f"{what}: a clean exit, not a failure, so not restarted"
            child.recent = [t for t in child.recent if now - t < sup.restart_window_s]
            if len(child.recent) >= sup.restart_max:
                return (f"{what}; gave up after {len(child.recent)} restarts within "
                        f"{sup.restart_window_s:g} s (supervisor.restart_max = "
                        f"{sup.restart_max})")
            delay = min(sup.restart_delay_max_s, sup.restart_delay_s * 2 ** len(child.recent))
            child.recent.append(now)
            child.restart_at = now + delay
            log.warning("%s; restarting it in %.2f s (attempt %d; %d of at most %d within "
                        "%g s)", what, delay, child.restarts + 1, len(child.recent),
                        sup.restart_max, sup.restart_window_s)
        return None

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """Signal every child's process group (unless the stop signal's handler already
        forwarded it), SIGKILL after the grace period, reap all."""
        self._signal_all([c for c in self.children if (c.pid, sig) not in self._sent], sig)
        deadline = time.monotonic() + self.config.supervisor.grace_s
        while time.monotonic() < deadline and any(c.proc.poll() is None for c in self.children):
            time.sleep(0.02)
        stragglers = [c for c in self.children if c.proc.poll() is None]
        for child in stragglers:
            log.warning("%s (pid %d) still running after %.1f s; killing it", child.name,
                        child.pid, self.config.supervisor.grace_s)
        self._signal_all(stragglers, signal.SIGKILL)
        for child in self.children:
            child.proc.wait()

    @staticmethod
    def _signal_all(children: list[Child], sig: int) -> None:
        for child in children:
            if child.proc.poll() is not None:
                continue  # reaped: its pid may already belong to someone else
            try:
                os.killpg(child.pid, sig)  # own group: reaches grandchildren too
            except ProcessLookupError:
                pass  # exited since the poll, group and all

    def install_handlers(self) -> None:
        def on_signal(signum, _frame):
            if self.stop_signal is None:
                log.info("received %s, stopping %d children", signal.Signals(signum).name,
                         len(self.children))
                self.stop_signal = signum
                # Forwarded at once, not when the main thread next looks (it may be inside a
                # slow import or a query): the children start stopping now; stop() waits.
                self._signal_all(self.children, signum)
                self._sent.update((c.pid, signum) for c in self.children)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)


def run_up(config: NbvConfig, services: list[str], registry: dict[str, str], *,
           as_json: bool = False, log_level: str = "INFO") -> int:
    """Run ``nbv up`` to completion; return its exit code (0 after a stop signal)."""
    sup = Supervisor(config, services, registry, log_level)
    sup.install_handlers()
    reason, printed = None, False
    try:
        sup.start()
        if as_json:
            print(json.dumps({**sup.summary(), "error": None}), flush=True)
            printed = True
        log.info("up: %s", ", ".join(f"{c.name}={c.pid}" for c in sup.children))
        reason = sup.watch()
    except RuntimeError as exc:
        reason = str(exc)
    finally:
        sup.stop(sup.stop_signal or signal.SIGTERM)
    if as_json and not printed:
        print(json.dumps({**sup.summary(), "error": reason}), flush=True)
    if reason is not None:
        log.error("stopped everything: %s", reason)
        return 1
    log.info("all %d children stopped", len(sup.children))
    return 0
