"""Run logs and ``nbv replay`` (issue 6, item 2).

The log format on its own (records round-trip, a torn tail from a crash mid-write is
dropped, a foreign file is refused), then a golden trace: a real run over loopback zenoh with
``--run-log``, replayed by ``python -m services.runtime.replay RUN_DIR --json``: the same views,
decisions and grasp, and a readable ``.rrd``; a log whose decision was altered is caught.
"""

from __future__ import annotations

import json
import queue
import struct
import subprocess
import sys
import time
import zlib

import msgpack
import numpy as np
import pytest
from helpers_zenoh import (
    REPO,
    child_env,
    client_config,
    free_port,
    loopback,
    start_router,
    start_service,
    wait_until,
)

from common.keys import KeySpace
from common.messages import RegistrationReport, RunRequest, RunResult, Scan
from common.runlog import RunLog, log_path, read_records, run_ids

K = KeySpace()
SEED = 3


def scan(view_id: int) -> Scan:
    return Scan("r1", "block", view_id, 0.0, 45.0, np.arange(12.0).reshape(4, 3), np.eye(4),
                np.array([0.0, 0.0, 1.0]))


# -- the log format ---------------------------------------------------------------------------
def test_records_round_trip_with_messages_and_plain_data(tmp_path):
    log = RunLog(tmp_path, "r1", "fusion")
    assert not log.exists() and log.records() == []
    log.append("scan", {"view_id": 3}, scan=scan(3))
    log.append("end", {"success": True}, nothing=None)
    recs = read_records(tmp_path / "r1" / "fusion.log")
    assert [(r.kind, r.data) for r in recs] == [("scan", {"view_id": 3}),
                                                ("end", {"success": True})]
    assert set(recs[0].msgs) == {"scan"} and recs[1].msgs == {}
    np.testing.assert_array_equal(recs[0].msgs["scan"].points, np.arange(12.0).reshape(4, 3))
    assert recs[0].stamp > 1e9
    assert run_ids(tmp_path, "fusion") == ["r1"] and run_ids(tmp_path, "grasp") == []


def test_a_torn_last_record_is_dropped_and_the_rest_kept(tmp_path):
    log = RunLog(tmp_path, "r1", "scanner")
    for v in (1, 2, 3):
        log.append("scan", {"view_id": v}, scan=scan(v))
    blob = log.path.read_bytes()
    for cut in (1, 7, len(blob) // 3):  # kill -9 inside the last write
        log.path.write_bytes(blob[:-cut])
        assert [r.data["view_id"] for r in read_records(log.path)] == [1, 2]
    log.path.write_bytes(blob[:-1] + bytes([blob[-1] ^ 0xFF]))  # a flipped bit: bad checksum
    assert len(read_records(log.path)) == 2


def test_a_record_that_is_not_a_run_log_record_is_refused(tmp_path):
    payload = msgpack.packb([1, 2, 3])
    path = tmp_path / "x.log"
    path.write_bytes(struct.pack("<II", len(payload), zlib.crc32(payload)) + payload)
    with pytest.raises(ValueError, match="expected a map with kind, stamp, data and msgs, "
                                         "got list"):
        read_records(path)


def test_run_ids_that_would_leave_the_root_are_refused(tmp_path):
    for bad in ("..", ".", "a/b", "*"):
        with pytest.raises(ValueError, match="run id: expected"):
            log_path(tmp_path, bad, "planner")


def test_a_report_message_survives_the_log_exactly(tmp_path):
    rep = RegistrationReport(7, True, "ok", "icp", 100, 90, 0.25, 0.9, np.eye(4),
                             frozen_axes=["x"])
    RunLog(tmp_path, "r1", "fusion").append("registration", {}, report=rep)
    got = read_records(log_path(tmp_path, "r1", "fusion"))[0].msgs["report"]
    assert (got.view_id, got.accepted, got.mean_error_mm, got.frozen_axes) == \
        (7, True, 0.25, ["x"])


# -- golden trace: a logged run over zenoh, replayed ------------------------------------------
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    from common.transport import list_alive, open_session, request, subscribe

    root = tmp_path_factory.mktemp("runlog")
    ep = loopback(free_port())
    flags = ["--run-log", str(root), "--log-level", "WARNING"]
    with start_router(ep), open_session(client_config(ep), wait_connected_s=10) as s:
        procs = [start_service("scanner", ep, "--object", "block", "--seed", str(SEED), *flags)]
        procs += [start_service(n, ep, *flags) for n in ("fusion", "grasp", "planner")]
        try:
            names = {"scanner", "fusion", "grasp", "planner"}
            wait_until(lambda: names <= {a.service for a in list_alive(s, 0.5, keys=K)}, 60,
                       0.2, "the four services")
            results = queue.Queue()
            with subscribe(s, K.result("golden"), results.put, RunResult):
                time.sleep(0.3)
                request(s, K.run_request(), RunRequest(
                    "golden", initial_azimuth_deg=90.0, seed=SEED, criterion="report",
                    quality_threshold=0.98),
                    RunRequest, timeout_s=10)
                result = results.get(timeout=60)
        finally:
            for p in procs:
                p.__exit__(None, None, None)
    return root, result


def nbv_replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.runtime.replay", *args], cwd=REPO,
                          env=child_env(), capture_output=True, text=True, timeout=120)


def test_replay_recomputes_the_same_decisions_and_grasp(logged_run, tmp_path):
    root, result = logged_run
    assert result.success, result.reason
    rrd = tmp_path / "replayed.rrd"
    t0 = time.perf_counter()
    proc = nbv_replay(str(root / "golden"), "--rrd", str(rrd), "--json")
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr + proc.stdout
    doc = json.loads(proc.stdout)
    print(f"\nnbv replay: {len(doc['views'])} views recomputed in {wall:.1f} s "
          f"(process included); grasp quality {doc['grasp']['quality']:.6f}")
    assert doc["ok"] and doc["same_grasp"] and doc["mismatches"] == []
    assert doc["views"] == [v["id"] for v in result.views] == [5, 13, 6, 14]
    assert doc["success"] and doc["reason"] == result.reason
    np.testing.assert_allclose(doc["grasp"]["p1"], result.grasp.p1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(doc["grasp"]["p2"], result.grasp.p2, rtol=0, atol=1e-9)
    assert abs(doc["grasp"]["quality"] - result.grasp.quality) <= 1e-9
    assert doc["rrd"] == str(rrd)


def test_the_replayed_recording_reads_back_with_every_step(logged_run, tmp_path):
    from rerun.chunk import RrdReader

    from services.runtime.replay import replay

    root, result = logged_run
    out = replay(root / "golden", tmp_path / "r.rrd")
    assert out.ok
    paths: dict = {}
    for chunk in RrdReader(str(out.rrd)).stream():
        paths.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    n = len(result.views)
    expected = {f"/world/scans/view_{k}" for k in range(n)} | {
        "/world/fused", "/world/patches", "/world/grasps/candidates", "/world/grasps/best",
        "/world/view_sphere", "/result/quality_after", "/log"}
    assert not expected - set(paths), sorted(expected - set(paths))
    texts = [t[0] for b in paths["/log"] for t in b.column("TextLog:text").to_pylist()]
    assert sum(t.startswith("step ") for t in texts) == n - 1
    assert any(f"found a grasp after {n} views" in t for t in texts)
    # the views on the cell timeline, the object, the request and the parameters as properties
    cells = [row for b in paths["/result/quality_after"] if "view_cell" in b.schema.names
             for row in b.column("view_cell").to_pylist()]
    assert cells == [v["id"] for v in result.views]

    def prop(entity, name):
        return [v for b in paths[entity] if name in b.schema.names
                for v in b.column(name).to_pylist() if v is not None][-1][0]

    assert prop("/__properties/run", "object") == "block"
    assert prop("/__properties/parameters", "request_criterion") == "report"
    assert prop("/__properties/parameters", "request_quality_threshold") == 0.98
    assert prop("/__properties/parameters", "measure") == "Q"
    import json
    assert "grasps" in json.loads(prop("/__properties/parameters", "perception"))
    assert json.loads(prop("/__properties/parameters", "loop"))["criterion"] == "report"
    assert "/world/truth" in paths  # the built-in block, its scans on it


def test_replay_reports_a_logged_decision_that_the_cores_do_not_make(logged_run, tmp_path):
    root, _ = logged_run
    forged = tmp_path / "forged"
    log = RunLog(tmp_path, "forged", "planner")
    altered = 0
    for rec in read_records(root / "golden" / "planner.log"):
        data = dict(rec.data)
        if rec.kind == "observation" and not altered:  # the first decision: another view
            data["next_row"], altered = -1, 1
        log.append(rec.kind, data, **rec.msgs)
    (forged / "fusion.log").write_bytes((root / "golden" / "fusion.log").read_bytes())
    proc = nbv_replay(str(forged), "--no-rrd")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "DIFFERS from the log: step 0: expected next row -1 (logged), got" in proc.stdout


def test_replay_of_a_directory_without_a_planner_log_is_an_error(tmp_path):
    proc = nbv_replay(str(tmp_path))
    assert proc.returncode == 2
    assert "expected a run directory holding planner.log" in proc.stderr


def test_a_logged_view_whose_scan_is_missing_is_an_error_not_a_mismatch(logged_run, tmp_path):
    # The planner's log names view 14 as scanned, but no log holds its scan: a broken log
    # (replay cannot recompute that step), unlike a recomputation that leaves the logged
    # views (a mismatch: tests/test_reliability_crash.py, another friction coefficient).
    from services.runtime.replay import replay

    root, result = logged_run
    last = result.views[-1]["id"]
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "planner.log").write_bytes((root / "golden" / "planner.log").read_bytes())
    log = RunLog(tmp_path, "cut", "fusion")
    for rec in read_records(root / "golden" / "fusion.log"):
        if not (rec.kind == "scan" and int(rec.msgs["scan"].view_id) == last):
            log.append(rec.kind, dict(rec.data), **rec.msgs)
    with pytest.raises(ValueError, match=f"expected a logged scan of view {last}, got scans"):
        replay(tmp_path / "cut", rrd=False)
