"""`nbv up` with the router, the four services and the recorder as real processes on a free
loopback port (multicast off): a grasp search on the block, its .rrd, the robot controller,
bad input, equality with the in-process loop, and SIGTERM stopping everything within 2 s."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers_runs import assert_same_search
from helpers_zenoh import (
    REPO,
    Proc,
    child_env,
    client_config,
    free_port,
    loopback,
    pid_running,
    wait_subscribed,
)

from common.grasp_pose import gripper_pose
from common.keys import KeySpace
from common.messages import ErrorReport, RunRequest, Scan
from common.transport import open_session, publish, subscribe
from services.recorder.main import wait_recording_closed
from services.runtime.stack import request_run, wait_ready

pytestmark = pytest.mark.integration

K = KeySpace()
SEED = 3
PIPELINE = {"router", "scanner", "fusion", "grasp", "planner", "recorder"}


def in_process(initial_az: float, criterion: str | None = None):
    """The same search by `services.planner.loop.run_search`, with the same scanner flags
    (``criterion`` None: the tree's default, as a RunRequest without one)."""
    from common.params import LoopParams, PerceptionParams
    from services.commands.scan import scanner_from_args
    from services.planner.loop import run_search
    from services.planner.planner import make_strategy

    scanner = scanner_from_args(argparse.Namespace(object="block", seed=SEED))
    row = scanner.view_sphere.index_of((initial_az, 45.0))
    loop = LoopParams() if criterion is None else LoopParams(criterion=criterion)
    perception = PerceptionParams(executable_search=loop.criterion == "executable")
    return run_search(scanner, row, make_strategy("seed", loop), loop, perception).result


def search(session, run_id: str, initial_az: float):
    result = request_run(session, K, RunRequest(run_id, initial_azimuth_deg=initial_az,
                                                seed=SEED), timeout_s=60)
    return result, wait_recording_closed(session, K, run_id, 20)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stack")
    ep = loopback(free_port())
    config = tmp / "up.toml"
    runs = tmp / "runs"  # recordings and run logs stay out of the repository
    log = f'"--run-log", "{runs}"'
    config.write_text(f'[router]\nendpoint = "{ep}"\n'
                      f'[services.scanner]\nargs = ["--object", "block", "--seed", "{SEED}", '
                      f'{log}]\n'
                      + "".join(f'[services.{n}]\nargs = [{log}]\n'
                                for n in ("fusion", "planner"))
                      + f'[services.grasp]\nargs = [{log}]\n'
                      + f'[services.recorder]\nargs = ["--out-dir", "{runs}"]\n')
    up = Proc(["up", "--config", str(config), "--json", "--log-level", "WARNING"],
              stdout=subprocess.PIPE)
    controller = None
    with up:
        line = up.popen.stdout.readline()
        assert line, f"nbv up printed nothing: {up.stderr_text()}"
        pids = {c["name"]: c["pid"] for c in json.loads(line)["children"]}
        assert set(pids) == PIPELINE
        with open_session(client_config(ep), wait_connected_s=10) as session:
            wait_ready(session, K, 60)
            watcher = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "watch", "--connect", ep, "--json",
                 "--run", "stack-az0", "--timeout", "60", "--once"], cwd=REPO, env=child_env(),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            controller = None
            try:  # whatever fails below, the two subscribers must not outlive the test
                assert "waiting for grasps" in watcher.stderr.readline()
                # Subscriptions reach the router asynchronously: wait until the router knows
                # each subscriber before the search starts (only the watcher matches its run
                # so far; only the controller, which listens to every run, matches "probe").
                wait_subscribed(session, [K.best_grasp("stack-az0"), K.result("stack-az0")])
                controller = subprocess.Popen(
                    [sys.executable, str(REPO / "examples" / "robot_controller.py"),
                     "--connect", ep, "--once"], cwd=REPO, env=child_env(), stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, text=True)
                assert "waiting for grasps" in controller.stderr.readline()
                wait_subscribed(session, [K.best_grasp("probe"), K.result("probe")])
                result, rrd = search(session, "stack-az0", 0.0)
                yield {"up": up, "pids": pids, "session": session, "result": result,
                       "rrd": rrd, "controller": controller, "watcher": watcher,
                       "endpoint": ep, "runs": runs}
            finally:
                for p in (controller, watcher):
                    if p is None:
                        continue
                    if p.poll() is None:
                        p.kill()
                    p.wait()


def test_the_search_finds_a_grasp_on_the_block(stack):
    r = stack["result"]
    assert r.success, r.reason
    assert r.object == "block" and r.views[0]["id"] == 1  # az 0, el 45
    # the default criterion: an executable grasp, judged by q_gravity, with its gripper pose
    assert "q_gravity" in r.reason and r.grasp.q_gravity >= 0.35
    assert r.quality_after[-1] == r.grasp.q_gravity and r.grasp.T_world_gripper is not None
    assert 0.0 < r.grasp.width < 0.14


def test_the_recording_holds_scans_cloud_patches_grasps_and_votes(stack):
    from rerun.chunk import RrdReader

    r = stack["result"]
    paths: dict = {}
    for chunk in RrdReader(stack["rrd"]).stream():
        paths.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    expected = {f"/world/scans/view_{k}" for k in range(len(r.views))} | {
        "/world/fused", "/world/patches", "/world/grasps/candidates", "/world/grasps/best",
        "/world/view_sphere", "/world/sensor", "/registration/counts/correspondences",
        "/timing/registration_ms", "/timing/fusion_ms", "/timing/grasp_ms",
        "/grasp/quality/Q_best", "/grasp/quality/q_gravity_best_executable",
        "/grasp/counts/force_closure", "/world/grasps/gripper/frame",
        "/world/grasps/gripper/approach", "/world/truth", "/result/quality_after", "/log"}
    assert not expected - set(paths), sorted(expected - set(paths))
    assert f"/world/scans/view_{len(r.views)}" not in paths
    texts = [t[0] for b in paths["/log"] for t in b.column("TextLog:text").to_pylist()]
    # one line per registration, one per view decision (all but the last view), one result
    assert sum(t.startswith("view ") and ": registration " in t for t in texts) == len(r.views)
    assert sum(t.startswith("step ") for t in texts) == len(r.views) - 1
    assert any(f"found a grasp after {len(r.views)} views" in t for t in texts)
    votes = [v for b in paths["/world/view_sphere"]
             for v in b.column("Points3D:positions").to_pylist()]
    assert len(votes) == len(r.views) - 1 and all(len(v) == 17 for v in votes)


def test_the_robot_controller_receives_the_final_grasp(stack):
    controller, r = stack["controller"], stack["result"]
    out, err = controller.communicate(timeout=10)
    assert controller.returncode == 0, err
    lines = out.strip().splitlines()
    assert any(line.startswith("improved grasp") for line in lines[:-1])
    x, y, z = (1e3 * c for c in gripper_pose(r.grasp)["position"])
    assert lines[-1].startswith(f"FINAL grasp, quality {r.grasp.quality:.3f}: position "
                                f"({x:.1f}, {y:.1f}, {z:.1f}) mm")


def test_nbv_watch_prints_improved_grasps_then_the_final_one(stack):
    watcher, r = stack["watcher"], stack["result"]
    out, err = watcher.communicate(timeout=10)
    assert watcher.returncode == 0, err
    docs = [json.loads(line) for line in out.splitlines()]
    assert [d["kind"] for d in docs[:-1]] == ["improved"] * (len(docs) - 1) and len(docs) >= 2
    final = docs[-1]
    assert (final["kind"], final["run_id"], final["success"], final["views"]) == \
        ("final", "stack-az0", True, len(r.views))
    assert final["grasp"]["quality"] == r.grasp.quality
    assert final["grasp"]["position"] == gripper_pose(r.grasp)["position"]
    improved = [d["grasp"]["quality"] for d in docs[:-1]]
    assert improved == sorted(set(improved))  # each one better than the one before


def test_bad_input_is_reported_and_the_services_carry_on(stack):
    session = stack["session"]
    reports = []
    tiny = Scan("tiny", "block", 1, 0.0, 45.0, np.zeros((2, 3)), np.eye(4),
                np.array([0.0, 0.0, 1.0]))
    with subscribe(session, K.error(), reports.append, ErrorReport):
        time.sleep(0.3)  # let the subscription reach the router
        session.put(K.scan("junk", 1), b"\x00not msgpack")
        publish(session, K.scan("tiny", 1), tiny)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len({(e.service, e.key) for e in reports}) < 3:
            time.sleep(0.05)
    got = {(e.service, e.key): e.error for e in reports}
    assert "rejected a sample" in got[("fusion", K.scan("junk", 1))]
    assert "rejected a sample" in got[("recorder", K.scan("junk", 1))]
    assert "ValueError: fuse_scan: the first scan starts the model" in \
        got[("fusion", K.scan("tiny", 1))]
    assert all(pid_running(p) for p in stack["pids"].values())


@pytest.mark.parametrize("initial_az", [0.0, 90.0])
def test_the_distributed_search_equals_the_in_process_loop(stack, initial_az):
    if initial_az == 0.0:
        result = stack["result"]
    else:
        result, _ = search(stack["session"], f"stack-az{initial_az:g}", initial_az)
    ref = in_process(initial_az)
    assert result.success
    assert_same_search(result, ref)


#: A strategy's scores of the chosen view and of all views: the model strategies' come from
#: an occupancy grid of the fused points, which open3d's threaded ICP sums make differ run to
#: run in the last digits, on one commit in one process too (measured: up to 2.3e-8 relative
#: on the stone after 6 views, `nbv evaluate --strategy antipodal` twice).
SCORES = ("votes_chosen", "votes_total")


def close_json(got, want, where: str = "doc", tol: float = 1e-9) -> None:
    """``got == want`` as JSON documents, floats to ``tol`` (relative, or absolute near 0),
    the strategy's :data:`SCORES` to 1e-6: the cores agree across processes to ~1e-15, not
    bit for bit (open3d's threaded sums)."""
    if where.rsplit(".", 1)[-1] in SCORES:
        tol = max(tol, 1e-6)
    if isinstance(want, float) or isinstance(got, float):
        assert isinstance(got, (int, float)) and isinstance(want, (int, float)), (where, got, want)
        assert got == pytest.approx(want, rel=tol, abs=tol), (where, got, want)
    elif isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), (where, got, want)
        for k in want:
            close_json(got[k], want[k], f"{where}.{k}", tol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), (where, got, want)
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            close_json(g, w, f"{where}[{i}]", tol)
    else:
        assert got == want, (where, got, want)


def evaluate_record(strategy: str, initial_az: float, criterion: str,
                    threshold: float | None = None) -> dict:
    """The run of `nbv evaluate --object block --seed SEED --strategy S --initial AZ
    --criterion C --threshold Q` (its JSON document's only run), with the grasp service's
    flags (`--executable`)."""
    from common.params import LoopParams, PerceptionParams
    from services.commands.evaluate import evaluate
    from services.commands.scan import scanner_from_args

    scanner = scanner_from_args(argparse.Namespace(object="block", seed=SEED))
    loop = LoopParams(criterion=criterion, quality_threshold=threshold)
    doc = evaluate(scanner, strategy, f"{initial_az:g}", loop,
                   PerceptionParams(executable_search=True), seed=SEED)
    assert len(doc["runs"]) == 1
    return json.loads(json.dumps(doc["runs"][0]))


def result_record(result) -> dict:
    """The same `nbv evaluate` run record, built from what the distributed planner published
    (its patch counts are the views' own)."""
    from types import SimpleNamespace

    from services.commands.evaluate import run_record

    trace = SimpleNamespace(result=result, decision_ms=[],
                            patch_counts=[v.get("patches") for v in result.views])
    return json.loads(json.dumps(run_record(trace)))


@pytest.mark.parametrize("strategy", ["seed", "ig", "antipodal"])
def test_every_strategy_over_the_services_equals_nbv_evaluate(stack, strategy):
    # issue 11: RunRequest.strategy runs the model strategies too (they plan on fusion's
    # cloud, paired with the grasps of the same views); same views, grasp and JSON as the
    # in-process `nbv evaluate` for the same object and seed. The criterion is explicit: the
    # comparison must not depend on the default. From azimuth 135 at Q >= 0.96 every strategy
    # needs three views or more (seed 4, ig 6, antipodal 6 under session 12's defaults; from
    # azimuth 90 at Q >= 0.97, the scenario before, `ig` finds none within 12 views with
    # registration's pose prior).
    result = request_run(stack["session"], K, RunRequest(
        f"stack-{strategy}", strategy=strategy, initial_azimuth_deg=135.0, seed=SEED,
        criterion="report", quality_threshold=0.96), timeout_s=120)
    assert result.success, result.reason
    want = evaluate_record(strategy, 135.0, "report", 0.96)
    got = result_record(result)
    print(f"\n{strategy}: views {[v['id'] for v in result.views]}, Q "
          f"{result.grasp.quality:.6f}; nbv evaluate views {[v['id'] for v in want['views']]}")
    close_json(got, want)
    # The planner's run log: the model strategies' decisions are theirs (not the vote's), and
    # each accepted step logged the cloud it planned on, so a restarted planner can resume.
    from common.runlog import log_path, read_records

    obs = [r for r in read_records(log_path(stack["runs"], f"stack-{strategy}", "planner"))
           if r.kind == "observation"]
    assert len(obs) == len(result.views) >= 3
    reasons = [r.msgs["decision"].reason for r in obs if "decision" in r.msgs]
    mine = {"seed": lambda t: "cm^3" not in t, "ig": lambda t: t.startswith("information gain"),
            "antipodal": lambda t: "pairs, P one view" in t}[strategy]
    assert reasons and all(map(mine, reasons)), reasons
    for r in obs:
        cloud = r.msgs.get("cloud")
        if strategy == "seed" or not r.msgs["report"].accepted:
            assert cloud is None
        else:
            assert len(cloud.views) == r.msgs["grasps"].n_views
            assert cloud.points.shape[0] == r.msgs["grasps"].n_points


def test_antipodal_under_the_executable_criterion_over_the_services_equals_nbv_evaluate(stack):
    # issue 11: antipodal's parameters follow the run's criterion (its gain weight under the
    # executable one); the planner service builds the strategy from RunRequest's criterion
    # as `nbv evaluate` does from its flags, so both take the same views to the same grasp.
    # From azimuth 315 at q_gravity >= 0.95 the run needs 3 views (session 10's defaults;
    # from 135 at 1.0, the condition before, it now ends without a grasp at 0.9998).
    result = request_run(stack["session"], K, RunRequest(
        "stack-antipodal-exec", strategy="antipodal", initial_azimuth_deg=315.0, seed=SEED,
        criterion="executable", quality_threshold=0.95), timeout_s=180)
    assert result.success, result.reason
    assert "q_gravity" in result.reason and len(result.views) >= 3
    want = evaluate_record("antipodal", 315.0, "executable", 0.95)
    print(f"\nantipodal, executable: views {[v['id'] for v in result.views]}; nbv evaluate "
          f"views {[v['id'] for v in want['views']]}")
    close_json(result_record(result), want)


def test_a_demo_asking_for_another_object_is_refused_naming_both(stack):
    # issue 15, point 1: the running scanner holds the block; asking for the stone is an
    # error before any run starts, not a search on the block
    p = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--connect",
                        stack["endpoint"], "--object", "stone", "--timeout", "30"], cwd=REPO,
                       env=child_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "to hold 'stone', it holds 'block'" in p.stderr


def test_the_demo_names_the_object_it_ran_on():
    from services.runtime.demo import same_object

    assert same_object("block", "block") and not same_object("stone", "block")
    assert same_object("/data/ycb/YcbFoamBrick/textured_simple_reoriented.obj", "YcbFoamBrick")
    assert same_object("meshes/mug.ply", "mug") and not same_object("meshes/mug.ply", "bowl")


def test_an_executable_run_over_the_services_equals_the_in_process_one(stack):
    # issue 10: the distributed grasp stage runs the same executable search; the run is
    # judged on the executable grasps (q_gravity), and the grasp carries its gripper pose
    result = request_run(stack["session"], K, RunRequest("stack-exec", initial_azimuth_deg=90.0,
                                                         seed=SEED, criterion="executable"),
                         timeout_s=60)
    ref = in_process(90.0, "executable")
    assert result.success and ref.success, (result.reason, ref.reason)
    assert [v["id"] for v in result.views] == [v["id"] for v in ref.views]
    assert "q_gravity" in result.reason and result.grasp.q_gravity >= 0.35
    assert result.grasp.q_gravity == pytest.approx(ref.grasp.q_gravity, abs=1e-9)
    np.testing.assert_allclose(result.grasp.T_world_gripper, ref.grasp.T_world_gripper,
                               atol=1e-9)
    assert result.grasp.approach is not None and result.grasp.pad_offset_m is not None


def test_a_report_run_over_the_same_services_equals_the_in_process_one(stack):
    # the same grasp service serves runs of the report's criterion (Q) too
    result = request_run(stack["session"], K, RunRequest("stack-report", initial_azimuth_deg=90.0,
                                                         seed=SEED, criterion="report"),
                         timeout_s=60)
    ref = in_process(90.0, "report")
    assert result.success and "quality" in result.reason and result.grasp.quality >= 0.75
    assert_same_search(result, ref)


def test_sigterm_stops_every_process_within_2_s_without_orphans(stack):
    up, pids = stack["up"], stack["pids"]
    assert all(pid_running(p) for p in pids.values())
    t0 = time.monotonic()
    up.popen.send_signal(signal.SIGTERM)
    rc = up.popen.wait(10)
    elapsed = time.monotonic() - t0
    assert rc == 0, up.stderr_text()
    assert elapsed < 2.0, f"nbv up took {elapsed:.2f} s to stop"
    assert not [n for n, p in pids.items() if pid_running(p)], "orphans left"
    assert "still running" not in up.stderr_text(), up.stderr_text()  # exited on their own

