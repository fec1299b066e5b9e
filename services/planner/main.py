"""``nbv serve planner``: the grasp-finding loop over Zenoh (report section 1.2).

* queryable ``<prefix>/planner/run``: a ``RunRequest`` in, the same ``RunRequest`` back at once
  as the acknowledgement (or ``reply_err`` if it is malformed or its run id was used before).
  Any number of runs, on any robots (``RunRequest.robot``), proceed at once, each on its own
  thread with its own ``Planner``, subscriptions and run log (at most ``--max-active-runs``;
  more wait their turn); each ends with a ``RunResult`` on ``<prefix>/planner/<run>/result``.
* per step: ``ScanRequest`` to the queryable of the run's robot's scanner
  (``KeySpace.scan_request(robot)``, which publishes the ``Scan`` that
  fusion reads), then it waits for the run's ``RegistrationReport`` and, when the scan was
  accepted, its ``Patches`` and ``GraspSet`` and -- for a model strategy (``ig``,
  ``antipodal``), which plans on the fused model -- fusion's ``FusedCloud`` of the same views
  (the clouds wait in a small bounded cache by views, so cloud and grasps may arrive in either
  order), and calls :meth:`Planner.step` with the same :class:`ScanOutcome` the in-process
  loop (:func:`services.planner.loop.drive`) builds, so the distributed run takes the same
  views. The gripper the strategy predicts grasps with travels in the ``GraspSet`` (the
  grasp service's own ``GraspParams``);
* publishes each ``ViewDecision`` on ``<prefix>/planner/<run>/decision`` and the best
  ``Grasp`` on ``<prefix>/planner/<run>/best`` whenever the step says it improved.

Every wait has a timeout. A stage that does not answer, or an ``ErrorReport`` from fusion or
grasp about the step in progress (the scan of the view asked for, its cloud; not a codec
rejection, which anyone's junk on the run's keys causes), ends the run with
``success = False`` and a reason naming the service and the key. A step not answered within
``--retry-interval`` is re-sent with the same request id (the scanner replays the scan; fusion
and grasp answer again).

With ``--run-log DIR`` every step is logged to ``DIR/<run>/planner.log``; a restarted planner
resumes each unfinished run by re-feeding the logged observations into the ``Planner``
(docs/reliability.md, section 2). A model strategy's observations also hold the step's
``FusedCloud``: the planner's own log is then enough to rebuild the strategy's occupancy grid
(fusion keeps only a run's latest model, and may be down or on another host).

Several planners form a pool (:mod:`common.pool`): every one receives each ``RunRequest``;
the one that owns the run id (rendezvous hashing over the live planners) acknowledges and
runs it, the others send no reply. When a planner dies, the survivor that now owns each of
its unfinished runs resumes it from the run log (a directory every planner can read). A
pooled planner that is stopped (SIGTERM) with runs in progress publishes no failed result
for them: it leaves them unfinished in the run log, and the pool resumes them.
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
    FusedCloud,
    GraspSet,
    Patches,
    RegistrationReport,
    RunRequest,
    RunResult,
    Scan,
    ScanRequest,
    now,
)
from common.service import ServiceContext, service_main
from services.planner.interface import DECLARATION, PIPELINE_ERRORS

__all__ = ["main", "setup", "Timeouts", "RunFailed", "execute", "CLOUDS_KEPT"]

#: Fused clouds a model-strategy run keeps waiting at once (by views): the step's, plus a few
#: stale or repeated ones; anything published on the run's cloud key beyond that is forgotten,
#: oldest first, so junk cannot grow the planner's memory.
CLOUDS_KEPT = 4


@dataclass(frozen=True)
class Timeouts:
    """Seconds to wait for the scanner's views, one scan, and one fusion or grasp output."""

    views_s: float = 5.0
    scan_s: float = 30.0
    stage_s: float = 60.0
    #: Re-send the step's (idempotent) ScanRequest after this long without the stage's answer:
    #: a service that crashed and restarted lost the message it was working on.
    retry_s: float = 10.0
    #: Pause between steps (seconds): a test hook to leave time to kill a service mid-run.
    step_delay_s: float = 0.0


#: Runs in progress at once (``--max-active-runs``).
MAX_ACTIVE_RUNS = 64
#: Seconds between looks for unfinished runs nobody holds (besides when a planner leaves).
RESCAN_S = 10.0


class RunFailed(RuntimeError):
    """A stage did not answer or reported an error; the text is the run's reason."""


@dataclass(frozen=True)
class Shared:
    """What every run of one planner shares, set up once (:func:`setup`): the scanners'
    views (:class:`common.scanner_client.ViewsCache`), which services are alive
    (:class:`common.transport.AliveWatch`: ``--require`` and the hints of a stage's timeout),
    one thread for every run's inputs (:class:`common.transport.Dispatcher`) and the
    subscriptions that feed every run's inbox (:class:`_Routes`).
    ``None`` in :func:`execute` and :class:`_Inbox`: ask and subscribe per run instead."""

    views: object
    watch: object
    dispatcher: object
    routes: object = None


class _Routes:
    """The planner's inputs, subscribed once for all its runs: the registration reports,
    patches and grasp sets of every run (one wildcard subscription each) and the pipeline's
    error keys, handed to the :class:`_Inbox` of the run the key names.

    Declaring a run's own six subscriptions at its start, and undeclaring them at its end,
    took 1.5-18 ms of the run's start on a loaded host (docs/deploy.md, "Transport cost").
    Samples of runs without an inbox here (another planner's, an ended one) are dropped by
    their key before decoding and not counted, as a run's own subscriptions never received
    them; error reports are taken while any run is in progress, and every inbox sees each
    (it keeps those about its own step). A model strategy's fused clouds stay a per-run
    subscription (:class:`_Inbox`): megabytes a seed run never needs.
    """

    def __init__(self, ctx: ServiceContext, dispatcher=None):
        from common.codec import MESSAGE_TYPES

        self.ctx = ctx
        self._inboxes: dict[str, _Inbox] = {}
        self._lock = threading.Lock()
        k = ctx.keys
        opts = {"dispatcher": dispatcher}
        for port in DECLARATION.inputs:
            t = MESSAGE_TYPES[port.message]
            if t is FusedCloud:
                continue
            if t is ErrorReport:
                ctx.subscribe(port.expr(k), self._on_error, t, key_filter=self._any, **opts)
            else:
                ctx.subscribe(getattr(k, port.key)(), self._router(t), t, with_key=True,
                              key_filter=self._known, **opts)
        ctx.add_runs(self.runs)  # nbv status: the runs in progress

    def add(self, inbox: _Inbox) -> None:
        with self._lock:
            self._inboxes[inbox.run_id] = inbox

    def remove(self, inbox: _Inbox) -> None:
        with self._lock:
            if self._inboxes.get(inbox.run_id) is inbox:
                del self._inboxes[inbox.run_id]

    def runs(self) -> list[str]:
        with self._lock:
            return sorted(self._inboxes)

    def _known(self, key: str) -> bool:  # before decoding: the run id is the key's
        return self.ctx.keys.run_of(key) in self._inboxes

    def _any(self, key: str) -> bool:
        return bool(self._inboxes)

    def _router(self, msg_type: type):
        def route(msg, key: str) -> None:
            with self._lock:
                inbox = self._inboxes.get(self.ctx.keys.run_of(key))
            if inbox is not None:
                inbox.queues[msg_type].put(msg)
        return route

    def _on_error(self, report: ErrorReport) -> None:
        with self._lock:
            inboxes = list(self._inboxes.values())
        for inbox in inboxes:
            inbox._on_error(report)


class _Inbox:
    """The run's inputs (the planner's declared inputs: the run's registration reports,
    patches and grasp sets, and the pipeline's error keys), each feeding a queue the run waits
    on with a deadline: through the planner's :class:`_Routes` (``shared``), or through
    subscriptions of its own (``shared=None``). With ``clouds`` (a model strategy) also the
    run's fused clouds, a subscription of its own either way, kept by views in a
    :class:`BoundedCache` of :data:`CLOUDS_KEPT`; without, the planner does not subscribe to
    them at all (a cloud is megabytes)."""

    def __init__(self, ctx: ServiceContext, run_id: str, clouds: bool = False,
                 shared: Shared | None = None):
        from common.cache import BoundedCache
        from common.codec import MESSAGE_TYPES
        from common.transport import subscribe

        self.ctx, self.run_id, self.shared = ctx, run_id, shared
        self.queues: dict[type, queue.Queue] = {}
        self.errors: queue.Queue = queue.Queue()
        self.keys: dict[type, str] = {}
        self.clouds = BoundedCache(CLOUDS_KEPT, "CLOUDS_KEPT") if clouds else None
        k = ctx.keys
        opts = {"error_key": ctx.error_key, "service": ctx.name,
                "dispatcher": None if shared is None else shared.dispatcher}
        self.routes = None if shared is None else shared.routes
        self._subs = []
        self.step = None  # (view id asked for, number of views its fused cloud will hold)
        for port in DECLARATION.inputs:
            t = MESSAGE_TYPES[port.message]
            if t is ErrorReport:
                if self.routes is None:
                    self._subs.append(subscribe(ctx.session, port.expr(k), self._on_error, t,
                                                **opts))
                    ctx.track(self._subs[-1])  # counted in the liveliness info (issue 13)
                continue
            if t is FusedCloud and self.clouds is None:
                continue
            self.keys[t] = getattr(k, port.key)(run_id)
            if t is FusedCloud:
                on = self._on_cloud
            else:
                self.queues[t] = queue.Queue()
                if self.routes is not None:
                    continue  # fed by the planner's shared subscription
                on = self.queues[t].put
            self._subs.append(subscribe(ctx.session, self.keys[t], on, t, **opts))
            ctx.track(self._subs[-1], getattr(k, port.key)())  # summed over runs
        if self.routes is not None:
            self.routes.add(self)  # before the run's first request: nothing of it is missed

    def _on_cloud(self, cloud: FusedCloud) -> None:
        self.clouds.put(tuple(int(v) for v in cloud.views), cloud)

    def expect(self, view_id: int, n_views: int) -> None:
        """The step in progress: only errors about ITS scan and cloud end the run."""
        self.step = (int(view_id), int(n_views))

    def _on_error(self, report: ErrorReport) -> None:
        """Keep an error of this run's own pipeline: a failure (never a codec rejection: the
        pipeline only publishes valid messages) on the scan of the view asked for, or on the
        cloud of that step. Anyone can publish junk on a live run's keys; that must not end
        it (issue 13); a stage that really failed is also caught by the stage timeout."""
        if self.step is None or report.service not in PIPELINE_ERRORS or \
                report.outcome == "rejected":
            return
        view, n = self.step
        k, views = self.ctx.keys, list(report.views)
        if report.service == "fusion":
            own = report.key == k.scan(self.run_id, view) and views in ([], [view])
        elif report.service == "grasp":
            own = report.key == k.fused_cloud(self.run_id) and (
                views == [] or (len(views) == n and views[-1] == view))
        else:
            own = False
        if own:
            self.errors.put(report)
        else:
            self.ctx.log.debug("run %s: ignored an error not about its step %s: %s on %s: %s",
                               self.run_id, self.step, report.service, report.key, report.error)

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

    def take(self, msg_type: type, service: str, what: str, timeout_s: float, accept=None,
             retry=None, retry_s: float = math.inf):
        """The next ``msg_type`` of this run, or :class:`RunFailed` after ``timeout_s``.

        ``accept(msg) -> bool`` skips stale messages (answers repeated for an earlier step);
        ``retry()`` is called after each ``retry_s`` without an accepted message.
        """
        q = self.queues[msg_type]

        def poll():
            try:
                msg = q.get(timeout=0.05)
            except queue.Empty:
                return None
            if accept is None or accept(msg):
                return msg
            self.ctx.log.debug("run %s: skipped a stale %s", self.run_id, msg_type.__name__)
            return None

        return self._wait(poll, msg_type, service, what, timeout_s, retry, retry_s)

    def take_cloud(self, views, timeout_s: float, retry=None,
                   retry_s: float = math.inf) -> FusedCloud:
        """Fusion's cloud of exactly ``views`` (view ids, in the order fused), whether it came
        before or after the step's grasps; :class:`RunFailed` after ``timeout_s``."""
        want = tuple(int(v) for v in views)

        def poll():
            cloud = self.clouds.pop(want)
            if cloud is None:
                self.ctx.stop_event.wait(0.05)
            return cloud

        return self._wait(poll, FusedCloud, "fusion", f"the fused cloud of views {list(want)}",
                          timeout_s, retry, retry_s)

    def _wait(self, poll, msg_type: type, service: str, what: str, timeout_s: float,
              retry, retry_s: float):
        deadline = time.monotonic() + timeout_s
        next_retry = time.monotonic() + retry_s
        while True:
            self.check()
            msg = poll()
            if msg is not None:
                return msg
            if retry is not None and time.monotonic() >= next_retry:
                retry()
                next_retry = time.monotonic() + retry_s
            if time.monotonic() >= deadline:
                hint = _alive_hint(self.ctx, service, self.shared)
                raise RunFailed(f"{service} did not publish {what} on {self.keys[msg_type]} "
                                f"within {timeout_s:g} s{hint}")

    def close(self) -> None:
        if self.routes is not None:
            self.routes.remove(self)
        for sub in self._subs:
            sub.close()  # the worker finishes what was queued, then its counts are final
            self.ctx.untrack(sub)


def _alive_hint(ctx: ServiceContext, service: str, shared: Shared | None = None) -> str:
    """Whether ``service`` is alive, for a timeout's message. With ``shared``, from its
    liveliness watch: a liveliness query in a session that also holds a liveliness
    subscriber came back empty at times (see :func:`services.runtime.stack.wait_ready`)."""
    from common.transport import list_alive

    try:
        alive = (set(shared.watch.services()) if shared is not None else
                 {a.service for a in list_alive(ctx.session, 0.5, keys=ctx.keys)})
    except Exception as exc:  # only a hint for the message: never hide the real failure
        return f" (liveliness unknown: {exc})"
    if service in alive:
        return f" ({service} is alive but did not answer: busy or stuck?)"
    return f" (no {service} service is alive: start `nbv serve {service}`)"


def execute(ctx: ServiceContext, req: RunRequest, timeouts: Timeouts = Timeouts(),
            shared: Shared | None = None, deferred: list | None = None) -> RunResult:
    """Run one grasp search over the network; never raises for a stage failure.

    ``shared``: the planner's :class:`Shared` objects (``None``: ask the scanner for its
    views, list liveliness, a thread per subscription). ``deferred``: a list to append the
    run's clean-up to (undeclaring its subscriptions, a few ms) for the caller to run after
    it has published the result, rather than before."""
    from common.scanner_client import fetch_views
    from common.transport import TransportError, publish
    from common.viewsphere import sphere_document
    from services.planner.planner import Planner, ScanOutcome, make_strategy
    from services.planner.requests import initial_row, loop_params
    from services.planner.strategies import MODEL_STRATEGIES

    keys, obj, planner = ctx.keys, req.object, None
    needs_cloud = req.strategy in MODEL_STRATEGIES  # it plans on the fused model
    inbox = _Inbox(ctx, req.run_id, clouds=needs_cloud, shared=shared)
    log = _run_log(ctx, req.run_id)
    if log is not None:
        log.repair()  # resuming: the planner that wrote it may have died mid-write
    logged = [] if log is None else log.records()
    try:
        _wait_required(ctx, None if shared is None else shared.watch)
        views = next((r for r in logged if r.kind == "views"), None)
        if views is not None:  # resuming: plan on the sphere the run started with
            from common.viewsphere import sphere_from_document
            obj, sphere = sphere_from_document(views.data)
        else:
            try:
                obj, sphere = (fetch_views(ctx.session, keys, timeouts.views_s, req.robot)
                               if shared is None else
                               shared.views.get(timeouts.views_s, req.robot))
            except TransportError as exc:
                raise RunFailed(f"scanner{_of_robot(req.robot)} did not give its views: "
                                f"{exc}") from exc
        if req.object and req.object != obj:
            raise RunFailed(f"the run asks for {req.object!r} but the scanner holds {obj!r}")
        loop = loop_params(req)
        planner = Planner(sphere, make_strategy(req.strategy, loop, seed=req.seed), loop,
                          run_id=req.run_id)
        row = initial_row(sphere, req)
        if log is not None and not logged:
            log.append("request", {}, request=req)
        if log is not None and views is None:
            log.append("views", sphere_document(obj, sphere))
        for rec in logged:  # re-feed what the crashed planner had observed: same state
            if rec.kind == "observation":
                row = planner.step(ScanOutcome(
                    rec.data["row"], rec.msgs["report"], rec.msgs.get("patches"),
                    rec.msgs.get("grasps"), rec.msgs.get("cloud"))).decision.next_row
        if any(r.kind == "observation" for r in logged):
            ctx.log.info("run %s: resumed from the run log after %d views", req.run_id,
                         len(planner.attempts))
        while row is not None:
            scan_req = planner.request(row, obj, seed=req.seed)
            inbox.expect(scan_req.view_id, len(planner.seen) + 1)
            if log is not None:
                log.append("scan_request", {"row": int(row)}, request=scan_req)
            try:
                scan = _request_scan(ctx, scan_req, timeouts, req.robot)
            except TransportError as exc:
                raise RunFailed(f"scanner{_of_robot(req.robot)} did not capture view "
                                f"{scan_req.view_id}: {exc}") from exc
            resend = _resender(ctx, scan_req, timeouts, req.robot)
            report = inbox.take(RegistrationReport, "fusion",
                                f"a registration report for view {scan.view_id}",
                                timeouts.stage_s, accept=lambda r, v=scan.view_id: r.view_id == v,
                                retry=resend, retry_s=timeouts.retry_s)
            grasp_set = patches = cloud = None
            if report.accepted:
                n = len(planner.seen) + 1
                patches = inbox.take(Patches, "grasp", f"patches for {n} fused views",
                                     timeouts.stage_s, accept=lambda p, n=n: p.n_views == n,
                                     retry=resend, retry_s=timeouts.retry_s)
                grasp_set = inbox.take(GraspSet, "grasp", f"grasps for {n} fused views",
                                       timeouts.stage_s, accept=lambda g, n=n: g.n_views == n,
                                       retry=resend, retry_s=timeouts.retry_s)
                if needs_cloud:  # the cloud these grasps were found on: same run, same views
                    views = [int(planner.sphere.ids[r]) for r in planner.seen] + [scan.view_id]
                    cloud = inbox.take_cloud(views, timeouts.stage_s, retry=resend,
                                             retry_s=timeouts.retry_s)
            step = planner.step(ScanOutcome(row, report, patches, grasp_set, cloud))
            decision = step.decision
            if log is not None:
                log.append("observation", {"row": int(row), "next_row": decision.next_row},
                           report=report, patches=patches, grasps=grasp_set,
                           cloud=cloud, decision=decision.message)
            if step.improved:
                publish(ctx.session, keys.best_grasp(req.run_id), step.best)
            if decision.message is not None:
                publish(ctx.session, keys.decision(req.run_id), decision.message)
            row = decision.next_row
            if row is not None and timeouts.step_delay_s > 0:
                ctx.stop_event.wait(timeouts.step_delay_s)
        return planner.result(obj)
    except (RunFailed, ValueError) as exc:
        ctx.log.warning("run %s failed: %s", req.run_id, exc)
        return _failed(req, obj, planner, str(exc))
    except Exception as exc:  # a bug must still end the run with an answer, not a silence
        ctx.log.exception("run %s: unexpected error", req.run_id)
        return _failed(req, obj, planner, f"planner failed: {type(exc).__name__}: {exc}")
    finally:
        if deferred is None:
            inbox.close()
        else:
            deferred.append(inbox.close)


def _of_robot(robot: str) -> str:
    return f" of robot {robot!r}" if robot else ""


def _run_log(ctx: ServiceContext, run_id: str):
    """The run's planner log (``None`` without ``--run-log``)."""
    from common.runlog import RunLog, default_root

    root = default_root(getattr(ctx.args, "run_log", None))
    return None if root is None else RunLog(root, run_id, "planner")


def _request_scan(ctx: ServiceContext, scan_req: ScanRequest, timeouts: Timeouts,
                  robot: str = "") -> Scan:
    """The scan of ``scan_req``, asked again while no scanner answers at all (the router
    restarting, a link coming back) or none within ``retry_s``, up to ``scan_s`` in all.

    Safe to repeat: the request id is the same, so the scanner replays the scan it took
    instead of capturing again. A scanner's refusal (``RemoteError``) is final at once.
    """
    from common.transport import NoResponderError, RequestTimeoutError, request

    deadline = time.monotonic() + timeouts.scan_s
    while True:
        left = deadline - time.monotonic()
        try:
            return request(ctx.session, ctx.keys.scan_request(robot), scan_req, Scan,
                           timeout_s=max(0.05, min(left, timeouts.retry_s)))
        except (NoResponderError, RequestTimeoutError) as exc:
            if time.monotonic() >= deadline - 0.1 or ctx.stopping:
                raise
            ctx.log.info("run %s: request %s: %s; asking again", scan_req.run_id,
                         scan_req.request_id, exc)
            if isinstance(exc, NoResponderError):
                ctx.stop_event.wait(0.1)


def _resender(ctx: ServiceContext, scan_req: ScanRequest, timeouts: Timeouts,
              robot: str = ""):
    """``resend()``: ask the scanner again with the same request id. It replays the scan it
    took (never re-captures) and publishes it again, so a fusion or grasp service that
    restarted meanwhile gets the step's input again and answers it."""
    from common.transport import TransportError, request

    def resend() -> None:
        ctx.log.info("run %s: no answer for view %d within %g s; re-sending request %s",
                     scan_req.run_id, scan_req.view_id, timeouts.retry_s, scan_req.request_id)
        try:
            request(ctx.session, ctx.keys.scan_request(robot), scan_req, Scan,
                    timeout_s=timeouts.scan_s)
        except TransportError as exc:  # the stage timeout still bounds the wait
            ctx.log.warning("run %s: re-sending request %s failed: %s", scan_req.run_id,
                            scan_req.request_id, exc)

    return resend


def _unfinished(ctx: ServiceContext, root, window_s: float, pool=None,
                skip=frozenset()) -> list[RunRequest]:
    """Requests of runs logged under ``root`` within ``window_s`` that have no result (with
    a ``pool``: only those no live planner holds and this one now owns; not ``skip``)."""
    from common.runlog import log_path, read_records, run_ids

    if root is None:
        return []
    out = []
    for run_id in run_ids(root, "planner"):
        if run_id in skip or (pool is not None and pool.holders(run_id)):
            continue
        path = log_path(root, run_id, "planner")
        if time.time() - path.stat().st_mtime > window_s:
            continue
        try:
            records = read_records(path)
        except (ValueError, OSError) as exc:  # one bad log must not stop the planner
            ctx.log.warning("run %s: run log unreadable, not resumed: %s", run_id, exc)
            continue
        if records and records[0].kind == "request" and \
                not any(r.kind == "result" for r in records) and \
                (pool is None or pool.owns(run_id)):
            out.append(records[0].msgs["request"])
    return out


def _wait_required(ctx: ServiceContext, watch=None) -> None:
    """Wait for ``--require`` services (liveliness) up to ``--require-timeout`` seconds;
    ``watch``: a :class:`common.transport.AliveWatch` (``None``: ask with ``wait_for``)."""
    from common.transport import ServiceUnavailableError, wait_for

    names = [n.strip() for n in (getattr(ctx.args, "require", "") or "").split(",") if n.strip()]
    if not names:
        return
    try:
        if watch is None:
            wait_for(ctx.session, names, ctx.args.require_timeout, keys=ctx.keys)
        else:
            watch.wait(names, ctx.args.require_timeout)
    except ServiceUnavailableError as exc:
        raise RunFailed(f"the run needs {', '.join(names)}: {exc}") from exc


def _failed(req: RunRequest, obj: str, planner, reason: str) -> RunResult:
    done = planner is not None
    return RunResult(run_id=req.run_id, object=obj, success=False, reason=reason,
                     views=list(planner.attempts) if done else [],
                     quality_after=list(planner.quality_after) if done else [],
                     grasp=planner.best if done else None, stamp=now())


class _Runs:
    """Accepts runs (any number, on any robots) and hands them to the main thread, which
    starts each on its own thread."""

    def __init__(self, root=None, pool=None):
        self.pending: queue.Queue = queue.Queue()
        self.used: set[str] = set()
        self.root = root  # run-log root: a run id with a log there was used before a restart
        self.pool = pool  # common.pool.Pool: only the run's owner accepts it
        self._lock = threading.Lock()

    def resume(self, req: RunRequest) -> None:
        """Queue an unfinished run found in the run log (at start-up, before any request)."""
        with self._lock:
            self.used.add(req.run_id)
        self.pending.put(req)

    def accept(self, req: RunRequest) -> RunRequest:
        from services.planner.planner import make_strategy
        from services.planner.requests import loop_params

        check_chunk(req.run_id, "RunRequest.run_id")
        if req.robot:
            check_chunk(req.robot, "RunRequest.robot")
        make_strategy(req.strategy, loop_params(req), seed=req.seed)  # validates both
        if self.pool is not None and not self.pool.owns(req.run_id):
            from common.transport import Declined
            raise Declined(f"run {req.run_id}: owned by planner {self.pool.owner(req.run_id)}")
        try:
            with self._lock:
                if req.run_id in self.used:
                    raise ValueError(f"expected a new run id, got {req.run_id!r} again")
                if self.root is not None:
                    from common.runlog import RunLog, log_path
                    if log_path(self.root, req.run_id, "planner").exists():
                        raise ValueError(f"expected a new run id, got {req.run_id!r}, which "
                                         f"has a run log in {self.root} already")
                    # before the acknowledgement: a planner that dies after it leaves the
                    # run to the pool's survivors, who find it unfinished in the log
                    RunLog(self.root, req.run_id, "planner").append("request", {},
                                                                    request=req)
                self.used.add(req.run_id)
        except ValueError:
            if self.pool is not None:
                self.pool.release(req.run_id)
            raise
        self.pending.put(req)
        return req


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("planner")
    d = Timeouts()
    g.add_argument("--views-timeout", type=float, default=d.views_s, metavar="S",
                   help=f"seconds to wait for the scanner's view sphere ({d.views_s:g})")
    g.add_argument("--scan-timeout", type=float, default=d.scan_s, metavar="S",
                   help=f"seconds to wait for one scan ({d.scan_s:g})")
    g.add_argument("--stage-timeout", type=float, default=d.stage_s, metavar="S",
                   help=f"seconds to wait for one fusion or grasp output ({d.stage_s:g})")
    g.add_argument("--require", default="", metavar="NAMES",
                   help="services that must be alive (liveliness) before a run starts, e.g. "
                        "scanner,fusion,grasp; a run fails naming the missing ones (none)")
    g.add_argument("--require-timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the --require services (5)")
    g.add_argument("--retry-interval", type=float, default=d.retry_s, metavar="S",
                   help=f"re-send a step's scan request (same request id: the scanner replays "
                        f"it) after S seconds without fusion's or grasp's answer "
                        f"({d.retry_s:g})")
    g.add_argument("--step-delay", type=float, default=0.0, metavar="S",
                   help="pause between steps (a test hook to kill a service mid-run) (0)")
    g.add_argument("--max-active-runs", type=int, default=MAX_ACTIVE_RUNS, metavar="N",
                   help=f"runs in progress at once, each on its own thread; more wait their "
                        f"turn ({MAX_ACTIVE_RUNS})")
    from common.runlog import add_run_log_arg
    c = parser.add_argument_group("crash safety")
    add_run_log_arg(c)
    c.add_argument("--resume-window", type=float, default=3600.0, metavar="S",
                   help="at start-up, resume unfinished runs whose log was written within "
                        "the last S seconds (3600)")


def setup(ctx: ServiceContext):
    from common.transport import publish

    a = ctx.args
    for name in ("views_timeout", "scan_timeout", "stage_timeout"):
        if not getattr(a, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')}: expected seconds > 0, "
                             f"got {getattr(a, name)}")
    if a.max_active_runs < 1:
        raise ValueError(f"--max-active-runs: expected at least 1, got {a.max_active_runs}")
    if not (a.retry_interval > 0 and a.step_delay >= 0):
        raise ValueError(f"--retry-interval, --step-delay: expected seconds > 0 and >= 0, got "
                         f"{a.retry_interval} and {a.step_delay}")
    timeouts = Timeouts(a.views_timeout, a.scan_timeout, a.stage_timeout, a.retry_interval,
                        a.step_delay)
    # The cores' imports (scipy: ~0.4 s) before the service is ready, not in the first run.
    import services.planner.planner  # noqa: F401
    import services.planner.requests  # noqa: F401
    import services.planner.strategies  # noqa: F401
    from common.pool import Pool
    from common.runlog import default_root
    root = default_root(a.run_log)
    pool = Pool(ctx.session, ctx.keys, ctx.name, ctx.instance, logger=ctx.log)
    ctx.on_close(pool.close)
    runs = _Runs(root, pool)
    from common.scanner_client import ViewsCache
    from common.transport import AliveWatch, Dispatcher
    dispatcher = Dispatcher("planner run inputs")
    ctx.on_close(dispatcher.close)  # closed after the subscriptions feeding it (in reverse)
    shared = Shared(ViewsCache(ctx.session, ctx.keys), AliveWatch(ctx.session, ctx.keys),
                    dispatcher, _Routes(ctx, dispatcher))
    for part in (shared.views, shared.watch):
        ctx.on_close(part.close)
    rescan = threading.Event()  # a planner left: its unfinished runs may be ours now
    pool.on_leave(lambda instance, held: rescan.set())

    def resume_unfinished() -> None:
        with runs._lock:
            skip = frozenset(runs.used)
        for req in _unfinished(ctx, root, a.resume_window, pool, skip):
            ctx.log.warning("run %s: unfinished in the run log; resuming it", req.run_id)
            runs.resume(req)

    resume_unfinished()
    ctx.serve_declared(DECLARATION, "run_request", runs.accept)

    slots = threading.BoundedSemaphore(a.max_active_runs)

    def run_one(req: RunRequest) -> None:
        t0 = time.perf_counter()
        deferred: list = []
        try:
            result = execute(ctx, req, timeouts, shared, deferred)
            others = [m for m in pool.members() if m != pool.me]
            if ctx.stopping and root is not None and others:
                # stopped, not crashed: no failed result; the run stays unfinished in the log
                # and a planner of the pool resumes it once this one has left
                ctx.log.warning("run %s: stopping; leaving it to the pool (%s), which resumes "
                                "it from the run log", req.run_id, ", ".join(others))
                return
            publish(ctx.session, ctx.keys.result(req.run_id), result)
            # after publishing: a crash in between resumes the run and publishes it again
            log = _run_log(ctx, req.run_id)
            if log is not None:
                log.append("result", {}, result=result)
        finally:
            for close in deferred:  # after the result: the robot does not wait for these
                try:
                    close()
                except Exception as exc:  # the slot and the claim must still be released
                    ctx.log.warning("run %s: while cleaning up: %s", req.run_id, exc)
            slots.release()
            pool.release(req.run_id)
        ctx.log.info("run %s: %s after %d views in %.2f s; %s", req.run_id,
                     "grasp found" if result.success else "no grasp", len(result.views),
                     time.perf_counter() - t0, result.reason)

    def loop(ctx: ServiceContext) -> int:
        threads: list[threading.Thread] = []
        # joined a pool that had members: its orphans are looked for once this one is ready
        scanned_ready = pool.ready
        next_scan = time.monotonic() + RESCAN_S
        while not ctx.stopping:
            if root is not None and (rescan.is_set() or time.monotonic() >= next_scan or
                                     (not scanned_ready and pool.ready)):
                rescan.clear()
                scanned_ready = scanned_ready or pool.ready
                next_scan = time.monotonic() + RESCAN_S
                resume_unfinished()
            try:
                req = runs.pending.get(timeout=0.2)
            except queue.Empty:
                continue
            while not slots.acquire(timeout=0.2):
                if ctx.stopping:
                    return 0
            thread = threading.Thread(target=run_one, args=(req,), name=f"run {req.run_id}",
                                      daemon=True)
            thread.start()
            threads = [t for t in threads if t.is_alive()] + [thread]
        deadline = time.monotonic() + 1.0  # the runs see ctx.stopping and end
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return 0

    return loop


main = service_main("planner", setup, add_args=add_args,
                    description="Run grasp searches: RunRequest in (acknowledged at once), "
                                "RunResult published when the search ends.")

if __name__ == "__main__":
    raise SystemExit(main())
