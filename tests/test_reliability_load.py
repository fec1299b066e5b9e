"""Load (issue 6, item 3): a burst of 200 clouds of 200k points into fusion's input key,
published as fast as a reliable, blocking publisher allows; none may be dropped.

Counted on both sides: the publisher counts its puts; fusion counts, in its own process, every
sample its ``nbv/scan/*/*`` subscription took from zenoh (``Subscription.counts``, reported in
its liveliness info: what ``nbv status --json`` shows as ``inputs``). The clouds travel the
real path (zenoh router -> fusion's subscription -> codec validation of 600k finite floats ->
``fuse_scan``), but are made cheap to process: all 200k points lie within 10 um of one point,
so ``fuse_scan`` refuses each as a first scan too small to start a model (~10 ms) instead of
estimating 200k normals (~0.5 s). Each refusal is a ``failed`` count plus an ``ErrorReport``
(drop QoS, so those are counted for information, not as the proof).
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from helpers_zenoh import client_config, free_port, loopback, start_router, start_service

from common.codec import encode
from common.keys import KeySpace
from common.messages import ErrorReport, Scan
from common.transport import list_alive, open_session, publish, subscribe

pytestmark = pytest.mark.integration

K = KeySpace()
N_CLOUDS = 200
N_POINTS = 200_000
RUN_ID = "load"
#: Seconds without a new sample at fusion after which the rest count as lost.
STALL_S = 30.0


def cloud(view_id: int, points: np.ndarray) -> Scan:
    return Scan(run_id=RUN_ID, object="block", view_id=view_id, azimuth_deg=0.0,
                elevation_deg=45.0, points=points, T_world_sensor=np.eye(4),
                view_direction=np.array([0.0, 0.0, 1.0]), stamp=time.time())


def fusion_counts(session) -> dict | None:
    for a in list_alive(session, 1.0, keys=K):
        if a.service == "fusion" and a.inputs is not None:
            return a.inputs.get(K.scans())
    return None


def test_a_burst_of_200_large_clouds_reaches_fusion_without_a_loss():
    rng = np.random.default_rng(0)
    points = 1e-5 * rng.standard_normal((N_POINTS, 3))
    size = len(encode(cloud(0, points)))
    ep = loopback(free_port())
    with start_router(ep) as router, \
            start_service("fusion", ep, "--log-level", "ERROR") as fusion, \
            open_session(client_config(ep), wait_connected_s=5) as session:
        reports, lock = [0], threading.Lock()

        def on_report(_r: ErrorReport) -> None:
            with lock:
                reports[0] += 1

        with subscribe(session, K.error("fusion"), on_report, ErrorReport):
            deadline = time.monotonic() + 30
            while fusion_counts(session) is None:
                assert fusion.popen.poll() is None, fusion.stderr_text()
                assert time.monotonic() < deadline, "fusion did not come up"
                time.sleep(0.1)
            sent = 0
            t0 = time.perf_counter()
            for i in range(N_CLOUDS):
                publish(session, K.scan(RUN_ID, i + 1), cloud(i + 1, points))
                sent += 1
            t_pub = time.perf_counter() - t0
            # Wait while fusion makes progress: a loss shows as the count stopping short of
            # N_CLOUDS; a slow host only as a slower count (a fixed 60 s once ran out on a
            # host that went 17x slower for a minute, 199 of 200 received and still rising).
            counts = fusion_counts(session)
            seen, stalled_at, give_up = counts["received"], time.monotonic(), \
                time.monotonic() + 600
            while counts["received"] < N_CLOUDS and time.monotonic() < give_up and \
                    time.monotonic() - stalled_at < STALL_S:
                time.sleep(0.05)
                counts = fusion_counts(session)
                if counts["received"] > seen:
                    seen, stalled_at = counts["received"], time.monotonic()
            t_all = time.perf_counter() - t0
            time.sleep(0.5)  # let the last error reports arrive (they are not the proof)
            counts = fusion_counts(session)
        mb = sent * size / 1e6
        print(f"\nload: {sent} clouds of {N_POINTS} points ({size / 1e6:.2f} MB each, "
              f"{mb:.0f} MB) published in {t_pub:.1f} s; fusion received "
              f"{counts['received']} ({json.dumps(counts)}) in {t_all:.1f} s: "
              f"{sent / t_all:.1f} clouds/s, {mb / t_all:.0f} MB/s end to end; "
              f"{reports[0]} ErrorReports seen by the test")
        assert fusion.popen.poll() is None and router.popen.poll() is None
    assert sent == N_CLOUDS
    assert counts == {"received": N_CLOUDS, "handled": 0, "rejected": 0, "failed": N_CLOUDS}
