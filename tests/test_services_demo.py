"""`nbv demo` end to end as a user runs it (real processes, free loopback port), and Ctrl-C
stopping it and all its children within 2 s."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_zenoh import REPO, child_env, pid_running, proc_stats, wait_until

pytestmark = pytest.mark.integration


def nbv(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=REPO,
                            env=child_env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def children_of(pid: int) -> list[int]:
    return [p for p, _, ppid, _ in proc_stats() if ppid == pid]


def test_demo_json_finds_a_grasp_prints_it_and_its_recording(tmp_path):
    from rerun.chunk import RrdReader

    proc = nbv("demo", "--json", "--out-dir", str(tmp_path / "runs"), "--seed", "0")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    doc = json.loads(out)
    assert doc["success"] is True and doc["object"] == "block"
    assert [v["id"] for v in doc["views"]][0] == 1 and len(doc["views"]) >= 2
    g = doc["grasp"]
    assert g["quality"] >= 0.75 and 0 < g["width"] < 0.14
    for key in ("position", "approach", "closing"):
        assert len(g[key]) == 3
    assert abs(sum(a * c for a, c in zip(g["approach"], g["closing"], strict=True))) < 1e-12
    assert g["approach"][2] < 0  # from above
    rrd = Path(doc["recording"])
    assert rrd.parent.parent == (tmp_path / "runs").resolve() and rrd.name == "recording.rrd"
    entities = {c.entity_path for c in RrdReader(rrd).stream()}
    assert {"/world/scans/view_0", "/world/fused", "/world/patches", "/world/grasps/best",
            "/world/view_sphere"} <= entities
    assert set(doc["processes"]) == {"router", "scanner", "fusion", "grasp", "planner",
                                     "recorder"}
    assert not [n for n, p in doc["processes"].items() if pid_running(p)], "orphans left"


def test_ctrl_c_stops_the_demo_and_every_child_within_2_s(tmp_path):
    proc = nbv("demo", "--out-dir", str(tmp_path / "runs"))
    try:
        kids = wait_until(lambda: (lambda k: k if len(k) == 6 else None)(children_of(proc.pid)),
                          30, what="the demo's six children")
        time.sleep(0.3)  # mid start-up: the services are importing their cores
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(10)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate()
    assert rc == 128 + signal.SIGINT, err
    assert elapsed < 2.0, f"took {elapsed:.2f} s"
    assert "interrupted; every process stopped" in err
    assert not [p for p in kids if pid_running(p)], "orphans left"


def test_bench_distributed_prints_both_figures():
    # `python -m services.bench.distributed` in a child: it is a supervisor (preexec_fn
    # needs a single-threaded parent, which pytest with zenoh sessions open is not).
    proc = subprocess.run([sys.executable, "-m", "services.bench.distributed",
                           "--repeats", "1", "--json"], cwd=REPO, env=child_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    table, doc = proc.stdout.rsplit("\n", 2)[0], json.loads(proc.stdout.splitlines()[-1])
    assert "in process" in table and "distributed" in table and "target <= 1.2" in table
    assert doc["object"] == "block" and doc["views"] >= 1 and doc["repeats"] == 1
    for key in ("in_process_s", "distributed_s", "recorded_s"):
        assert doc[key] > 0
    assert doc["ratio"] == pytest.approx(doc["distributed_s"] / doc["in_process_s"])
    assert doc["recorded_s"] >= doc["distributed_s"]
    # CPU per run, every process of the run named: the stages' processes did the work
    cpu = doc["cpu_ms"]
    assert set(cpu["services"]) == {"router", "scanner", "fusion", "grasp", "planner",
                                    "recorder"}
    assert cpu["services"]["fusion"] > 1.0 and cpu["services"]["grasp"] > 1.0
    assert cpu["in_process"] > 1.0
    assert cpu["path"] == pytest.approx(sum(v for k, v in cpu["services"].items()
                                            if k != "recorder"))
    assert doc["cpu_ratio"] == pytest.approx(cpu["path"] / cpu["in_process"])
    assert "CPU per run (ms, medians): in process" in table
    # each side started once the benchmark's processes were quiet, and says how long it took
    assert doc["settle_max_s"] == 1.0 and set(doc["settle_ms"]) == {"in_process", "distributed"}
    assert all(0 < v <= 1e3 * doc["settle_max_s"] + 200 for v in doc["settle_ms"].values())
    assert "settled before each run (medians)" in table
