"""The gripper pose of a grasp: what the robot receives (metres, world frame).

Origin at the midpoint of the two contacts; ``closing`` = unit ``p2 - p1`` (the fingers close
along it); ``approach`` = the unit vector perpendicular to ``closing`` closest to straight
down (-z), i.e. the direction the gripper moves in to reach the grasp (world -x when
``closing`` is vertical). ``T_world_gripper`` has x = closing, z = approach, y = z cross x.

A grasp from the executable search carries its own ``T_world_gripper`` (the approach it was
checked collision-free along, not necessarily the one closest to straight down), its
``opening_m`` and ``pad_offset_m`` (where the pads' centres sit along the approach from the
contacts): the pose is then that one, exactly, and the dict adds those two fields.
Used by ``nbv demo``, ``nbv watch``, the ROS 2 bridge and ``examples/robot_controller.py``.
"""

from __future__ import annotations

import threading
import time

__all__ = ["gripper_pose", "format_pose", "grasp_json", "RunGrasps"]

#: Below this contact distance (metres) a grasp has no closing direction.
_MIN_WIDTH_M = 1e-9


def gripper_pose(grasp) -> dict:
    """The gripper pose of a :class:`common.messages.Grasp` (metres, world frame).

    Returns
    -------
    dict
        ``position`` (3,), ``closing`` (3,), ``approach`` (3,) unit vectors, ``width`` (m),
        ``T_world_gripper`` (4, 4) as nested lists.

    Raises
    ------
    ValueError
        Coincident contacts (no closing direction).
    """
    import numpy as np

    p1 = np.asarray(grasp.p1, dtype=np.float64)
    p2 = np.asarray(grasp.p2, dtype=np.float64)
    axis = p2 - p1
    width = float(np.linalg.norm(axis))
    if width < _MIN_WIDTH_M:
        raise ValueError(f"grasp: expected two distinct contacts, got p1 = p2 = {p1.tolist()}")
    closing = axis / width
    checked = getattr(grasp, "T_world_gripper", None)
    if checked is not None:  # the executable search's pose: send what was checked, exactly
        T = np.asarray(checked, dtype=np.float64)
    else:
        approach = None
        for preferred in ([0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]):  # down, else sideways along -x
            a = np.asarray(preferred) - (np.dot(preferred, closing)) * closing
            if np.linalg.norm(a) > 1e-6:
                approach = a / np.linalg.norm(a)
                break
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = (closing, np.cross(approach, closing), approach,
                                                  0.5 * (p1 + p2))
    out = {"position": T[:3, 3].tolist(), "closing": T[:3, 0].tolist(),
           "approach": T[:3, 2].tolist(), "width": width, "T_world_gripper": T.tolist()}
    for key in ("opening_m", "pad_offset_m"):
        if getattr(grasp, key, None) is not None:
            out[key] = float(getattr(grasp, key))
    return out


def format_pose(grasp) -> str:
    """Three lines: quality and width, position (mm), approach and closing directions."""
    pose = gripper_pose(grasp)

    def vec(v, scale=1.0, fmt="{:+.3f}"):
        return "(" + ", ".join(fmt.format(scale * x) for x in v) + ")"

    return (f"quality {grasp.quality:.3f} (Qf {grasp.q_friction:.3f}, Qd {grasp.q_distance:.3f},"
            f" mu_min {grasp.mu_min:.3f}), width {1e3 * pose['width']:.1f} mm\n"
            f"  position {vec(pose['position'], 1e3, '{:+.1f}')} mm\n"
            f"  approach {vec(pose['approach'])}  closing {vec(pose['closing'])}")


def grasp_json(grasp) -> dict | None:
    return None if grasp is None else {**grasp.as_dict(), **gripper_pose(grasp)}


class RunGrasps:
    """The robot side's order of a run's grasps: per run, the best quality shown so far, and
    whether its final result was handled (``nbv watch``, examples/robot_controller.py).

    The planner publishes each improvement on ``<prefix>/planner/<run>/best`` just before the
    run's result on ``.../result``; a client's two subscriptions deliver on their own
    threads, so the last improvement can arrive after the result. :meth:`finish` waits a
    moment for it, and an improvement arriving after its run's final result is stale:
    :meth:`improved` returns False and the caller drops it (an arm must not move off the
    grasp it took). A listener that runs for days keeps only the last ``keep_done`` ended
    runs (a stale improvement comes milliseconds after its run's result, not runs later)."""

    def __init__(self, keep_done: int = 4096):
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.best: dict[str, float] = {}  # runs in progress
        self.done: dict[str, None] = {}  # ended runs, oldest first
        self.keep_done = int(keep_done)

    def improved(self, run_id: str, quality: float, show=None) -> bool:
        """An improvement of run ``run_id`` arrived: call ``show()`` (if given) and record it,
        unless the run has already ended; then return False (stale: drop it). ``show`` runs
        before the improvement counts, so a :meth:`finish` waiting for it returns only once
        it has been shown."""
        with self.lock:
            if run_id in self.done:
                return False
            if show is not None:
                show()
            self.best[run_id] = max(self.best.get(run_id, -1.0), quality)
            self.changed.notify_all()
            return True

    def finish(self, run_id: str, quality: float | None, grace_s: float = 1.0) -> None:
        """Wait up to ``grace_s`` for the improvement that carries ``quality``, then mark
        the run ended."""
        deadline = time.monotonic() + grace_s
        with self.lock:
            while (quality is not None and self.best.get(run_id, -1.0) < quality
                   and time.monotonic() < deadline):
                self.changed.wait(max(0.0, deadline - time.monotonic()))
            self.best.pop(run_id, None)
            self.done[run_id] = None
            while len(self.done) > self.keep_done:
                del self.done[next(iter(self.done))]
