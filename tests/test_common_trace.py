"""common.trace: the event lines of $NBV_TRACE, and the bench's account of a run from them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from common import trace
from services.bench.distributed import breakdown

REPO = Path(__file__).resolve().parents[1]


def test_events_are_written_only_while_tracing(tmp_path):
    path = tmp_path / "trace.txt"
    trace.event("pub.enc", "nbv/x")  # not tracing: nothing, no file
    assert not path.exists()
    trace.set_process_name("fusion worker")
    trace.start(path)
    try:
        trace.event("pub.enc", "nbv/scan/r1/1")
        trace.event("pub.done", "nbv/scan/r1/1")
    finally:
        trace.stop()
        trace.set_process_name("client")
    trace.event("pub.enc", "nbv/after")
    events = trace.read_trace(path)
    assert [(p, e, k) for _, p, e, k in events] == [
        ("fusion_worker", "pub.enc", "nbv/scan/r1/1"), ("fusion_worker", "pub.done",
                                                        "nbv/scan/r1/1")]
    assert events[0][0] <= events[1][0]


def test_a_child_traces_from_the_environment_into_the_same_file(tmp_path):
    path = tmp_path / "trace.txt"
    code = ("from common import trace; trace.set_process_name('scanner'); "
            "trace.event('q.recv', 'nbv/scan/request')")
    env = {"PATH": "/usr/bin:/bin", trace.TRACE_ENV: str(path), "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=REPO, timeout=60)
    subprocess.run([sys.executable, "-c", code.replace("scanner", "planner")], check=True,
                   env=env, cwd=REPO, timeout=60)
    assert [p for _, p, _, _ in trace.read_trace(path)] == ["scanner", "planner"]


def test_breakdown_accounts_for_the_whole_run():
    run = "r1"
    ms = 1e-3
    ev = [(0 * ms, "planner", "req.send", "nbv/scan/request"),
          (1 * ms, "scanner", "q.recv", "nbv/scan/request"),
          (4 * ms, "scanner", "pub.enc", f"nbv/scan/{run}/1"),       # capture 3 ms
          (5 * ms, "scanner", "pub.done", f"nbv/scan/{run}/1"),      # encode 1 ms
          (6 * ms, "fusion", "sub.recv", f"nbv/scan/{run}/1"),
          (6.5 * ms, "fusion", "sub.decoded", f"nbv/scan/{run}/1"),  # decode 0.5 ms
          (16.5 * ms, "fusion", "pub.enc", f"nbv/fusion/{run}/cloud"),  # fusion 10 ms
          (17.5 * ms, "fusion", "pub.done", f"nbv/fusion/{run}/cloud"),  # encode 1 ms
          (18 * ms, "grasp", "sub.recv", f"nbv/fusion/{run}/cloud"),
          (19 * ms, "grasp", "sub.decoded", f"nbv/fusion/{run}/cloud"),  # decode 1 ms
          (39 * ms, "grasp", "pub.enc", f"nbv/grasp/{run}/grasps"),      # grasp 20 ms
          (40 * ms, "grasp", "pub.done", f"nbv/grasp/{run}/grasps"),     # encode 1 ms
          (41 * ms, "recorder", "sub.recv", f"nbv/grasp/{run}/grasps"),  # not the pipeline
          (45 * ms, "recorder", "sub.decoded", f"nbv/grasp/{run}/grasps"),
          (99 * ms, "fusion", "pub.enc", "nbv/fusion/other-run/cloud")]  # outside the window
    b = breakdown(ev, 0.0, 50 * ms, run)
    assert b["total_ms"] == 50.0
    for k, want in {"capture_ms": 3.0, "fusion_ms": 10.0, "grasp_ms": 20.0, "encode_ms": 3.0,
                    "decode_ms": 1.5}.items():
        assert abs(b[k] - want) < 1e-6, (k, b[k])
    assert abs(b["other_ms"] - (50.0 - 37.5)) < 1e-6
