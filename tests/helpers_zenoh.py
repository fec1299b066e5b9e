"""Test helpers for real zenoh processes on loopback: free ports, child processes, polling.

Children run ``python -m services.runtime.cli`` (the runtime's own entry point), so these
tests do not depend on every other command module of ``nbv`` importing cleanly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ENTRY = "services.runtime.cli"


#: Ports handed out in this test process: never handed out twice. A client of an earlier
#: test that is still shutting down (or reconnecting: zenoh clients retry) would otherwise join
#: a later test's router that the kernel happened to give the same port.
_HANDED_OUT: set[int] = set()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago and no earlier call returned."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ZENOH_CONFIG", None)
    return env


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05, what: str = "condition"):
    """Poll ``predicate()`` until it returns a truthy value; ``AssertionError`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def wait_subscribed(session, keys, timeout_s: float = 15.0) -> None:
    """Block until the router knows a subscriber on each key of ``keys``."""
    pubs = [session.declare_publisher(k) for k in keys]
    try:
        wait_until(lambda: all(p.matching_status.matching for p in pubs), timeout_s,
                   what=f"a subscriber on {keys}")
    finally:
        for p in pubs:
            p.undeclare()


def proc_stats():
    """``(pid, state, ppid, pgid)`` of every live process, from /proc (no psutil here)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        yield int(stat.parent.name), fields[0], int(fields[1]), int(fields[2])


def pid_running(pid: int) -> bool:
    """Whether ``pid`` is a live (non-zombie) process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


#: ``stdout=CAPTURE``: the child's standard output into a temporary file, read with
#: :meth:`Child.stdout` while it runs and after it ends.
CAPTURE = object()


class Child:
    """A child process whose stderr and stdout (unless ``stdout`` says otherwise) go to
    temporary files, readable while it runs and after it ends; ``with`` kills it if alive."""

    def __init__(self, argv: list[str], *, stdout=CAPTURE, cwd=REPO,
                 env: dict | None = None):
        self._err = tempfile.TemporaryFile()
        self._out = tempfile.TemporaryFile() if stdout is CAPTURE else None
        self.popen = subprocess.Popen(argv, cwd=cwd, env=env or child_env(),
                                      stdin=subprocess.DEVNULL,
                                      stdout=self._out if stdout is CAPTURE else stdout,
                                      stderr=self._err)

    @classmethod
    def nbv(cls, *args: str, **kw) -> Child:
        """``python -m services.cli ARGS``."""
        return cls([sys.executable, "-m", ENTRY, *args], **kw)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @staticmethod
    def _read(f) -> str:
        if f is None:
            raise ValueError("the child's stdout was not captured (start it with stdout=CAPTURE)")
        f.seek(0)
        return f.read().decode("utf-8", errors="replace")

    def stdout(self) -> str:
        return self._read(self._out)

    def stderr_text(self) -> str:
        return self._read(self._err)

    stderr = stderr_text

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal, wait, SIGKILL if still alive; return the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                return self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
        return self.popen.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait()  # the output files stay readable until the object goes


class Proc(Child):
    """``nbv ARGS`` as a child process (stderr in a temporary file, read it on failure)."""

    def __init__(self, args: list[str], stdout=subprocess.DEVNULL):
        self.args = args
        super().__init__([sys.executable, "-m", ENTRY, *args], stdout=stdout)


def start_router(endpoint: str) -> Proc:
    """Start ``nbv router`` on ``endpoint`` and wait until its TCP port accepts connections."""
    proc = Proc(["router", "--listen", endpoint, "--log-level", "WARNING"])
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)

    def accepting() -> bool:
        if proc.popen.poll() is not None:
            raise AssertionError(f"router exited early: {proc.stderr_text()}")
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            return False

    wait_until(accepting, 20.0, what=f"the router on {endpoint}")
    return proc


def start_service(name: str, endpoint: str, *extra: str) -> Proc:
    return Proc(["serve", name, "--connect", endpoint, *extra])


def client_config(endpoint: str):
    from common.zenoh_config import make_config
    return make_config(mode="client", connect=[endpoint])


@contextlib.contextmanager
def router_with_clients(n: int = 2):
    """A router in this process on a free loopback port and ``n`` client sessions through it:
    yields ``(endpoint, [session, ...])``."""
    from common.transport import open_session
    from common.zenoh_config import make_config

    ep = loopback(free_port())
    with open_session(make_config(mode="router", listen=[ep])), contextlib.ExitStack() as st:
        yield ep, [st.enter_context(open_session(client_config(ep), wait_connected_s=5))
                   for _ in range(n)]
