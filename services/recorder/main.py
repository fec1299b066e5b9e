"""``nbv serve recorder``: everything on the bus into one Rerun recording per run.

* subscribes ``<prefix>/**`` and logs each message with :mod:`common.rerun_log` into
  ``<out-dir>/<run_id>/recording.rrd`` (recording id = run id, application ``nbv``): scans in
  the world frame coloured by view (moved to their registered pose once fusion accepts them),
  the fused cloud, patches, candidate and best grasps, votes on the view sphere, the chosen
  view, registration figures, stage timings, and a text log of every decision and error;
  the gripper at the best executable grasp with its ``T_world_gripper`` and approach arrow;
* timelines ``view`` (step) and ``view_cell`` (the scan's cell id, as the CLI prints it);
* recording properties from what the messages say (no query of its own): ``run`` (object,
  run id), ``parameters`` (the scans' spacing and pose noise, the grasp sets' friction and
  span, the gripper drawn, the run's measure; a ``RunRequest``'s fields when one is handed in,
  as ``nbv replay`` does; on the bus it is a query the recorder never sees), ``result``;
* the true mesh of a built-in object (``block``, ``stone``) at ``world/truth``, hidden by
  default, once the first scan's points at its true sensor pose lie on it (a scanner started
  with another ``--scale`` fails that check and draws none); a mesh file's path never travels
  on the bus, so its truth is not drawn;
* closes (flushes) a run's recording when its ``RunResult`` arrives;
* queryable ``<prefix>/recorder/recordings``: JSON ``{out_dir, runs: {run_id: {path, closed,
  messages, scans}}}``, so a client (``nbv demo``) knows when the ``.rrd`` is complete.

Stage timings are wall-clock differences between message stamps (one host, one clock):
``timing/fusion_ms`` scan captured -> fused cloud published, ``timing/grasp_ms`` cloud ->
grasps published, ``timing/view_ms`` scan captured -> decision published;
``timing/registration_ms`` is fusion's own measurement.

``--spawn`` streams to a native viewer, ``--connect-url`` to a running one, ``--serve-web``
starts ``rerun --serve-web`` on loopback and streams every run to it.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path

from common import messages as m
from common.service import ServiceContext, service_main

__all__ = ["main", "setup", "RecorderState", "fetch_recordings", "wait_recording_closed"]

log = logging.getLogger("nbv.recorder")

#: Recordings kept open at once; the oldest is closed beyond this (a run whose result is lost).
MAX_OPEN = 8
#: Closed runs listed by the status queryable.
MAX_LISTED = 100
#: Seconds :func:`wait_recording_closed` waits for a recorder that stopped answering.
RECONNECT_S = 5.0


@dataclass
class RunRecording:
    """One run's recording and what is needed to place later messages."""

    run_id: str
    path: Path
    rec: object
    scans: dict = field(default_factory=dict)  # view_id -> (view index, Scan)
    registered: set = field(default_factory=set)  # view ids whose registration is logged
    messages: int = 0
    closed: bool = False
    scan_stamp: float | None = None
    cloud_stamp: float | None = None
    grasps_stamp: float | None = None
    cells: list = field(default_factory=list)  # view index -> the scan's cell id (view_id)
    truth_checked: bool = False

    def cell(self, k: int | None) -> int | None:
        """The cell id of the run's ``k``-th scan (``None``: unknown)."""
        return self.cells[k] if k is not None and 0 <= k < len(self.cells) else None

    def last(self) -> tuple[int, int | None]:
        """``(view index, cell id)`` of the latest scan."""
        k = len(self.scans) - 1
        return k, self.cell(k)


class RecorderState:
    """Routes decoded messages into per-run recordings (no zenoh here: testable alone).

    Parameters
    ----------
    out_dir : path
        Recordings go to ``<out_dir>/<run_id>/recording.rrd``.
    keys : KeySpace
    spawn, connect_url
        Passed to :func:`common.rerun_log.open_recording` for every run.
    truth : MeshObject, optional
        The object's true mesh (``vertices``, ``triangles``, ``name``), for in-process callers
        that hold it (``nbv evaluate --rrd-dir``): drawn at each run's first scan in place of
        the built-in check of :func:`true_mesh_of`.
    """

    def __init__(self, out_dir, keys, spawn: bool = False, connect_url: str | None = None,
                 gripper=None, truth=None):
        from common.params import PerceptionParams

        self.out_dir = Path(out_dir).resolve()
        self.keys, self.spawn, self.connect_url = keys, spawn, connect_url
        #: The gripper drawn at executable grasps (``GripperParams``; the tree's default).
        self.gripper = PerceptionParams().gripper if gripper is None else gripper
        self.runs: OrderedDict[str, RunRecording] = OrderedDict()
        self.truth = truth
        self._lock = threading.Lock()

    # -- bookkeeping ----------------------------------------------------------------------
    def _open(self, run_id: str) -> RunRecording | None:
        from common import rerun_log as rl

        run = self.runs.get(run_id)
        if run is not None:
            return None if run.closed else run
        path = self.path_of(run_id)
        rec = rl.open_recording(path, application_id="nbv", recording_id=run_id,
                                spawn=self.spawn, connect_url=self.connect_url)
        run = RunRecording(run_id, path, rec)
        rl.log_properties(rec, "run", run_id=run_id)
        with self._lock:
            self.runs[run_id] = run
            open_runs = [r for r in self.runs.values() if not r.closed]
        log.info("run %s: recording to %s", run_id, path)
        if len(open_runs) > MAX_OPEN:
            self._close(open_runs[0], "too many open recordings; closing the oldest")
        return run

    def path_of(self, run_id) -> Path:
        """``<out_dir>/<run_id>/recording.rrd``; ``ValueError`` for a run id that is not one
        key chunk (``common.codec.check_run_id``) or a path that would leave ``out_dir``."""
        from common.codec import check_run_id

        check_run_id(run_id, "recorder: run id")
        path = (self.out_dir / run_id / "recording.rrd").resolve()
        if not path.is_relative_to(self.out_dir):
            raise ValueError(f"recorder: expected a recording inside {self.out_dir}, got "
                             f"{path} for run id {run_id!r}")
        return path

    def _close(self, run: RunRecording, note: str | None = None) -> None:
        from common import rerun_log as rl

        if note:
            rl.log_text(run.rec, note, "WARN")
        try:
            rl.close_recording(run.rec)
        except RuntimeError as exc:  # a viewer sink that never connected; the file is written
            log.warning("run %s: %s", run.run_id, exc)
        with self._lock:
            run.closed, run.scans = True, {}
            closed = [k for k, r in self.runs.items() if r.closed]
            for k in closed[:max(0, len(closed) - MAX_LISTED)]:
                del self.runs[k]
        log.info("run %s: recording closed (%d messages)", run.run_id, run.messages)

    def close_all(self) -> None:
        for run in [r for r in self.runs.values() if not r.closed]:
            self._close(run, "recorder stopped before the run ended")

    def status(self) -> dict:
        with self._lock:
            return {"out_dir": str(self.out_dir),
                    "runs": {k: {"path": str(r.path), "closed": r.closed,
                                 "messages": r.messages, "scans": len(r.scans)}
                             for k, r in self.runs.items()}}

    # -- dispatch -------------------------------------------------------------------------
    def run_id_of(self, key: str, msg) -> str | None:
        if isinstance(msg, m.ErrorReport):
            return self.keys.run_of(msg.key)
        run_id = getattr(msg, "run_id", None)
        return run_id if isinstance(run_id, str) else self.keys.run_of(key)

    def handle(self, key: str, msg) -> None:
        """Log one message that arrived on ``key``."""
        from common import rerun_log as rl

        if isinstance(msg, m.ScanRequest):
            return  # the echo test service's traffic: nothing to draw
        if isinstance(msg, m.ErrorReport) and msg.service == "recorder":
            return  # already on stderr; logging it could fail the same way again
        run_id = self.run_id_of(key, msg)
        if isinstance(msg, m.ErrorReport) and run_id not in self.runs:
            # about no run, or a run never seen (junk on a scan key): not worth a recording
            log.warning("%s on %s: %s", msg.service, msg.key, msg.error)
            return
        if run_id is None:
            return
        run = self._open(run_id)
        if run is None:
            log.debug("run %s: %s after its result; not recorded", run_id, type(msg).__name__)
            return
        run.messages += 1
        rec = run.rec
        if isinstance(msg, m.Scan):
            if msg.view_id in run.scans:
                return  # a re-sent step (the scanner replays a request id): drawn already
            k = len(run.scans)
            run.scans[msg.view_id] = (k, msg)
            run.cells.append(int(msg.view_id))
            run.scan_stamp = msg.stamp
            rl.log_scan(rec, msg, k)
            if k == 0:
                rec.send_recording_name(f"{msg.object} · {run.run_id}")
                rl.log_properties(rec, "run", object=msg.object)
                rl.log_properties(rec, "parameters", scan_spacing_m=msg.spacing_m,
                                  scan_pose_sigma_m=msg.pose_sigma_m,
                                  scan_pose_sigma_rad=msg.pose_sigma_rad)
            if not run.truth_checked:
                run.truth_checked = True
                self._log_truth(rec, msg)
        elif isinstance(msg, m.RegistrationReport):
            if msg.view_id in run.registered:
                return  # a re-sent step's answer, logged already
            run.registered.add(msg.view_id)
            k, scan = run.scans.get(msg.view_id, (None, None))
            if msg.accepted and scan is not None:
                rl.log_scan(rec, scan, k, T_world_sensor=msg.T_world_sensor)
            rl.log_registration(rec, msg, k)
        elif isinstance(msg, m.FusedCloud):
            k, cell = run.last()
            rl.log_fused(rec, msg, view_index=k, view_cell=cell)
            run.cloud_stamp = msg.stamp
            _timing(rec, "fusion", run.scan_stamp, msg.stamp)
        elif isinstance(msg, m.Patches):
            k, cell = run.last()
            rl.log_patches(rec, msg, view_index=k, view_cell=cell)
        elif isinstance(msg, m.GraspSet):
            k, cell = run.last()
            rl.log_grasps(rec, msg, view_index=k, view_cell=cell)
            rl.log_properties(rec, "parameters", mu=msg.mu, min_width_m=msg.min_width_m,
                              max_width_m=msg.max_width_m, gripper=self.gripper.name,
                              executable_search=msg.executable_searched)
            if msg.executable_searched:
                best = msg.executable[0] if msg.executable else None
                rl.log_gripper(rec, *self._gripper_boxes(best), view_index=k, view_cell=cell,
                               T_world_gripper=None if best is None else best.T_world_gripper)
            run.grasps_stamp = msg.stamp
            _timing(rec, "grasp", run.cloud_stamp, msg.stamp)
        elif isinstance(msg, m.ViewDecision):
            if msg.cell_directions is not None:
                rl.log_decision(rec, msg, msg.cell_directions,
                                view_cell=run.cell(msg.step - 1))
            else:
                rl.log_text(rec, f"step {msg.step}: chose {msg.chosen_id}; {msg.reason}")
            _timing(rec, "view", run.scan_stamp, msg.stamp)
        elif isinstance(msg, m.Grasp):
            rl.log_text(rec, f"best grasp so far: quality {msg.quality:.3f} (Qf "
                             f"{msg.q_friction:.3f}, Qd {msg.q_distance:.3f}), width "
                             f"{1e3 * msg.width:.1f} mm")
        elif isinstance(msg, m.ErrorReport):
            rl.log_error(rec, msg)
        elif isinstance(msg, m.RunResult):
            rl.log_result(rec, msg)
            rl.log_properties(rec, "run", object=msg.object or None)
            rl.log_properties(rec, "parameters", measure=rl.result_measure(msg))
            rl.log_properties(rec, "result", success=msg.success, reason=msg.reason,
                              views=" ".join(str(v.get("id")) for v in msg.views),
                              quality=None if msg.grasp is None else msg.grasp.quality,
                              q_gravity=None if msg.grasp is None else msg.grasp.q_gravity)
            if msg.grasp is not None and msg.grasp.T_world_gripper is not None:
                rl.log_gripper(rec, *self._gripper_boxes(msg.grasp),
                               T_world_gripper=msg.grasp.T_world_gripper)
            elif msg.grasp is not None:
                # a grasp of the report's criterion has no checked pose: draw the one the robot
                # receives for it (common.grasp_pose: approach closest to straight down)
                from common.grasp_pose import gripper_pose

                rl.log_grasp_frame(rec, gripper_pose(msg.grasp)["T_world_gripper"])
            self._close(run)
        elif isinstance(msg, m.RunRequest):
            import dataclasses

            rl.log_properties(rec, "parameters", **{
                f"request_{k}": v for k, v in dataclasses.asdict(msg).items() if k != "run_id"})
            if msg.object:
                rl.log_properties(rec, "run", object=msg.object)
        else:
            rl.log_text(rec, f"{key}: a {type(msg).__name__} (not drawn)", "DEBUG")


    # -- in-process callers (nbv replay, nbv evaluate --rrd-dir) ------------------------------
    def draw_step(self, run_id: str, obj: str, scan, step, outcome, result) -> None:
        """Draw one step of :func:`services.planner.loop.drive` (its ``on_step`` arguments) as
        the services' messages would arrive: scan, cloud, registration, patches, grasps, the
        improved grasp, the decision."""
        k = self.keys
        self.handle(k.scan(run_id, scan.view_id), scan)
        if outcome.patches is not None:
            self.handle(k.fused_cloud(run_id), step.state.to_message(
                run_id, obj, step.report, stamp=scan.stamp))
        self.handle(k.registration(run_id), step.report)
        if outcome.grasps is not None:
            self.handle(k.patches(run_id), outcome.patches)
            self.handle(k.grasps(run_id), outcome.grasps)
        if result.improved:
            self.handle(k.best_grasp(run_id), result.best)
        if result.decision.message is not None:
            self.handle(k.decision(run_id), result.decision.message)

    def properties(self, run_id: str, **trees) -> None:
        """Parameter trees (dataclasses) as JSON in run ``run_id``'s ``parameters`` property."""
        import dataclasses
        import json

        from common import rerun_log as rl

        run = self._open(run_id)
        if run is not None:
            rl.log_properties(run.rec, "parameters", **{
                name: json.dumps(dataclasses.asdict(tree), default=str, sort_keys=True)
                for name, tree in trees.items()})

    def _log_truth(self, rec, scan: m.Scan) -> None:
        """Draw the true mesh of ``scan.object``: the one given (``truth``), else a built-in
        that the scan's points (at the true sensor pose) lie on; else say in the log why not."""
        from common import rerun_log as rl

        if self.truth is not None:
            rl.log_truth(rec, self.truth.vertices, self.truth.triangles,
                         f"{self.truth.name}: the object the run scanned")
            rl.log_properties(rec, "run", truth="world/truth (hidden: tick it on)")
            return
        truth = true_mesh_of(scan)
        if isinstance(truth, str):
            rl.log_text(rec, f"true mesh not drawn: {truth}", "DEBUG")
            return
        rl.log_truth(rec, truth.vertices, truth.triangles,
                     f"{truth.name} (built-in, scale 1): the true surface")
        rl.log_properties(rec, "run", truth="world/truth (hidden: tick it on)")

    def _gripper_boxes(self, grasp: m.Grasp | None) -> tuple[list, list]:
        """The gripper's boxes closed on ``grasp`` and open before it (empty: none)."""
        if grasp is None or grasp.T_world_gripper is None:
            return [], []
        from services.grasp.gripper import pose_boxes

        offset = grasp.pad_offset_m or 0.0
        closed = pose_boxes(self.gripper, grasp.T_world_gripper, grasp.width, None, offset)
        opened = (pose_boxes(self.gripper, grasp.T_world_gripper, grasp.width, grasp.opening_m,
                             offset) if grasp.opening_m is not None else [])
        return closed, opened


#: A scan lies on a mesh when the median distance of its points (at the true pose) is below.
TRUTH_TOL_M = 1e-3


def true_mesh_of(scan: m.Scan):
    """The built-in ``MeshObject`` ``scan`` was taken of, or a string saying why there is none
    (not a built-in, no true pose, or the points not on it: another ``--scale``)."""
    import numpy as np

    from services.scanner.objects import BUILTIN_OBJECTS, MeshObject, load_object

    if scan.object not in BUILTIN_OBJECTS:
        return f"{scan.object!r} is not a built-in ({', '.join(BUILTIN_OBJECTS)})"
    if scan.T_world_sensor_true is None or len(scan.points) == 0:
        return "the scan carries no true pose or no points"
    mesh = load_object(scan.object)
    if not isinstance(mesh, MeshObject):
        return f"{scan.object!r} is not a mesh"
    import open3d as o3d

    T = np.asarray(scan.T_world_sensor_true, dtype=np.float64)
    pts = np.asarray(scan.points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    d = float(np.median(scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()))
    if d > TRUTH_TOL_M:
        return (f"the scan's points lie a median {1e3 * d:.2f} mm from the built-in "
                f"{scan.object!r} at scale 1 (expected <= {1e3 * TRUTH_TOL_M:g} mm)")
    return mesh


def _own_threads() -> list[int]:
    """Native ids of this process's threads (Linux ``/proc``; empty elsewhere)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


def _timing(rec, stage: str, start: float | None, end: float) -> None:
    from common import rerun_log as rl

    if start and end and end >= start:
        rl.log_timing(rec, stage, end - start)


class _KeyedSubscription:
    """Like :func:`common.transport.subscribe`, but the handler also gets the sample's key
    (a ``RegistrationReport`` names its run only there).

    Intake and drawing are apart: zenoh's callback only copies the sample's bytes into a
    queue (well under a millisecond, at the thread priority zenoh started with), and one
    worker thread decodes and draws. The worker can then run at the lowest CPU priority
    (``idle``: Linux ``SCHED_IDLE``, it runs when a core would otherwise idle; the Rerun
    threads it starts inherit it) without ever stalling zenoh's receive threads, so the
    router never holds a backlog for the recorder and no publisher waits on it. The queue
    holds at most ``max_bytes``; beyond that the callback waits for the worker (back
    pressure, as a bounded channel gives), so nothing received is dropped.

    A host whose cores never idle (a fleet's workers, a test suite beside other jobs) would
    starve an idle drawing: when the oldest waiting sample is older than ``behind_s`` or more
    than ``behind_bytes`` wait, the drawing's threads (the worker and the Rerun threads it
    started) leave ``SCHED_IDLE`` for ``nice`` (at least 1) until the queue is empty again.
    A watchdog thread at the intake's priority checks every ``behind_s / 4``, so a starved
    worker is lifted without having to run first.
    """

    def __init__(self, ctx: ServiceContext, key_expr: str, handler,
                 max_bytes: int = 1 << 30, idle: bool = False, nice: int = 0,
                 behind_bytes: int = 64 << 20, behind_s: float = 1.0):
        from common.transport import new_counts

        self.ctx, self.handler, self.key_expr = ctx, handler, key_expr
        #: ``received = handled + rejected + failed``, as :class:`common.transport.Subscription`
        self.counts = new_counts()
        self.max_bytes, self.behind_bytes = int(max_bytes), int(behind_bytes)
        self.behind_s = float(behind_s)
        self.idle, self.nice = bool(idle), int(nice)
        #: The nice value a lifted drawing runs at: at least 1, so that the threads it starts
        #: while lifted are told apart from everyone else's (nice 0) when it goes back.
        self.catch_up_nice = max(1, self.nice)
        #: Times the drawing left SCHED_IDLE because it fell behind.
        self.catch_ups = 0
        self._family: set[int] = set()  # native ids of the drawing's threads, when escalated
        #: What the worker's priority ended up as (``"idle"``, ``"nice N"``, ``"normal"``).
        self.priority = "normal"
        self._queue: deque = deque()
        self._queued_bytes = 0
        self._cv = threading.Condition()
        self._closed = False
        #: Threads that are not the drawing's: every thread before the worker starts.
        self._foreign = set(_own_threads())
        self._thread = threading.Thread(target=self._run, name=f"rec {key_expr}", daemon=True)
        self._ready = threading.Event()
        self._thread.start()
        self._ready.wait(5.0)
        self._watchdog = threading.Thread(target=self._watch, name=f"rec watch {key_expr}",
                                          daemon=True)
        if self.priority == "idle":
            self._watchdog.start()
            self._foreign.add(self._watchdog.native_id)
        self._sub = ctx.session.declare_subscriber(key_expr, self._intake)

    def _intake(self, sample) -> None:
        """zenoh's callback: queue the sample's key and bytes, nothing else."""
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:
            return
        data = sample.payload.to_bytes()
        with self._cv:
            while (self._queued_bytes + len(data) > self.max_bytes and self._queue
                   and not self._closed):
                self._cv.wait(0.1)
            self._queue.append((str(sample.key_expr), data, time.monotonic()))
            self._queued_bytes += len(data)
            self._cv.notify_all()

    def _lower_priority(self) -> None:
        """This (the worker) thread's priority; threads it starts inherit it (Linux)."""
        if self.idle and hasattr(os, "SCHED_IDLE"):
            try:
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
                self.priority = "idle"
                return
            except OSError as exc:  # e.g. a container's seccomp profile
                log.warning("recorder: SCHED_IDLE refused (%s); using nice %d", exc, self.nice)
        if self.nice:
            os.nice(self.nice)  # per thread on Linux: this thread and those it starts
            self.priority = f"nice {self.nice}"

    def _catch_up(self, behind: bool, stopping: bool = False) -> None:
        """Move the drawing's threads out of ``SCHED_IDLE`` (``behind``) or back into it;
        ``stopping``: out of it for good, because the service stops (not counted as falling
        behind)."""
        if behind:
            family = set()
            for tid in _own_threads():
                try:
                    if os.sched_getscheduler(tid) == os.SCHED_IDLE:
                        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                        os.setpriority(os.PRIO_PROCESS, tid, self.catch_up_nice)
                        family.add(tid)
                except OSError:  # a thread that ended meanwhile, or a refusal
                    continue
            self._family = family
            if stopping:
                self.priority = f"nice {self.catch_up_nice} (stopping)"
                log.info("recorder: stopping; drawing the %d samples left at nice %d",
                         len(self._queue), self.catch_up_nice)
                return
            self.priority = f"nice {self.catch_up_nice} (catching up)"
            self.catch_ups += 1
            log.info("recorder: %d samples (%d bytes) waiting to be drawn; drawing at nice %d "
                     "until the queue is empty", len(self._queue), self._queued_bytes,
                     self.catch_up_nice)
        else:
            # the threads lifted, and those the drawing started meanwhile (they inherited
            # SCHED_OTHER at this nice value: a new recording's Rerun threads)
            for tid in _own_threads():
                try:
                    if tid in self._family or (
                            tid not in self._foreign
                            and os.sched_getscheduler(tid) == os.SCHED_OTHER
                            and os.getpriority(os.PRIO_PROCESS, tid) == self.catch_up_nice):
                        os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
                except OSError:
                    continue
            self._family, self.priority = set(), "idle"

    def _count(self, outcome: str) -> None:
        self.counts[outcome] += 1
        self.counts["received"] += 1

    def _next(self):
        with self._cv:
            if self._family and not self._queue and not self._closed:
                self._catch_up(False)
            while not self._queue:
                if self._closed:
                    return None
                self._cv.wait()
            if self._behind():
                self._catch_up(True)
            key, data, _ = self._queue.popleft()
            self._queued_bytes -= len(data)
            self._cv.notify_all()
            return key, data

    def _behind(self) -> bool:
        """(Under the lock.) The idle drawing has fallen behind."""
        return bool(self.priority == "idle" and self._queue and (
            self._queued_bytes > self.behind_bytes
            or time.monotonic() - self._queue[0][2] > self.behind_s))

    def _watch(self) -> None:
        while True:
            with self._cv:
                if self._closed:
                    return
                if self._behind():
                    self._catch_up(True)
                self._cv.wait(self.behind_s / 4)

    def pending(self) -> int:
        """Samples received and not yet drawn."""
        with self._cv:
            return len(self._queue)

    def _run(self) -> None:
        from common.codec import DecodeError
        from common.transport import decode_sample, publish

        self._lower_priority()
        self._ready.set()
        while (item := self._next()) is not None:
            key, data = item
            msg = None
            try:
                msg = decode_sample(data, None)
                self.handler(key, msg)
                self._count("handled")
                continue
            except DecodeError as exc:
                outcome, text = "rejected", f"rejected a sample: {exc}"
            except Exception as exc:  # one message that cannot be drawn must not stop the rest
                log.exception("%s: could not record", key)
                outcome = "failed"
                text = f"could not record a sample: {type(exc).__name__}: {exc}"
            self._count(outcome)
            log.warning("%s: %s", key, text)
            try:
                from common.transport import _views_of
                publish(self.ctx.session, self.ctx.error_key,
                        m.ErrorReport(service=self.ctx.name, key=key, error=text, stamp=m.now(),
                                      outcome=outcome, views=_views_of(msg)),
                        remote_only=True)  # never into its own nbv/** queue: see publish()
            except Exception as exc:  # reporting must never end the loop
                log.error("could not publish an ErrorReport: %s", exc)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the intake, draw what was already received (up to ``timeout_s``), stop.

        An idle drawing is lifted first (as when it falls behind) and stays lifted: a
        stopping service has the supervisor's grace period (``supervisor.grace_s``, 1 s), not
        whatever time the cores leave idle, and the Rerun threads the drawing started must
        still flush the recordings after it (:meth:`RecorderState.close_all`). Measured on a
        slow 2-core host with the whole graph stopping at once: the recorder's closers then
        take 0.005-0.15 s and its own at-exit hook runs 0.16-0.34 s after SIGTERM; what
        outlasted the supervisor's former 1 s grace came after that (the interpreter's exit,
        where Rerun's at-exit flush runs; not timed apart), hence ``grace_s`` 1.5 s.
        """
        self._sub.undeclare()
        with self._cv:
            self._closed = True
            if self.priority == "idle":
                self._catch_up(True, stopping=True)
            self._cv.notify_all()
        self._thread.join(timeout_s)


# -- clients ----------------------------------------------------------------------------------
def fetch_recordings(session, keys, timeout_s: float = 2.0) -> dict:
    """The recorder's status document; ``TransportError`` if no recorder answers."""
    from common.transport import request_json

    return request_json(session, keys.recordings(), timeout_s, "recorder")


def wait_recording_closed(session, keys, run_id: str, timeout_s: float = 15.0,
                          stop=None) -> str:
    """Path of ``run_id``'s ``.rrd`` once the recorder has closed it.

    Raises
    ------
    TimeoutError
        Not closed within ``timeout_s`` (the text says whether the recorder knew the run).
    common.transport.TransportError
        No recorder answered at all for ``RECONNECT_S`` seconds (one that is reconnecting
        after a router restart re-declares its queryable well within that).
    """
    from common.transport import NoResponderError, RequestTimeoutError

    deadline = time.monotonic() + timeout_s
    absent_since = None
    seen = None
    while True:
        try:
            seen = fetch_recordings(session, keys, min(2.0, timeout_s)).get("runs", {}).get(run_id)
            absent_since = None
        except RequestTimeoutError:
            seen = None
        except NoResponderError:
            absent_since = absent_since or time.monotonic()
            if time.monotonic() - absent_since >= min(RECONNECT_S, timeout_s):
                raise
            seen = None
        if seen and seen.get("closed"):
            return seen["path"]
        if time.monotonic() >= deadline or (stop is not None and stop()):
            state = "was never recorded" if seen is None else f"still open at {seen['path']}"
            raise TimeoutError(f"recorder: expected run {run_id}'s recording to be closed "
                               f"within {timeout_s:g} s; it {state}")
        time.sleep(0.05)


# -- the service ------------------------------------------------------------------------------
def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("recorder")
    g.add_argument("--out-dir", default="runs", metavar="DIR",
                   help="recordings go to DIR/<run_id>/recording.rrd (runs)")
    g.add_argument("--spawn", action="store_true", help="also stream to a native Rerun viewer")
    g.add_argument("--connect-url", default=None, metavar="URL",
                   help="also stream to a running viewer, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--serve-web", action="store_true",
                   help="start `rerun --serve-web` on 127.0.0.1 and stream every run to it")
    g.add_argument("--grpc-port", type=int, default=9876, help="--serve-web gRPC port (9876)")
    g.add_argument("--web-port", type=int, default=9090, help="--serve-web HTTP port (9090)")
    from common.params import GRIPPERS, PerceptionParams

    g.add_argument("--gripper", choices=sorted(GRIPPERS), default=PerceptionParams().gripper.name,
                   help="the gripper drawn at executable grasps (common.params.GRIPPERS; "
                        "%(default)s)")
    g.add_argument("--idle", action=argparse.BooleanOptionalAction, default=True,
                   help="draw at the lowest CPU priority (Linux SCHED_IDLE: only when a core "
                        "would otherwise idle; zenoh's intake keeps its priority); "
                        "--no-idle: lower it by --nice only (default: idle)")
    g.add_argument("--nice", type=int, default=10, metavar="N",
                   help="with --no-idle (or where SCHED_IDLE is refused), lower the drawing's "
                        "CPU priority by N (0: normal); with --idle, the priority an idle "
                        "drawing that fell behind catches up at (at least 1) (10)")


def _accepting(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _rerun_binary() -> str:
    """The rerun viewer binary itself: the ``rerun`` console script is a Python wrapper that
    runs it as ITS child, so signalling the wrapper would leave the viewer behind."""
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None and (Path(rerun_cli.__file__).parent / "rerun").is_file():
        return str(Path(rerun_cli.__file__).parent / "rerun")
    exe = shutil.which("rerun")
    if exe is None:
        raise ValueError("--serve-web: expected the `rerun` CLI (rerun-sdk) on PATH, found none")
    return exe


def _start_web_viewer(ctx: ServiceContext, grpc_port: int, web_port: int) -> str:
    """Start ``rerun --serve-web`` on loopback; return the gRPC URL to stream to."""
    exe = _rerun_binary()
    proc = subprocess.Popen([exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                             "--web-viewer-port", str(web_port)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL)

    def stop() -> None:
        proc.terminate()
        try:
            proc.wait(0.5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    ctx.on_close(stop)
    deadline = time.monotonic() + 10.0
    while not _accepting(grpc_port):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise ValueError(f"--serve-web: expected rerun to listen on 127.0.0.1:{grpc_port}, "
                             f"it {'exited' if proc.poll() is not None else 'did not in 10 s'}")
        time.sleep(0.05)
    url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    print(f"rerun web viewer: http://127.0.0.1:{web_port}/?url={url}", file=sys.stderr,
          flush=True)
    return url


def setup(ctx: ServiceContext) -> None:

    a = ctx.args
    if a.serve_web and a.connect_url:
        raise ValueError("--serve-web and --connect-url: expected one of them, got both")
    url = _start_web_viewer(ctx, a.grpc_port, a.web_port) if a.serve_web else a.connect_url
    from common.params import GRIPPERS

    state = RecorderState(a.out_dir, ctx.keys, spawn=a.spawn, connect_url=url,
                          gripper=GRIPPERS[a.gripper])
    ctx.on_close(state.close_all)
    # Recording is off the critical path: on a busy host it yields the cores to the loop.
    sub = _KeyedSubscription(ctx, ctx.keys.everything(), state.handle, idle=a.idle,
                             nice=a.nice)
    ctx.on_close(sub.close)
    ctx.track(sub)  # its counts in the liveliness info, like every service's inputs
    # Declared after the subscriber: a client that gets an answer knows it is being recorded.
    ctx.serve_json(ctx.keys.recordings(), state.status)
    ctx.log.info("recording every run under %s (drawing at priority %s)", state.out_dir,
                 sub.priority)


main = service_main("recorder", setup, add_args=add_args,
                    description="Record every message into one Rerun .rrd per run.")

if __name__ == "__main__":
    raise SystemExit(main())
