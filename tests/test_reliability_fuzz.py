"""Bad input (issue 6, item 1): >= 2,000 malformed payloads on every subscribed key and every
queryable of every service, against ONE set of real processes; then a valid search still
finds the same grasp as in process, and no process died.

Payloads are built from a valid message of the key's type with one defect each (seeded RNG):
random bytes, truncated msgpack, a wrong schema version or type, a wrong dtype or shape, NaN or
Inf, an empty cloud, an absurd declared size (10^8 points, or a msgpack bin declaring 10^8
bytes), a wrong scalar type, a missing or unknown field, array bytes that do not match the
declared shape. Queryables that take a request also get requests that decode but are refused
(unknown view, another object, bad run id, unknown strategy, zero views).

What is counted: per subscription, the receiving service's own input counts (its liveliness
info) and the ``ErrorReport``s seen on ``nbv/*/error``; per queryable, the ``reply_err``
answers. The planner's per-run keys exist only during a run: they are fuzzed while fusion is
held with SIGSTOP after the run's first scan (the planner is then waiting for its registration
report); fusion is continued and that run must end as an undisturbed run does.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
from helpers_zenoh import client_config, free_port, loopback, start_router, start_service

from common.codec import SCHEMA_VERSION, DecodeError, _to_wire, decode, encode
from common.keys import KeySpace
from common.messages import (
    ErrorReport,
    FusedCloud,
    Grasp,
    GraspSet,
    Patches,
    RegistrationReport,
    RunRequest,
    RunResult,
    Scan,
    ScanRequest,
)
from common.transport import list_alive, open_session
from services.runtime.stack import request_run

pytestmark = pytest.mark.integration

K = KeySpace()
N_PER_KEY = 2000
SEED = 0
SERVICES = ("scanner", "fusion", "grasp", "planner", "recorder")


# -- payloads ---------------------------------------------------------------------------------
def _grasp() -> Grasp:
    return Grasp(p1=np.zeros(3), p2=np.array([0.02, 0, 0]), n1=np.array([-1.0, 0, 0]),
                 n2=np.array([1.0, 0, 0]), width=0.02, quality=0.5)


def _report() -> RegistrationReport:
    return RegistrationReport(view_id=1, accepted=True, reason="r", rule="first", n_points=50,
                              correspondences=0, mean_error_mm=None, fitness=1.0,
                              T_world_sensor=np.eye(4))


def templates(run_id: str) -> dict:
    """A valid message of every type a service reads."""
    pts = np.random.default_rng(1).uniform(-0.02, 0.02, (50, 3))
    dirs = np.tile([0.0, 0.0, 1.0], (50, 1))
    return {
        Scan: Scan(run_id=run_id, object="block", view_id=1, azimuth_deg=0.0,
                   elevation_deg=45.0, points=pts, T_world_sensor=np.eye(4),
                   view_direction=np.array([0.0, 0.0, 1.0])),
        FusedCloud: FusedCloud(run_id=run_id, object="block", views=[1], points=pts,
                               view_dirs=dirs, registration=_report()),
        RunResult: RunResult(run_id=run_id, object="block", success=True, reason="ok",
                             views=[], quality_after=[0.5], grasp=_grasp()),
        RegistrationReport: _report(),
        Patches: Patches(run_id=run_id, n_views=1, centres=pts[:4], normals=dirs[:4],
                         n_points=np.arange(4), mse_m2=np.zeros(4)),
        GraspSet: GraspSet(run_id=run_id, n_views=1, n_points=50, n_patches=4,
                           grasps_considered=1, pairs_scored=1, force_closure=1,
                           grasps=[_grasp()], centroid=np.zeros(3)),
        ErrorReport: ErrorReport(service="fusion", key=K.scan(run_id, 1), error="e"),
        ScanRequest: ScanRequest(run_id=run_id, object="block", view_id=1, azimuth_deg=0.0,
                                 elevation_deg=45.0),
        RunRequest: RunRequest(run_id=run_id),
    }


def _arrays(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if "array" in f.metadata]


def _scalar_defect(wire: dict, cls, rng) -> None:
    f = rng.choice([f for f in dataclasses.fields(cls) if "array" not in f.metadata])
    v = wire["f"][f.name]
    wire["f"][f.name] = 7 if isinstance(v, str) else ("x" if not isinstance(v, list) else 3.5)
    if isinstance(v, dict) or v is None:
        wire["f"][f.name] = [1, "x"]


def _array_map(dtype: str, shape: tuple, fill: float = 0.0) -> dict:
    a = np.full(shape, fill, dtype=np.dtype(dtype))
    return {"nd": a.dtype.str, "s": list(shape), "b": a.tobytes()}


#: Array descriptors that reached np.dtype / np.frombuffer unguarded before issue 13.
BAD_DESCRIPTORS = ["(1000000000,)f8", ",", "S0", {}, []]


def malformed(msg, n: int, rng, *, decodable_ok: bool) -> list[tuple[str, bytes]]:
    """``n`` payloads, each one defect away from ``msg`` (``decodable_ok``: may include an
    empty cloud, which decodes and must be refused by the service itself)."""
    cls, good = type(msg), encode(msg)
    arrays = _arrays(cls)
    clouds = [f for f in arrays if f.name in ("points", "view_dirs")]
    kinds = ["random", "truncated", "version", "type", "dtype", "shape", "nan", "empty",
             "huge", "scalar", "fields", "bytes", "descriptor"]
    out = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        wire = msgpack.unpackb(good, raw=False)
        f = wire["f"]
        arr = arrays[rng.integers(len(arrays))] if arrays else None
        if kind == "random":
            out.append((kind, rng.bytes(int(rng.integers(0, 600)))))
            continue
        if kind == "truncated":
            out.append((kind, good[:int(rng.integers(0, len(good)))]))
            continue
        if kind == "huge" and i % 24 >= 12:  # a bin32 header declaring 10^8 bytes, then 16
            out.append((kind, b"\xc6" + (10**8).to_bytes(4, "big") + rng.bytes(16)))
            continue
        if kind == "version":
            v = SCHEMA_VERSION  # older, newer, junk
            wire["v"] = [0, v - 1, v + 1, str(v), None, -1][i % 6]
        elif kind == "type":
            choice = i % 4
            if choice == 0:
                wire = [1, 2, 3]
            else:
                wire["type"] = ["Nope", 7, "Scan" if cls is not Scan else "Grasp"][choice - 1]
        elif kind == "empty" and decodable_ok and clouds:
            for c in clouds:
                f[c.name] = _array_map("<f8", (0, 3))
        elif kind == "descriptor" and arr is not None:
            # issue 13: each of these once crashed the codec (uncounted, unreported)
            nd = BAD_DESCRIPTORS[(i // len(kinds)) % len(BAD_DESCRIPTORS)]
            f[arr.name] = {"nd": nd, "s": [0], "b": b""}
        elif kind in ("dtype", "shape", "nan", "huge", "bytes") and arr is not None:
            spec = arr.metadata["array"]
            shape = tuple(4 if s is None else s for s in spec[1])
            if kind == "dtype":
                f[arr.name] = _array_map(["<f4", ">f8", "|u1", "<i4"][i % 4] if
                                         spec[0] != "<i4" else "<f8", shape)
            elif kind == "shape":
                wrong = ((*shape[:-1], shape[-1] + 1 + i % 3) if spec[1][-1] is not None
                         and i % 2 else (*shape, 1 + i % 3))
                f[arr.name] = _array_map(spec[0], wrong)
            elif kind == "nan" and spec[0] == "<f8":
                f[arr.name] = _array_map(spec[0], shape, [np.nan, np.inf, -np.inf][i % 3])
            elif kind == "huge":
                f[arr.name] = {"nd": spec[0], "s": [10**8, *shape[1:]], "b": b"\0" * 48}
            elif kind == "bytes":
                m = _array_map(spec[0], shape)
                m["b"] = m["b"][:-1 - int(rng.integers(0, 8))]
                f[arr.name] = m
            else:
                _scalar_defect(wire, cls, rng)
        elif kind == "nan":
            floats = [k for k, v in f.items() if isinstance(v, float)]
            f[floats[i % len(floats)]] = [np.nan, np.inf, -np.inf][i % 3]
        elif kind == "fields":
            if i % 2:
                f["unexpected_field"] = 1
            else:
                required = [d.name for d in dataclasses.fields(cls)
                            if d.default is dataclasses.MISSING and
                            d.default_factory is dataclasses.MISSING]
                del f[required[i % len(required)]]
        else:
            _scalar_defect(wire, cls, rng)
        out.append((kind, msgpack.packb(wire, use_bin_type=True)))
    return out


def refused(msg, n: int) -> list[tuple[str, bytes]]:
    """Requests that decode but that the queryable must refuse."""
    bad = {ScanRequest: [{"view_id": 999}, {"object": "bunny"}, {"run_id": "a/b"}],
           RunRequest: [{"strategy": "oracle"}, {"max_views": 0}, {"run_id": "a/b"},
                        {"earlier_grasps": "never"}]}[type(msg)]
    out = []
    for i in range(n):
        wire = _to_wire(msg)  # not encode(): it refuses the run id 'a/b' itself
        wire["f"].update(bad[i % len(bad)])
        out.append(("refused", msgpack.packb(wire, use_bin_type=True)))
    return out


def undecodable(payloads, cls) -> int:
    bad = 0
    for _, p in payloads:
        try:
            decode(p, cls)
        except DecodeError:
            bad += 1
    return bad


# -- the network side -------------------------------------------------------------------------
class Collector:
    """Every sample on a key expression, kept raw (a callback: never pushes back on zenoh)."""

    def __init__(self, session, key_expr: str):
        self.samples: list[tuple[str, bytes]] = []
        self._decoded: list[ErrorReport] = []
        self._seen = 0  # samples already decoded
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def reports(self) -> list[ErrorReport]:
        """The samples that are ErrorReports (the test's own junk on an error key is not)."""
        with self._lock:
            # a copy: the callback appends while this decodes (iterating the live list here
            # once decoded the samples that arrived meanwhile twice, extra "recorder" reports)
            new = self.samples[self._seen:]
            self._seen += len(new)
        for _, p in new:
            try:
                self._decoded.append(decode(p, ErrorReport))
            except DecodeError:
                pass
        return list(self._decoded)


def put_all(session, key_of, payloads) -> None:
    import zenoh

    for i, (_, p) in enumerate(payloads):
        session.put(key_of(i), p, congestion_control=zenoh.CongestionControl.BLOCK)


def query_all(session, key: str, payloads, batch: int = 100) -> tuple[int, list[str]]:
    """``(ok replies, error texts)`` of one query per payload, ``batch`` in flight at a time."""
    oks, errs = 0, []
    for start in range(0, len(payloads), batch):
        pending = [session.get(key, payload=p, timeout=20.0)
                   for _, p in payloads[start:start + batch]]
        for replies in pending:
            for r in replies:
                if r.ok is not None:
                    oks += 1
                else:
                    errs.append(r.err.payload.to_bytes().decode("utf-8", errors="replace"))
    return oks, errs


def inputs(session) -> dict:
    """``{service: {key_expr: counts}}`` from every live service's liveliness info."""
    return {a.service: a.inputs or {} for a in list_alive(session, 1.0, keys=K)}


def wait_received(session, want: dict, timeout_s: float = 60.0) -> dict:
    """Poll until ``inputs[service][key]["received"] >= n`` for every ``(service, key): n``."""
    deadline = time.monotonic() + timeout_s
    while True:
        now = inputs(session)
        got = {sk: now.get(sk[0], {}).get(sk[1], {}).get("received", 0) for sk in want}
        if all(got[sk] >= n for sk, n in want.items()) or time.monotonic() > deadline:
            return now
        time.sleep(0.2)


def wait_reports(errors: Collector, pred, n: int, timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        k = sum(1 for r in errors.reports() if pred(r))
        if k >= n or time.monotonic() > deadline:
            return k
        time.sleep(0.2)


def clear_text(text: str) -> bool:
    """Names what was expected and what arrived, in one of the codec's phrasings: "expected
    X, got Y", "expected a value, the field is missing", "unexpected field(s) [...]",
    "declared dtype D shape S needs N bytes, got M", and the view sphere's "view id N is not
    on sphere S (ids 1..17)"."""
    return (("expected" in text and ("got" in text or "field is missing" in text))
            or "unexpected field" in text or ("needs" in text and "got" in text)
            or ("is not on sphere" in text and "(ids " in text))


def in_process_reference():
    from common.params import LoopParams, PerceptionParams
    from services.commands.scan import scanner_from_args
    from services.planner.loop import run_search
    from services.planner.planner import make_strategy

    scanner = scanner_from_args(argparse.Namespace(object="block", seed=SEED))
    row = scanner.view_sphere.index_of((0.0, 45.0))
    return run_search(scanner, row, make_strategy("seed", LoopParams()), LoopParams(),
                      PerceptionParams()).result


def assert_same_result(got, ref) -> None:
    assert got.success and got.grasp is not None, got.reason
    assert [v["id"] for v in got.views] == [v["id"] for v in ref.views]
    np.testing.assert_allclose(got.quality_after, ref.quality_after, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.grasp.p1, ref.grasp.p1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.grasp.p2, ref.grasp.p2, rtol=0, atol=1e-9)


# -- the test ---------------------------------------------------------------------------------
def test_thousands_of_malformed_messages_per_key_leave_every_service_serving(tmp_path):
    rng = np.random.default_rng(SEED)
    ref = in_process_reference()
    T = templates("fuzz")
    ep = loopback(free_port())
    procs, table = {}, []
    t_start = time.perf_counter()
    with start_router(ep) as router:
        try:
            args = {"scanner": ["--object", "block", "--seed", str(SEED)],
                    "recorder": ["--out-dir", str(tmp_path / "runs")]}
            for name in SERVICES:
                procs[name] = start_service(name, ep, "--log-level", "ERROR",
                                            *args.get(name, []))
            with open_session(client_config(ep), wait_connected_s=5) as session:
                from services.runtime.stack import wait_ready
                wait_ready(session, K, 60.0)
                errors = Collector(session, K.error())
                captured = Collector(session, K.scans("fuzzq"))
                _fuzz_subscriptions(session, errors, rng, T, table)
                _fuzz_queryables(session, rng, table, captured)
                held = _fuzz_planner_run_keys(session, errors, rng, procs["fusion"], table)
                assert_same_result(held, ref)
                final = request_run(session, K, RunRequest("final", seed=SEED), timeout_s=60)
                assert_same_result(final, ref)
                _every_input_counted_and_reported(session, errors, table)
                alive = {a.service for a in list_alive(session, 1.0, keys=K)}
                by_service = Counter(r.service for r in errors.reports())
        finally:
            died = {n: p.popen.poll() for n, p in procs.items()}
            for p in procs.values():
                p.__exit__(None, None, None)
        assert router.popen.poll() is None
    print(f"\nfuzz: {sum(r[1] for r in table)} malformed messages on "
          f"{sum(1 for r in table if r[1])} keys in "
          f"{time.perf_counter() - t_start:.1f} s; ErrorReports by service "
          f"{dict(by_service)}")
    for row in table:
        print("  {:<34} {:>5} sent  {}".format(*row) if row[1] else
              f"  {row[0]:<34}             {row[2]}")
    assert died == dict.fromkeys(SERVICES), died
    assert set(SERVICES) <= alive


def _fuzz_subscriptions(session, errors, rng, T, table) -> None:
    """Fusion's scan and result keys and grasp's cloud key (the recorder reads all three)."""
    plan = [("fusion", K.scans(), Scan, lambda i: K.scan("fuzz", i % 17 + 1)),
            ("fusion", K.result(), RunResult, lambda i: K.result("fuzz")),
            ("grasp", K.fused_cloud(), FusedCloud, lambda i: K.fused_cloud("fuzz"))]
    before = inputs(session)
    sent = {}
    for service, sub_key, cls, key_of in plan:
        payloads = malformed(T[cls], N_PER_KEY, rng, decodable_ok=True)
        n_bad = undecodable(payloads, cls)
        put_all(session, key_of, payloads)
        sent[(service, sub_key)] = (payloads, n_bad, key_of(0))
    want = {sk: before.get(sk[0], {}).get(sk[1], {}).get("received", 0) + len(v[0])
            for sk, v in sent.items()}
    after = wait_received(session, want)
    for (service, sub_key), (payloads, n_bad, key) in sent.items():
        b = before.get(service, {}).get(sub_key, {})
        a = after[service][sub_key]
        delta = {k: a[k] - b.get(k, 0) for k in a}
        prefix = key.rsplit("/", 1)[0] if service == "fusion" and "scan" in key else key

        def about(r, service=service, prefix=prefix):
            return r.service == service and r.key.startswith(prefix)

        n_reports = wait_reports(errors, about, len(payloads))
        texts = [r.error for r in errors.reports() if about(r)]
        table.append((key, len(payloads), f"{service}: {delta}; {n_reports} ErrorReports"))
        assert delta == {"received": len(payloads), "handled": 0, "rejected": n_bad,
                         "failed": len(payloads) - n_bad}, (key, delta)
        assert n_reports == len(payloads), (key, n_reports)
        assert all(clear_text(t) for t in texts), [t for t in texts if not clear_text(t)][:3]
    t0 = time.perf_counter()
    recorder = wait_reports(errors, lambda r: r.service == "recorder",
                            sum(v[1] for v in sent.values()), timeout_s=90.0)
    print(f"\nfuzz: the recorder (drawing at idle priority) reported {recorder} after "
          f"{time.perf_counter() - t0:.1f} s more")
    table.append(("nbv/** (recorder)", sum(len(v[0]) for v in sent.values()),
                  f"recorder: {recorder} ErrorReports (the empty clouds decode: recorded)"))
    assert recorder >= sum(v[1] for v in sent.values())


def _fuzz_queryables(session, rng, table, captured) -> None:
    req = templates("fuzzq")
    for key, cls, who in ((K.scan_request(), ScanRequest, "scanner on nbv/scan/request"),
                          (K.run_request(), RunRequest, "planner on nbv/planner/run")):
        payloads = malformed(req[cls], N_PER_KEY, rng, decodable_ok=False)
        assert undecodable(payloads, cls) == len(payloads)
        payloads += refused(req[cls], 40)
        oks, errs = query_all(session, key, payloads)
        table.append((key, len(payloads), f"{len(errs)} reply_err, {oks} replies"))
        assert (oks, len(errs)) == (0, len(payloads)), (key, oks, errs[:3])
        assert all(e.startswith(who) and clear_text(e) for e in errs), \
            [e for e in errs if not (e.startswith(who) and clear_text(e))][:3]
    assert captured.samples == []  # no junk request made the scanner capture
    # These take no request: a payload is ignored and the usual JSON answer must come back.
    junk = malformed(req[ScanRequest], N_PER_KEY, rng, decodable_ok=False)
    n_alive = len(list_alive(session, 1.0, keys=K))
    for key, per_query in ((K.scanner_views(), 1), (K.recordings(), 1),
                           (K.alive_all(), n_alive)):
        oks, errs = query_all(session, key, junk)
        table.append((key, len(junk), f"{oks} JSON replies, {len(errs)} errors (no input)"))
        assert (oks, errs) == (per_query * len(junk), []), (key, oks, errs[:3])


def _fuzz_planner_run_keys(session, errors, rng, fusion, table):
    """Hold fusion (SIGSTOP) once the run's first scan is out, fuzz the keys the planner reads
    during a run, continue fusion; return the run's result."""
    run_id = "held"
    T = templates(run_id)
    scans = Collector(session, K.scans(run_id))
    result = {}
    fusion.popen.send_signal(signal.SIGSTOP)
    t_hold = time.perf_counter()
    try:
        worker = threading.Thread(target=lambda: result.update(r=request_run(
            session, K, RunRequest(run_id, seed=SEED), timeout_s=90)), daemon=True)
        worker.start()
        deadline = time.monotonic() + 30
        while not scans.samples:
            assert time.monotonic() < deadline, "the held run's first scan never came"
            time.sleep(0.02)
        plan = [(K.registration(run_id), RegistrationReport), (K.patches(run_id), Patches),
                (K.grasps(run_id), GraspSet), (K.error("scanner"), ErrorReport)]
        sent = []
        for key, cls in plan:
            payloads = malformed(T[cls], N_PER_KEY, rng, decodable_ok=False)
            assert undecodable(payloads, cls) == len(payloads)
            put_all(session, lambda i, key=key: key, payloads)
            sent.append((key, len(payloads)))
        for key, n in sent:
            k = wait_reports(errors, lambda r, key=key: r.service == "planner" and r.key == key,
                             n, timeout_s=5.0)
            table.append((key, n, f"planner: {k} ErrorReports (during run {run_id!r})"))
            assert k == n, (key, k)
    finally:
        held_s = time.perf_counter() - t_hold
        fusion.popen.send_signal(signal.SIGCONT)
    worker.join(90)
    table.append(("(fusion held)", 0, f"{held_s:.1f} s with SIGSTOP"))
    return result["r"]


def _every_input_counted_and_reported(session, errors, table, timeout_s: float = 120.0) -> None:
    """After the flood: for every input of every service (its liveliness ``inputs``),
    received = handled + rejected + failed, and the service published one ErrorReport for
    each rejected or failed one. Waits for the recorder (drawing at idle priority) to catch
    up: its counts must stop changing and match its reports."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        now = inputs(session)
        by_service = Counter(r.service for r in errors.reports())
        bad = {s: sum(c["rejected"] + c["failed"] for c in ins.values())
               for s, ins in now.items()}
        settled = now == last and all(by_service[s] == bad[s] for s in bad)
        if settled or time.monotonic() > deadline:
            break
        last = now
        time.sleep(1.0)
    for service, ins in sorted(now.items()):
        for key, c in sorted(ins.items()):
            table.append((f"{service} {key}", 0, f"counts {c}"))
            assert c["received"] == c["handled"] + c["rejected"] + c["failed"], (service, key, c)
    if {s: by_service[s] for s in bad} != bad:  # say where the difference is, then fail
        mine = Counter((r.service, r.outcome, "/".join(r.key.split("/")[:2]), r.error[:40])
                       for r in errors.reports() if by_service[r.service] != bad.get(r.service))
        print("reports of the services whose counts differ:", mine.most_common(12))
        print("their counts:", {s: now[s] for s in bad if by_service[s] != bad[s]})
    assert {s: by_service[s] for s in bad} == bad, (dict(by_service), bad)
    assert set(SERVICES) <= set(now), now
    # every service reports the inputs it has: the planner its run queryable and, summed over
    # runs, its per-run subscriptions; the scanner its request queryable; the recorder nbv/**
    assert {K.scan_request()} <= set(now["scanner"])
    assert {K.run_request(), K.registration(), K.patches(), K.grasps(), K.error("scanner"),
            K.error("fusion"), K.error("grasp")} <= set(now["planner"])
    assert K.everything() in now["recorder"]
