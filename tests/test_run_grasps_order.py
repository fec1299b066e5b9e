"""common.grasp_pose.RunGrasps (examples/robot_controller.py, nbv watch): a run's last
improvement, which travels on its own key and thread, is shown before the run's final grasp,
and one arriving after it is dropped (seen in a fresh-clone CI run: the controller printed
"improved" after "FINAL" for the same grasp)."""

from __future__ import annotations

import threading
import time

from common.grasp_pose import RunGrasps


def test_the_final_waits_for_its_improvement_and_later_ones_are_dropped():
    runs = RunGrasps()
    events = []

    def late_improvement():
        time.sleep(0.2)  # the result came first; its improvement is still on its way
        runs.improved("r1", 0.821, lambda: (time.sleep(0.05), events.append("improved")))

    t = threading.Thread(target=late_improvement)
    t.start()
    t0 = time.monotonic()
    runs.finish("r1", 0.821)
    events.append("final")
    t.join()
    assert events == ["improved", "final"]  # shown (even slowly) before the final
    assert 0.15 < time.monotonic() - t0 < 1.0
    assert runs.improved("r1", 0.9, lambda: events.append("stale")) is False
    assert events == ["improved", "final"]   # after the final: stale, not shown
    assert runs.improved("r2", 0.5) is True  # another run is unaffected


def test_a_run_without_a_grasp_or_its_improvement_does_not_wait_long():
    runs = RunGrasps()
    t0 = time.monotonic()
    runs.finish("r1", None)  # no grasp: nothing to wait for
    assert time.monotonic() - t0 < 0.05
    runs.finish("r2", 0.7, grace_s=0.2)  # the improvement never comes: give up after grace
    assert 0.15 < time.monotonic() - t0 < 1.0


def test_a_long_listener_keeps_only_the_recent_ended_runs():
    runs = RunGrasps(keep_done=2)
    for r in ("r1", "r2", "r3"):
        runs.improved(r, 0.5)
        runs.finish(r, 0.5)
    assert list(runs.done) == ["r2", "r3"] and runs.best == {}
    assert runs.improved("r3", 0.9) is False  # recent: still recognised as stale
