"""``services.bench.distributed.settle``: each side of the transport benchmark starts once the
benchmark's processes have gone quiet (docs/deploy.md, "Transport cost", session 14)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time

import pytest

from services.bench.distributed import cpu_s, settle

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/task"),
                                reason="settle reads /proc/<pid>/task (Linux)")

SPIN = "import sys, time\nt = time.perf_counter()\nwhile time.perf_counter() - t < {s}: pass\n" \
       "print('done', flush=True)\ntime.sleep(30)\n"


@contextlib.contextmanager
def _child(code: str):
    """A Python child running ``code``, killed on leaving."""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.1)  # into the code, past most of the interpreter's start
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_an_idle_process_is_quiet_at_once():
    with _child("import time; time.sleep(30)") as proc:
        time.sleep(0.2)
        assert settle([proc.pid], max_s=1.0) < 0.5


def test_it_waits_for_a_spinning_process_to_stop():
    with _child(SPIN.format(s=0.6)) as proc:
        waited = settle([proc.pid], max_s=3.0)
        # the child stopped spinning during the wait: it printed, and uses no CPU now
        assert proc.stdout.readline().strip() == "done"
        assert 0.3 < waited < 2.5
        c0 = cpu_s(proc.pid)
        time.sleep(0.1)
        assert cpu_s(proc.pid) - c0 < 0.02


def test_it_gives_up_after_max_s():
    with _child(SPIN.format(s=30.0)) as proc:
        waited = settle([proc.pid], max_s=0.3)
        assert 0.3 <= waited < 0.8


def test_a_busy_thread_of_this_process_counts():
    stop = threading.Event()

    def spin() -> None:
        t = time.perf_counter()
        while time.perf_counter() - t < 0.5 and not stop.is_set():
            pass

    worker = threading.Thread(target=spin)
    worker.start()
    try:
        waited = settle([os.getpid()], max_s=3.0)
        assert waited > 0.25 and not worker.is_alive()
    finally:
        stop.set()
        worker.join()
    # the thread has ended: only the caller, polling /proc, runs (and is not counted)
    assert settle([os.getpid()], max_s=1.0) < 0.5


def test_no_settling_returns_at_once_even_beside_a_busy_process():
    with _child(SPIN.format(s=30.0)) as proc:
        t = time.perf_counter()
        assert settle([proc.pid], max_s=0) == 0.0
        assert time.perf_counter() - t < 0.01


def test_a_process_that_is_gone_counts_as_quiet():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    assert settle([proc.pid], max_s=1.0) < 0.5
