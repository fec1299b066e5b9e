"""Where a distributed run spends its time: a timestamped event per message, off by default.

With ``NBV_TRACE=<file>`` in the environment, every process of the project (services, the
supervisor's children, a client) appends one line per transport event to ``<file>``::

    <perf_counter seconds> <process name> <event> <key>

Events (:mod:`common.transport`): ``pub.enc`` / ``pub.done`` around encoding and putting a
message, ``sub.recv`` / ``sub.decoded`` / ``sub.handled`` around a subscriber's decoding and
its handler, ``q.recv`` / ``q.reply`` / ``q.replied`` on a queryable, ``req.send`` /
``req.reply`` on the querying side. ``time.perf_counter`` is ``CLOCK_MONOTONIC`` on Linux, one
clock for every process of a host, so the lines of several processes order into one
timeline; across hosts they do not (trace one host at a time). Lines are short single
``write`` calls on an ``O_APPEND`` file, so processes never interleave inside a line.

``nbv bench --distributed --breakdown`` turns a trace into the per-run account of
docs/deploy.md ("Transport cost"): stage compute, encoding, decoding, and the rest (router
hops, wake-ups, the planner's own work). An event costs about 3 us traced and 0.14 us
with tracing off (20,000 events in one process, this 2-core host).
"""

from __future__ import annotations

import os
import threading
import time

__all__ = ["TRACE_ENV", "start", "stop", "event", "set_process_name", "read_trace"]

#: Environment variable naming the trace file (unset or empty: no tracing).
TRACE_ENV = "NBV_TRACE"

_path = os.environ.get(TRACE_ENV) or None
_name = "client"
_lock = threading.Lock()
_fd: int | None = None


def start(path) -> None:
    """Trace this process to ``path`` from now on (children started later need
    ``$NBV_TRACE`` in their environment)."""
    global _path, _fd
    with _lock:
        if _fd is not None:
            os.close(_fd)
        _path, _fd = str(path), None


def stop() -> None:
    """No more tracing in this process."""
    global _path, _fd
    with _lock:
        if _fd is not None:
            os.close(_fd)
        _path, _fd = None, None


def set_process_name(name: str) -> None:
    """Name this process's lines (a service calls it with its name; default ``client``)."""
    global _name
    _name = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)) or "client"


def event(what: str, key: str = "") -> None:
    """Append one event line (nothing unless ``$NBV_TRACE`` is set)."""
    global _fd
    if _path is None:
        return
    line = f"{time.perf_counter():.6f} {_name} {what} {key}\n".encode()
    with _lock:
        if _path is None:  # stopped meanwhile
            return
        if _fd is None:
            _fd = os.open(_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.write(_fd, line)


def read_trace(path) -> list[tuple[float, str, str, str]]:
    """``[(t_s, process, event, key)]`` of a trace file, in file order (malformed lines
    skipped)."""
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            parts = line.split()
            if len(parts) < 3:
                continue
            try:
                t = float(parts[0])
            except ValueError:
                continue
            out.append((t, parts[1], parts[2], parts[3] if len(parts) > 3 else ""))
    return out
