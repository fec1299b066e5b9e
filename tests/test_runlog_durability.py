"""Run-log durability: written through to the OS always, fsync'ed on request."""

from __future__ import annotations

import os

from common.runlog import FSYNC_ENV, RunLog, read_records


def test_fsync_is_chosen_by_the_environment_or_the_argument(tmp_path, monkeypatch):
    monkeypatch.delenv(FSYNC_ENV, raising=False)
    assert RunLog(tmp_path, "r1", "fusion").fsync is False
    monkeypatch.setenv(FSYNC_ENV, "1")
    assert RunLog(tmp_path, "r1", "fusion").fsync is True
    assert RunLog(tmp_path, "r1", "fusion", fsync=False).fsync is False


def test_a_record_is_on_disk_when_append_returns_without_fsync(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "fsync", lambda fd: calls.append(fd))
    log = RunLog(tmp_path, "r1", "fusion", fsync=False)
    log.append("scan", {"view": 1})
    # Another reader (as a restarted process would be) sees the record at once.
    assert [r.kind for r in read_records(log.path)] == ["scan"] and calls == []
    RunLog(tmp_path, "r1", "fusion", fsync=True).append("scan", {"view": 2})
    assert len(calls) == 1 and len(read_records(log.path)) == 2
