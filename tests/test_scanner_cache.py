"""The scanner's replay cache (services/scanner/main.py ``ScanCache``): a repeated request id
is replayed, never re-captured, from memory or, for a scanner that restarted, from the run
log; the run log is read only when it can hold the request id (issue 14, transport cost)."""

from __future__ import annotations

import argparse

import pytest

import common.runlog as runlog
from common.messages import ScanRequest
from services.commands.scan import scanner_from_args
from services.scanner.main import ScanCache


@pytest.fixture(scope="module")
def scans():
    sc = scanner_from_args(argparse.Namespace(object="block", seed=0))
    return {v: sc.capture(v, run_id="r") for v in (1, 9, 5)}


def req(request_id: str, view_id: int, run_id: str = "r") -> ScanRequest:
    return ScanRequest(run_id, "block", view_id, 0.0, 0.0, request_id=request_id)


@pytest.fixture
def reads(monkeypatch):
    """How many times a run log is read."""
    n = [0]
    real = runlog.read_records

    def counting(path):
        n[0] += 1
        return real(path)

    monkeypatch.setattr(runlog, "read_records", counting)
    return n


def test_a_run_this_scanner_logged_is_not_read_back_for_a_new_request(tmp_path, scans, reads):
    cache = ScanCache(tmp_path)
    for k, v in enumerate((1, 9, 5)):
        assert cache.get(req(f"q{k}", v)) is None  # new: to be captured
        cache.put(req(f"q{k}", v), scans[v])
    assert reads[0] == 0  # the log was written, never read
    assert cache.get(req("q1", 9)).view_id == 9  # a repeat: replayed from memory
    assert reads[0] == 0
    kinds = [r.kind for r in runlog.RunLog(tmp_path, "r", "scanner").records()]
    assert kinds == ["scan", "scan", "scan", "replay"]


def test_a_restarted_scanner_replays_from_the_log(tmp_path, scans, reads):
    first = ScanCache(tmp_path)
    first.put(req("q0", 1), scans[1])
    first.put(req("q1", 9), scans[9])
    again = ScanCache(tmp_path)  # a new process: the log was started by another
    assert again.get(req("q1", 9)).view_id == 9
    assert reads[0] == 1
    assert again.get(req("q2", 5)) is None  # new here too; the log had to be read to know
    assert reads[0] == 2
    again.put(req("q2", 5), scans[5])
    with pytest.raises(ValueError, match=r"request 'q0': expected view 1 .*got 9"):
        again.get(req("q0", 9))  # a request id used for another view


def test_a_scan_gone_from_memory_is_replayed_from_the_log(tmp_path, scans, reads):
    cache = ScanCache(tmp_path, capacity=1)  # memory for one scan only
    cache.put(req("q0", 1), scans[1])
    cache.put(req("q1", 9), scans[9])  # q0 leaves memory
    assert reads[0] == 0
    assert cache.get(req("q0", 1)).view_id == 1  # still replayed, not re-captured
    assert reads[0] == 1
