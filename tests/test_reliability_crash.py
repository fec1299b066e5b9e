"""Crash safety (issue 6, item 2): ``kill -9`` fusion, grasp or planner mid-run, restart it
with the same arguments, and the run ends with the grasp of an undisturbed run, every view
captured exactly once.

Real processes on a free loopback port (router, scanner, fusion, grasp, planner), all with
``--run-log`` in one temporary directory (one host: each service writes its own stream). The
run: the block from azimuth 90 with the report's criterion at quality threshold 0.98, which
takes 4 views; the planner pauses 1.5 s between steps (``--step-delay``) so the kill lands
between the first and the second step; the victim stays dead 2.5 s, so the second step's scan
or cloud is published while it is down and lost; the planner re-sends the unanswered step after
1 s (``--retry-interval``, same request id) and the scanner replays the scan it took.
"""

from __future__ import annotations

import queue
import signal
import time

import numpy as np
import pytest
from helpers_zenoh import (
    client_config,
    free_port,
    loopback,
    pid_running,
    start_router,
    start_service,
    wait_until,
)

from common.keys import KeySpace
from common.messages import RunRequest, RunResult, ViewDecision
from common.runlog import log_path, read_records

pytestmark = pytest.mark.integration

K = KeySpace()
SEED = 3
VICTIMS = ("fusion", "grasp", "planner")
TOL = 1e-9
DEAD_S = 2.5  # the cores agree to ~1e-15 across processes, not bit for bit


def service_args(run_log) -> dict:
    common = ["--run-log", str(run_log), "--log-level", "WARNING"]
    return {"scanner": ["--object", "block", "--seed", str(SEED), *common],
            "fusion": common, "grasp": common,
            "planner": ["--step-delay", "1.5", "--retry-interval", "1.0", "--stage-timeout",
                        "30", *common]}


def alive(session) -> set:
    from common.transport import list_alive
    return {a.service for a in list_alive(session, 0.5, keys=K)}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    from common.transport import open_session

    run_log = tmp_path_factory.mktemp("runlog")
    ep = loopback(free_port())
    args = service_args(run_log)
    with start_router(ep) as router, open_session(client_config(ep), wait_connected_s=10) as s:
        procs = {name: start_service(name, ep, *a) for name, a in args.items()}
        try:
            wait_until(lambda: set(procs) <= alive(s), 60, 0.2, "the four services")
            yield {"session": s, "endpoint": ep, "procs": procs, "args": args,
                   "run_log": run_log, "router": router}
        finally:
            for p in procs.values():
                p.__exit__(None, None, None)


def run(cell, run_id: str, victim: str | None = None, **fields) -> tuple[RunResult, float]:
    """One run; with a victim, ``kill -9`` it after the first decision and restart it.
    ``fields``: RunRequest fields other than the default run's (azimuth 90, Q >= 0.98)."""
    from common.transport import request, subscribe

    s = cell["session"]
    results, decisions = queue.Queue(), queue.Queue()
    req = RunRequest(run_id, **{"initial_azimuth_deg": 90.0, "seed": SEED, "criterion": "report",
                                "quality_threshold": 0.98, **fields})
    t0 = time.monotonic()
    with subscribe(s, K.result(run_id), results.put, RunResult), \
            subscribe(s, K.decision(run_id), decisions.put, ViewDecision):
        time.sleep(0.3)  # the subscriptions reach the router
        request(s, K.run_request(), req, RunRequest, timeout_s=10)
        if victim is not None:
            decisions.get(timeout=30)  # the first step is done
            old = cell["procs"][victim]
            old.popen.send_signal(signal.SIGKILL)
            old.popen.wait(5)
            # stay dead past the next step's scan (1.5 s), so its messages are lost
            time.sleep(DEAD_S)
            cell["procs"][victim] = start_service(victim, cell["endpoint"],
                                                  *cell["args"][victim])
            old.__exit__(None, None, None)
        result = results.get(timeout=60)
    return result, time.monotonic() - t0


def captures(run_log, run_id: str) -> tuple[dict, int]:
    """``view_id -> number of captures`` and the number of replays, from scanner.log."""
    counts: dict = {}
    replays = 0
    for rec in read_records(log_path(run_log, run_id, "scanner")):
        if rec.kind == "scan":
            counts[rec.data["view_id"]] = counts.get(rec.data["view_id"], 0) + 1
        elif rec.kind == "replay":
            replays += 1
    return counts, replays


@pytest.fixture(scope="module")
def reference(cell):
    result, wall = run(cell, "undisturbed")
    print(f"\nundisturbed run: {len(result.views)} views in {wall:.1f} s")
    return result


def test_the_undisturbed_run_takes_several_views(reference, cell):
    assert reference.success, reference.reason
    assert [v["id"] for v in reference.views] == [5, 13, 6, 14]
    counts, replays = captures(cell["run_log"], "undisturbed")
    assert counts == {5: 1, 13: 1, 6: 1, 14: 1} and replays == 0


@pytest.mark.parametrize("victim", VICTIMS)
def test_a_killed_service_restarts_and_the_run_ends_with_the_same_grasp(cell, reference,
                                                                        victim):
    run_id = f"crash-{victim}"
    result, wall = run(cell, run_id, victim)
    counts, replays = captures(cell["run_log"], run_id)
    print(f"\nkill -9 {victim} after step 1: restarted, run ended in {wall:.1f} s, "
          f"{len(result.views)} views, captures per view {counts}, {replays} replayed "
          f"requests")
    assert result.success, result.reason
    assert [v["id"] for v in result.views] == [v["id"] for v in reference.views]
    np.testing.assert_allclose(result.grasp.p1, reference.grasp.p1, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.grasp.p2, reference.grasp.p2, rtol=0, atol=TOL)
    assert abs(result.grasp.quality - reference.grasp.quality) <= TOL
    np.testing.assert_allclose(result.quality_after, reference.quality_after, rtol=0, atol=TOL)
    # no scan lost (every view of the result was captured) and none taken twice
    assert counts == {v["id"]: 1 for v in result.views}
    if victim != "planner":
        # the step after the kill was recovered by re-sending its request, not re-scanning
        assert replays >= 1
    else:
        # the new planner resumed the logged run (nobody asked it to start one). It logs the
        # result just after publishing it (services/planner/main.py), so the record may land
        # a moment after the client has the result: wait for it, briefly
        path = log_path(cell["run_log"], run_id, "planner")
        deadline = time.monotonic() + 5.0
        kinds = [r.kind for r in read_records(path)]
        while kinds[-1:] != ["result"] and time.monotonic() < deadline:
            time.sleep(0.05)
            kinds = [r.kind for r in read_records(path)]
        assert (kinds.count("request"), kinds.count("observation"), kinds[-1]) == \
            (1, 4, "result")
    assert all(pid_running(p.pid) for p in cell["procs"].values())


def test_a_killed_planner_resumes_a_model_strategy_run_from_its_logged_clouds(cell):
    """issue 11: an ``antipodal`` run plans on fusion's clouds; the planner logs each one, so a
    planner killed mid-run rebuilds the strategy's occupancy grid from its own log (fusion
    holds only the latest model) and ends with the undisturbed run's views and grasp; and
    ``nbv replay`` recomputes the resumed run from the logs."""
    from services.runtime.replay import replay

    # From azimuth 90 at Q >= 0.97 antipodal needs 3 views (the strict registration and
    # front share of session 10; from 135 at 0.95 it now needs 2).
    fields = {"strategy": "antipodal", "initial_azimuth_deg": 90.0, "criterion": "report",
              "quality_threshold": 0.97}
    ref, _ = run(cell, "antipodal-undisturbed", **fields)
    result, wall = run(cell, "crash-antipodal", "planner", **fields)
    print(f"\nkill -9 planner during an antipodal run: {len(result.views)} views "
          f"{[v['id'] for v in result.views]}, ended in {wall:.1f} s")
    assert ref.success and result.success, (ref.reason, result.reason)
    assert [v["id"] for v in result.views] == [v["id"] for v in ref.views]
    assert len(ref.views) >= 3  # the kill after the first decision is mid-run
    np.testing.assert_allclose(result.grasp.p1, ref.grasp.p1, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.grasp.p2, ref.grasp.p2, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.quality_after, ref.quality_after, rtol=0, atol=TOL)
    path = log_path(cell["run_log"], "crash-antipodal", "planner")
    # the planner logs the result just after publishing it
    wait_until(lambda: read_records(path)[-1].kind == "result", 10, what="the logged result")
    recs = read_records(path)
    obs = [r for r in recs if r.kind == "observation"]
    assert [r.kind for r in recs].count("request") == 1
    assert len(obs) == len(result.views) and all("cloud" in r.msgs for r in obs)
    counts, _ = captures(cell["run_log"], "crash-antipodal")
    assert counts == {v["id"]: 1 for v in result.views}
    replayed = replay(cell["run_log"] / "crash-antipodal", rrd=False)
    assert replayed.ok, replayed.mismatches
    assert replayed.views == [v["id"] for v in result.views]
    # replay scores with the gripper the grasp service logged, not with whatever it is given
    from common.params import GraspParams, PerceptionParams

    other = PerceptionParams(grasps=GraspParams(mu=0.2))
    assert replay(cell["run_log"] / "crash-antipodal", rrd=False, perception=other).ok
    assert not replay(cell["run_log"] / "crash-antipodal", rrd=False, perception=other,
                      gripper_from_log=False).ok


def test_a_restarted_fusion_resumes_the_model_from_its_log(cell):
    """The fusion log holds every scan of the crash run once, in the order they were taken."""
    recs = read_records(log_path(cell["run_log"], "crash-fusion", "fusion"))
    views = [r.data["view_id"] for r in recs if r.kind == "scan"]
    assert views == [5, 13, 6, 14]
    assert [r.kind for r in recs][-1] == "end"
