"""Key expressions: concrete keys for writers, wildcards that match them for readers."""

from __future__ import annotations

import pytest
import zenoh

from common.keys import KeySpace, check_chunk

K = KeySpace()


def test_concrete_keys_have_the_documented_shape():
    assert K.scan_request() == "nbv/scan/request"
    assert K.scan("run-1", 3) == "nbv/scan/run-1/3"
    assert K.fused_cloud("r1") == "nbv/fusion/r1/cloud"
    assert K.registration("r1") == "nbv/fusion/r1/registration"
    assert K.patches("r1") == "nbv/grasp/r1/patches"
    assert K.grasps("r1") == "nbv/grasp/r1/grasps"
    assert K.decision("r1") == "nbv/planner/r1/decision"
    assert K.result("r1") == "nbv/planner/r1/result"
    assert K.run_request() == "nbv/planner/run"
    assert K.error("fusion") == "nbv/fusion/error"
    assert K.alive("scanner", "host-12") == "nbv/alive/scanner/host-12"


def test_prefix_moves_every_key():
    lab = KeySpace("lab/nbv")
    assert lab.scan("r", 1) == "lab/nbv/scan/r/1"
    assert lab.everything() == "lab/nbv/**"
    assert lab.alive_all() == "lab/nbv/alive/*/*"


@pytest.mark.parametrize(("reader", "writer"), [
    (K.scans(), K.scan("r1", 7)),
    (K.scans("r1"), K.scan("r1", 7)),
    (K.fused_cloud(), K.fused_cloud("r9")),
    (K.result(), K.result("r9")),
    (K.error(), K.error("grasp")),
    (K.alive_all(), K.alive("echo", "a-1")),
    (K.alive_all("echo"), K.alive("echo", "a-1")),
    (K.everything(), K.decision("r2")),
])
def test_reader_wildcards_include_writer_keys(reader, writer):
    assert zenoh.KeyExpr(reader).includes(zenoh.KeyExpr(writer))


@pytest.mark.parametrize(("reader", "writer"), [
    (K.scans("r1"), K.scan("r2", 7)),          # another run
    (K.alive_all("echo"), K.alive("scanner", "a")),
    (K.error(), K.scan("r1", 1)),
    (KeySpace("other").everything(), K.scan("r1", 1)),
])
def test_reader_wildcards_exclude_other_keys(reader, writer):
    assert not zenoh.KeyExpr(reader).intersects(zenoh.KeyExpr(writer))


@pytest.mark.parametrize("bad", ["a/b", "*", "**", "x$y", "q?", "#", "@admin", "", "a b"])
def test_bad_chunks_are_refused_with_what_arrived(bad):
    with pytest.raises(ValueError, match="expected one key chunk") as info:
        K.scan(bad, 1)
    assert repr(bad) in str(info.value)


def test_chunk_types():
    assert check_chunk(12, "view_id") == "12"
    with pytest.raises(ValueError, match="expected a str or int"):
        check_chunk(True, "view_id")
    with pytest.raises(ValueError, match="expected a str or int"):
        check_chunk(1.5, "view_id")
    with pytest.raises(ValueError, match="key prefix"):
        KeySpace("nbv/*")


def test_parse_round_trips():
    assert K.parse_alive(K.alive("grasp", "vm-77")) == ("grasp", "vm-77")
    assert K.parse_scan(K.scan("r1", 12)) == ("r1", 12)
    with pytest.raises(ValueError, match="expected nbv/alive/<service>/<instance>"):
        K.parse_alive("nbv/alive/grasp")
    with pytest.raises(ValueError, match="expected a key under 'nbv/'"):
        K.parse_scan("lab/scan/r1/1")
    with pytest.raises(ValueError, match="view_id:int"):
        K.parse_scan("nbv/scan/r1/top")
