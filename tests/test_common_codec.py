"""Codec: every message round-trips; every kind of bad input is rejected with a clear error."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import messages as m
from common.codec import MESSAGE_TYPES, DecodeError, _to_wire, decode, encode


def _grasp(k=0.0):
    return m.Grasp(p1=np.array([k, 0, 0.0]), p2=np.array([k, 0.05, 0]), n1=np.array([0, -1.0, 0]),
                   n2=np.array([0, 1.0, 0]), width=0.05, q_friction=1.0, q_distance=0.9,
                   quality=0.95, mu_min=0.0)


def _report():
    return m.RegistrationReport(view_id=3, accepted=True, reason="ok", rule="accepted",
                                n_points=100, correspondences=40, mean_error_mm=0.3,
                                fitness=0.4, T_world_sensor=np.eye(4), pose_error_mm=0.1)


def examples():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    return [
        m.RunRequest(run_id="r", object="block", initial_view_id=1),
        m.ScanRequest(run_id="r", object="block", view_id=1, azimuth_deg=0.0, elevation_deg=45.0),
        m.Scan(run_id="r", object="block", view_id=1, azimuth_deg=0.0, elevation_deg=45.0,
               points=pts, T_world_sensor=np.eye(4), view_direction=np.array([0, 0, 1.0]),
               T_world_sensor_true=np.eye(4)),
        _report(),
        m.FusedCloud(run_id="r", object="block", views=[1, 9], points=pts, view_dirs=pts,
                     registration=_report()),
        m.Patches(run_id="r", n_views=1, centres=pts[:4], normals=pts[:4],
                  n_points=np.arange(4), mse_m2=np.zeros(4), labels=np.full(50, -1)),
        _grasp(),
        m.GraspSet(run_id="r", n_views=2, n_points=50, n_patches=4, grasps_considered=12,
                   pairs_scored=6, force_closure=1, grasps=[_grasp(), _grasp(1.0)],
                   centroid=np.zeros(3)),
        m.ViewDecision(run_id="r", step=1, cell_ids=np.arange(17), votes=np.ones(17),
                       scores=np.ones(17) / 2, seen=[1], excluded=[2], chosen_id=9,
                       chosen_azimuth_deg=180.0, chosen_elevation_deg=45.0, total_votes=8.5,
                       cell_directions=np.eye(3)[[0] * 17]),
        m.RunResult(run_id="r", object="block", success=True, reason="good grasp",
                    views=[{"azimuth_deg": 0.0, "elevation_deg": 45.0}], quality_after=[0.0, 0.9],
                    grasp=_grasp()),
        m.ErrorReport(service="fusion", key="nbv/x", error="bad"),
    ]


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_equal(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_every_message_type_has_an_example():
    assert {type(x).__name__ for x in examples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    back = decode(encode(msg))
    assert _equal(msg, back)
    assert decode(encode(msg), expected=type(msg)) is not None


def _scan_wire():
    return _to_wire(examples()[2])


def test_wrong_expected_type():
    with pytest.raises(DecodeError, match="expected a Scan message, got ScanRequest"):
        decode(encode(examples()[1]), expected=m.Scan)


def test_truncated():
    data = encode(examples()[2])
    for cut in (1, 10, len(data) // 2, len(data) - 1):
        with pytest.raises(DecodeError, match="msgpack"):
            decode(data[:cut])


def test_wrong_dtype():
    w = _scan_wire()
    w["f"]["points"]["nd"] = "<f4"
    w["f"]["points"]["b"] = w["f"]["points"]["b"][: len(w["f"]["points"]["b"]) // 2]
    with pytest.raises(DecodeError, match=r"Scan.points: expected dtype float64, got float32"):
        decode(msgpack.packb(w))


def test_wrong_shape():
    w = _scan_wire()
    w["f"]["points"]["s"] = [75, 2]
    with pytest.raises(DecodeError, match=r"Scan.points: expected shape \(n, 3\), got \(75, 2\)"):
        decode(msgpack.packb(w))


def test_nan_rejected_on_decode_and_encode():
    w = _scan_wire()
    arr = np.frombuffer(w["f"]["points"]["b"], dtype="<f8").copy()
    arr[7] = np.nan
    w["f"]["points"]["b"] = arr.tobytes()
    with pytest.raises(DecodeError, match="Scan.points: expected finite values, got 1 NaN/Inf"):
        decode(msgpack.packb(w))
    bad = dataclasses.replace(examples()[2], points=arr.reshape(-1, 3))
    with pytest.raises(DecodeError, match="finite"):
        encode(bad)


def test_oversize_declared_shape():
    w = _scan_wire()
    w["f"]["points"]["s"] = [100_000_000, 3]
    with pytest.raises(DecodeError, match="expected at most .* elements"):
        decode(msgpack.packb(w))


def test_byte_count_mismatch():
    w = _scan_wire()
    w["f"]["points"]["s"] = [51, 3]
    with pytest.raises(DecodeError, match=r"needs 1224 bytes, got 1200"):
        decode(msgpack.packb(w))


def test_wrong_schema_version():
    w = _scan_wire()
    w["v"] = 99
    with pytest.raises(DecodeError, match=r"expected schema version 4, got 99 \(sent by a newer"):
        decode(msgpack.packb(w))


def test_old_grasp_messages_are_rejected_naming_the_change():
    """A version-1 Grasp (before executable grasps) is refused, saying what changed."""
    import numpy as np

    from common.codec import SCHEMA_VERSION, encode
    from common.messages import Grasp

    assert SCHEMA_VERSION == 4
    g = Grasp(p1=np.zeros(3), p2=np.ones(3), n1=np.array([-1.0, 0, 0]), n2=np.array([1.0, 0, 0]),
              width=1.0)
    w = msgpack.unpackb(encode(g), raw=False)
    assert set(w["f"]) >= {"approach", "T_world_gripper", "clearance_m", "opening_m",
                           "q_gravity"}
    w["v"] = 1
    for f in ("approach", "T_world_gripper", "clearance_m", "opening_m", "q_gravity"):
        del w["f"][f]
    with pytest.raises(DecodeError, match=r"Grasp: expected schema version 4, got 1 \(sent by "
                                          r"an older nbv-grasp; v2: Grasp gained approach.*; "
                                          r"v3: GraspSet gained mu"):
        decode(msgpack.packb(w, use_bin_type=True))
    # The new fields round-trip; an unchecked grasp carries None.
    full = Grasp(p1=np.zeros(3), p2=np.ones(3), n1=np.array([-1.0, 0, 0]),
                 n2=np.array([1.0, 0, 0]), width=1.0, approach=np.array([0, 0, -1.0]),
                 T_world_gripper=np.eye(4), clearance_m=0.004, opening_m=0.06, q_gravity=0.8)
    back = decode(encode(full))
    np.testing.assert_array_equal(back.T_world_gripper, np.eye(4))
    assert (back.clearance_m, back.opening_m, back.q_gravity) == (0.004, 0.06, 0.8)
    assert decode(encode(g)).approach is None and "approach" not in g.as_dict()
    assert back.as_dict()["q_gravity"] == 0.8


def test_missing_and_unknown_fields():
    w = _scan_wire()
    del w["f"]["run_id"]
    with pytest.raises(DecodeError, match="Scan.run_id: expected a value, the field is missing"):
        decode(msgpack.packb(w))
    w = _scan_wire()
    w["f"]["colour"] = 1
    with pytest.raises(DecodeError, match="unexpected field"):
        decode(msgpack.packb(w))


def test_wrong_scalar_type():
    w = _scan_wire()
    w["f"]["view_id"] = "seven"
    with pytest.raises(DecodeError, match="Scan.view_id: expected <class 'int'>, got str"):
        decode(msgpack.packb(w))


def test_unknown_type_and_non_message():
    with pytest.raises(DecodeError, match="got type 'Nope'"):
        decode(msgpack.packb({"type": "Nope", "v": 1, "f": {}}))
    with pytest.raises(DecodeError, match="expected a message map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(DecodeError, match="0 bytes"):
        decode(b"")


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=400))
def test_random_bytes_never_crash(data):
    try:
        decode(data)
    except DecodeError as exc:
        assert "expected" in str(exc)


@settings(max_examples=100, deadline=None)
@given(n=st.integers(0, 200), seed=st.integers(0, 2**31 - 1),
       az=st.floats(0, 360), el=st.floats(-90, 90))
def test_scan_round_trip_property(n, seed, az, el):
    pts = np.random.default_rng(seed).normal(size=(n, 3))
    msg = m.Scan(run_id="r", object="o", view_id=seed % 17, azimuth_deg=az, elevation_deg=el,
                 points=pts, T_world_sensor=np.eye(4), view_direction=np.array([1.0, 0, 0]))
    back = decode(encode(msg), expected=m.Scan)
    assert np.array_equal(back.points, pts) and back.azimuth_deg == az


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_mutated_valid_message_rejected_or_valid(data):
    """Flip bytes of a valid message: decoding either fails clearly or yields a valid message."""
    raw = bytearray(encode(examples()[4]))
    for _ in range(data.draw(st.integers(1, 5))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    try:
        msg = decode(bytes(raw))
    except DecodeError:
        return
    encode(msg)  # what decoded must itself be a valid message


def test_nested_message_validated_on_encode():
    g = dataclasses.replace(_grasp(), p1=np.array([np.nan, 0, 0]))
    gs = dataclasses.replace(examples()[7], grasps=[g])
    with pytest.raises(DecodeError, match="Grasp.p1: expected finite"):
        encode(gs)
