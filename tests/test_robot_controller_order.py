"""examples/robot_controller.py: a run's last improvement, which travels on its own key and
thread, is shown before the run's final grasp, and one arriving after it is dropped (seen in
a fresh-clone CI run: "improved" printed after "FINAL" for the same grasp)."""

from __future__ import annotations

import importlib.util
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _controller():
    spec = importlib.util.spec_from_file_location("robot_controller",
                                                  ROOT / "examples" / "robot_controller.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_final_waits_for_its_improvement_and_later_ones_are_dropped():
    runs = _controller()._Runs()
    events = []

    def late_improvement():
        time.sleep(0.2)  # the result came first; its improvement is still on its way
        events.append(("improved", runs.improved("r1", 0.821)))

    t = threading.Thread(target=late_improvement)
    t.start()
    t0 = time.monotonic()
    runs.finish("r1", 0.821)
    events.append(("final", None))
    t.join()
    assert events == [("improved", True), ("final", None)]
    assert 0.15 < time.monotonic() - t0 < 1.0
    assert runs.improved("r1", 0.9) is False  # after the final: stale, not shown
    assert runs.improved("r2", 0.5) is True   # another run is unaffected


def test_a_run_without_a_grasp_or_its_improvement_does_not_wait_long():
    runs = _controller()._Runs()
    t0 = time.monotonic()
    runs.finish("r1", None)  # no grasp: nothing to wait for
    assert time.monotonic() - t0 < 0.05
    runs.finish("r2", 0.7, grace_s=0.2)  # the improvement never comes: give up after grace
    assert 0.15 < time.monotonic() - t0 < 1.0
