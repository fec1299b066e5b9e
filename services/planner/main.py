"""``nbv serve planner``: the grasp-finding loop over Zenoh (report section 1.2).

* queryable ``<prefix>/planner/run``: a ``RunRequest`` in, the same ``RunRequest`` back at once
  as the acknowledgement (or ``reply_err`` if it is malformed, its run id was used before, or
  a run is in progress: there is one scanner). The run then proceeds on the service's main
  thread and ends with a ``RunResult`` on ``<prefix>/planner/<run>/result``.
* per step: ``ScanRequest`` to the scanner's queryable (which publishes the ``Scan`` that
  fusion reads), then it waits for the run's ``RegistrationReport`` and, when the scan was
  accepted, its ``Patches`` and ``GraspSet``, and calls :meth:`Planner.observe` with exactly
  what :func:`services.planner.loop.run_search` passes (normals = ``Patches.normals``,
  grasps = the ``GraspSet``, patch sizes = ``Patches.n_points``), so the distributed run
  takes the same views;
* publishes each ``ViewDecision`` on ``<prefix>/planner/<run>/decision`` and the best
  ``Grasp`` on ``<prefix>/planner/<run>/best`` whenever its quality rises.

Every wait has a timeout. A stage that does not answer, or an ``ErrorReport`` from the
scanner, fusion or grasp about this run, ends the run with ``success = False`` and a reason
naming the service and the key.
"""

from __future__ import annotations

import argparse
import math
import queue
import threading
import time
from dataclasses import dataclass

from common.keys import check_chunk
from common.messages import (
    ErrorReport,
    GraspSet,
    Patches,
    RegistrationReport,
    RunRequest,
    RunResult,
    Scan,
    now,
)
from services.runtime.service import ServiceContext, service_main

__all__ = ["main", "setup", "Timeouts", "RunFailed", "loop_params", "initial_row", "execute"]

#: Services whose error reports about a run end that run (the recorder's never do).
_PIPELINE = ("scanner", "fusion", "grasp")
_EARLIER = ("rescore", "keep", "drop")


@dataclass(frozen=True)
class Timeouts:
    """Seconds to wait for the scanner's views, one scan, and one fusion or grasp output."""

    views_s: float = 5.0
    scan_s: float = 30.0
    stage_s: float = 60.0


class RunFailed(RuntimeError):
    """A stage did not answer or reported an error; the text is the run's reason."""


def loop_params(req: RunRequest):
    """:class:`LoopParams` of a request; ``ValueError`` naming a bad field."""
    from services.planner.planner import LoopParams
    from services.planner.voting import VoteParams

    if req.earlier_grasps not in _EARLIER:
        raise ValueError(f"earlier_grasps: expected one of {_EARLIER}, got "
                         f"{req.earlier_grasps!r}")
    if int(req.max_views) < 1:
        raise ValueError(f"max_views: expected at least 1, got {req.max_views}")
    for name in ("quality_threshold", "vote_margin"):
        if not math.isfinite(getattr(req, name)):
            raise ValueError(f"{name}: expected a finite number, got {getattr(req, name)!r}")
    return LoopParams(quality_threshold=req.quality_threshold, max_views=int(req.max_views),
                      earlier_grasps=req.earlier_grasps,
                      vote=VoteParams(vote_margin=req.vote_margin))


def initial_row(sphere, req: RunRequest) -> int:
    """Row of the first view: the cell ``initial_view_id`` when >= 0, else the cell nearest
    to (``initial_azimuth_deg``, ``initial_elevation_deg``) -- as ``initial_rows`` picks for
    ``nbv evaluate --initial AZ``."""
    from common.geometry import direction_from_azel

    if req.initial_view_id < 0:
        return sphere.nearest(direction_from_azel(req.initial_azimuth_deg,
                                                  req.initial_elevation_deg, degrees=True))
    try:
        return sphere.index_of(int(req.initial_view_id))
    except KeyError as exc:
        raise RunFailed(f"initial view: {exc.args[0]}") from exc


class _Inbox:
    """The run's subscriptions, each feeding a queue the run waits on with a deadline."""

    def __init__(self, ctx: ServiceContext, run_id: str):
        from common.transport import subscribe

        self.ctx, self.run_id = ctx, run_id
        self.queues = {t: queue.Queue() for t in (RegistrationReport, Patches, GraspSet)}
        self.errors: queue.Queue = queue.Queue()
        k = ctx.keys
        self.keys = {RegistrationReport: k.registration(run_id), Patches: k.patches(run_id),
                     GraspSet: k.grasps(run_id)}
        opts = {"error_key": ctx.error_key, "service": ctx.name}
        self._subs = [subscribe(ctx.session, self.keys[t], self.queues[t].put, t, **opts)
                      for t in self.queues]
        self._subs.append(subscribe(ctx.session, k.error(), self._on_error, ErrorReport, **opts))

    def _on_error(self, report: ErrorReport) -> None:
        if report.service in _PIPELINE and self.ctx.keys.run_of(report.key) == self.run_id:
            self.errors.put(report)

    def check(self) -> None:
        """Raise :class:`RunFailed` for a pipeline error about this run, or a stop signal."""
        try:
            e = self.errors.get_nowait()
        except queue.Empty:
            pass
        else:
            raise RunFailed(f"{e.service} failed on {e.key}: {e.error}")
        if self.ctx.stopping:
            raise RunFailed("the planner was stopped during the run")

    def take(self, msg_type: type, service: str, what: str, timeout_s: float):
        """The next ``msg_type`` of this run, or :class:`RunFailed` after ``timeout_s``."""
        q = self.queues[msg_type]
        deadline = time.monotonic() + timeout_s
        while True:
            self.check()
            try:
                return q.get(timeout=0.05)
            except queue.Empty:
                if time.monotonic() >= deadline:
                    raise RunFailed(f"{service} did not publish {what} on {self.keys[msg_type]} "
                                    f"within {timeout_s:g} s{_alive_hint(self.ctx, service)}"
                                    ) from None

    def close(self) -> None:
        for sub in self._subs:
            sub.close()


def _alive_hint(ctx: ServiceContext, service: str) -> str:
    from common.transport import list_alive

    try:
        alive = {a.service for a in list_alive(ctx.session, 0.5, keys=ctx.keys)}
    except Exception as exc:  # only a hint for the message: never hide the real failure
        return f" (liveliness unknown: {exc})"
    if service in alive:
        return f" ({service} is alive but did not answer: busy or stuck?)"
    return f" (no {service} service is alive: start `nbv serve {service}`)"


def execute(ctx: ServiceContext, req: RunRequest, timeouts: Timeouts = Timeouts()) -> RunResult:
    """Run one grasp search over the network; never raises for a stage failure."""
    from common.transport import TransportError, publish, request
    from services.planner.planner import Planner, make_strategy
    from services.scanner.main import fetch_views

    keys, obj, planner = ctx.keys, req.object, None
    inbox = _Inbox(ctx, req.run_id)
    try:
        try:
            obj, sphere = fetch_views(ctx.session, keys, timeouts.views_s)
        except TransportError as exc:
            raise RunFailed(f"scanner did not give its views: {exc}") from exc
        if req.object and req.object != obj:
            raise RunFailed(f"the run asks for {req.object!r} but the scanner holds {obj!r}")
        loop = loop_params(req)
        planner = Planner(sphere, make_strategy(req.strategy, loop, seed=req.seed), loop,
                          run_id=req.run_id)
        row, best = initial_row(sphere, req), None
        while row is not None:
            scan_req = planner.request(row, obj, seed=req.seed)
            try:
                scan = request(ctx.session, keys.scan_request(), scan_req, Scan,
                               timeout_s=timeouts.scan_s)
            except TransportError as exc:
                raise RunFailed(f"scanner did not capture view {scan_req.view_id}: {exc}") \
                    from exc
            report = inbox.take(RegistrationReport, "fusion",
                                f"a registration report for view {scan.view_id}",
                                timeouts.stage_s)
            if report.view_id != scan.view_id:
                raise RunFailed(f"fusion: expected the registration report of view "
                                f"{scan.view_id}, got one for view {report.view_id}")
            normals = grasp_set = sizes = None
            if report.accepted:
                n = len(planner.seen) + 1
                patches = inbox.take(Patches, "grasp", f"patches for {n} fused views",
                                     timeouts.stage_s)
                grasp_set = inbox.take(GraspSet, "grasp", f"grasps for {n} fused views",
                                       timeouts.stage_s)
                if patches.n_views != n or grasp_set.n_views != n:
                    raise RunFailed(f"grasp: expected patches and grasps of {n} fused views, "
                                    f"got {patches.n_views} and {grasp_set.n_views}")
                normals, sizes = patches.normals, patches.n_points
            decision = planner.observe(row, report, normals, grasp_set, sizes)
            if planner.best is not None and (best is None or planner.best.quality > best.quality):
                best = planner.best
                publish(ctx.session, keys.best_grasp(req.run_id), best)
            if decision.message is not None:
                publish(ctx.session, keys.decision(req.run_id), decision.message)
            row = decision.next_row
        return planner.result(obj)
    except (RunFailed, ValueError) as exc:
        ctx.log.warning("run %s failed: %s", req.run_id, exc)
        return _failed(req, obj, planner, str(exc))
    except Exception as exc:  # a bug must still end the run with an answer, not a silence
        ctx.log.exception("run %s: unexpected error", req.run_id)
        return _failed(req, obj, planner, f"planner failed: {type(exc).__name__}: {exc}")
    finally:
        inbox.close()


def _failed(req: RunRequest, obj: str, planner, reason: str) -> RunResult:
    done = planner is not None
    return RunResult(run_id=req.run_id, object=obj, success=False, reason=reason,
                     views=list(planner.attempts) if done else [],
                     quality_after=list(planner.quality_after) if done else [],
                     grasp=planner.best if done else None, stamp=now())


class _Runs:
    """Accepts one run at a time and hands it to the main thread."""

    def __init__(self):
        self.pending: queue.Queue = queue.Queue()
        self.active: str | None = None
        self.used: set[str] = set()
        self._lock = threading.Lock()

    def accept(self, req: RunRequest) -> RunRequest:
        from services.planner.planner import make_strategy

        check_chunk(req.run_id, "RunRequest.run_id")
        make_strategy(req.strategy, loop_params(req), seed=req.seed)  # validates both
        with self._lock:
            if self.active is not None:
                raise ValueError(f"expected an idle planner, got one busy with run "
                                 f"{self.active!r} (there is one scanner: try again later)")
            if req.run_id in self.used:
                raise ValueError(f"expected a new run id, got {req.run_id!r} again")
            self.used.add(req.run_id)
            self.active = req.run_id
        self.pending.put(req)
        return req

    def done(self) -> None:
        with self._lock:
            self.active = None


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("planner")
    d = Timeouts()
    g.add_argument("--views-timeout", type=float, default=d.views_s, metavar="S",
                   help=f"seconds to wait for the scanner's view sphere ({d.views_s:g})")
    g.add_argument("--scan-timeout", type=float, default=d.scan_s, metavar="S",
                   help=f"seconds to wait for one scan ({d.scan_s:g})")
    g.add_argument("--stage-timeout", type=float, default=d.stage_s, metavar="S",
                   help=f"seconds to wait for one fusion or grasp output ({d.stage_s:g})")


def setup(ctx: ServiceContext):
    from common.transport import publish

    a = ctx.args
    for name in ("views_timeout", "scan_timeout", "stage_timeout"):
        if not getattr(a, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')}: expected seconds > 0, "
                             f"got {getattr(a, name)}")
    timeouts = Timeouts(a.views_timeout, a.scan_timeout, a.stage_timeout)
    runs = _Runs()
    ctx.serve(ctx.keys.run_request(), runs.accept, RunRequest)

    def loop(ctx: ServiceContext) -> int:
        while not ctx.stopping:
            try:
                req = runs.pending.get(timeout=0.2)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            try:
                result = execute(ctx, req, timeouts)
                publish(ctx.session, ctx.keys.result(req.run_id), result)
            finally:
                runs.done()
            ctx.log.info("run %s: %s after %d views in %.2f s; %s", req.run_id,
                         "grasp found" if result.success else "no grasp", len(result.views),
                         time.perf_counter() - t0, result.reason)
        return 0

    return loop


main = service_main("planner", setup, add_args=add_args,
                    description="Run grasp searches: RunRequest in (acknowledged at once), "
                                "RunResult published when the search ends.")

if __name__ == "__main__":
    raise SystemExit(main())
