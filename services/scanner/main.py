"""``nbv serve scanner``: one object in front of a simulated scanner, behind Zenoh.

Like a real scanner on a robot arm, the service holds one object (``--object SRC`` and the
sensor flags of :func:`services.commands.scan.add_object_args`) and serves

* queryable ``<prefix>/scan/request``: a ``ScanRequest`` in; the ``Scan`` is PUBLISHED on
  ``<prefix>/scan/<run>/<view>`` (fusion and the recorder read it there) and also sent back
  as the reply. An unknown view, an object other than the one held, or a run id that is not
  one key chunk is answered with ``reply_err`` naming what was expected;
* queryable ``<prefix>/scanner/views``: JSON ``{object, sphere, spacing_deg, ids,
  azimuth_deg, elevation_deg, directions, names}``, the view sphere the planner plans on.
  Floats travel as Python's shortest round-trip repr, so the planner's sphere is bit-identical
  to ``Scanner.view_sphere``.

A request id seen before is answered by replaying the scan taken for it, never by capturing
again (:class:`ScanCache`; with ``--run-log DIR`` also after a restart, from
``DIR/<run>/scanner.log``).

The noise seed is the service's own ``--seed``: ``ScanRequest.seed`` is carried for the
record only (a real scanner's noise cannot be chosen either).
"""

from __future__ import annotations

import argparse
import json

from common.messages import Scan, ScanRequest
from common.service import ServiceContext, service_main
from services.scanner.interface import DECLARATION

__all__ = ["main", "setup", "views_document", "ScanCache"]


def views_document(scanner) -> dict:
    """The JSON document of ``<prefix>/scanner/views`` for a :class:`Scanner`."""
    from common.viewsphere import sphere_document

    return sphere_document(scanner.name, scanner.view_sphere,
                           names=[v.get("name", "") for v in scanner.views()])


def add_args(parser: argparse.ArgumentParser) -> None:
    from common.params_cli import add_scanner_args
    from common.runlog import add_run_log_arg
    parser.add_argument_group("robot").add_argument(
        "--robot", default="", metavar="ID",
        help="robot (cell) id: serve <prefix>/scanner/ID/request and .../ID/views for the "
             "runs whose RunRequest.robot is ID (default: the default robot, on "
             "<prefix>/scan/request and <prefix>/scanner/views)")
    add_scanner_args(parser)
    add_run_log_arg(parser.add_argument_group("crash safety"))


class ScanCache:
    """Scans already taken, by ``ScanRequest.request_id``: a repeated request is replayed.

    A robot scan costs seconds of sensor time, and a planner that restarted or lost a
    downstream message asks again with the same request id; the scan is then published and
    returned again, never re-captured. Kept in memory (the last ``capacity``) and, with a run
    log, in ``<run_log>/<run_id>/scanner.log`` so a restarted scanner replays too.
    """

    def __init__(self, root=None, capacity: int = 256):
        from common.cache import BoundedCache

        self.root, self.capacity = root, capacity
        self._scans = BoundedCache(capacity, "scan cache capacity")
        #: Runs whose log this process started: ``run_id -> request ids it logged``. A request
        #: id not among them cannot be in that log, which is then not read (reading it at
        #: every capture decoded every earlier scan of the run: 0.2 ms at a run's second view,
        #: 0.3 at its third, and growing; docs/deploy.md, "Transport cost").
        self._own = BoundedCache(capacity, "scan cache capacity")

    def _log(self, run_id: str):
        from common.runlog import RunLog
        return None if self.root is None else RunLog(self.root, run_id, "scanner")

    def get(self, req: ScanRequest) -> Scan | None:
        """The scan taken for ``req.request_id`` before, or ``None``; ``ValueError`` if that
        id was used for another view."""
        if not req.request_id:
            return None
        key = (req.run_id, req.request_id)
        scan = self._scans.get(key)
        log = self._log(req.run_id)
        own = self._own.get(req.run_id)
        if scan is None and log is not None and (own is None or req.request_id in own) and \
                log.exists():
            for rec in log.records():
                if rec.kind == "scan" and rec.data.get("request_id") == req.request_id:
                    scan = rec.msgs["scan"]
        if scan is None:
            return None
        if req.view_id >= 0 and scan.view_id != req.view_id:
            raise ValueError(f"request {req.request_id!r}: expected view {scan.view_id} (the "
                             f"view this request id was captured for), got {req.view_id}")
        if log is not None:
            log.append("replay", {"request_id": req.request_id, "view_id": scan.view_id})
        return scan

    def put(self, req: ScanRequest, scan: Scan) -> None:
        """Remember (and log before anyone sees it; fsync'ed with ``NBV_RUN_LOG_FSYNC=1``) a scan
        just captured."""
        log = self._log(req.run_id)
        if log is not None:
            own = self._own.get(req.run_id)
            if own is None and not log.exists():  # this process starts the run's log
                own = set()
                self._own.put(req.run_id, own)
            log.append("scan", {"request_id": req.request_id, "view_id": scan.view_id},
                       scan=scan)
            if own is not None:
                own.add(req.request_id)
        if req.request_id:
            self._scans.put((req.run_id, req.request_id), scan)


def setup(ctx: ServiceContext) -> None:

    from common.params_cli import scanner_params_from_args
    from services.scanner.scanner import Scanner

    try:
        scanner = Scanner.from_params(scanner_params_from_args(ctx.args))
    except (FileNotFoundError, KeyError) as exc:
        raise ValueError(f"--object {ctx.args.object}: {exc}") from exc
    views = json.dumps(views_document(scanner)).encode()
    robot = getattr(ctx.args, "robot", "") or ""
    if robot:
        from common.keys import check_chunk
        check_chunk(robot, "--robot")
    key_views = ctx.keys.scanner_views(robot)

    from common.runlog import default_root

    cache = ScanCache(default_root(ctx.args.run_log))

    def capture(req: ScanRequest) -> Scan:
        if req.object and req.object != scanner.name:
            raise ValueError(f"expected a request for {scanner.name!r} (the object this "
                             f"scanner holds), got {req.object!r}")
        scan = cache.get(req)
        if scan is None:
            view = req.view_id if req.view_id >= 0 else (req.azimuth_deg, req.elevation_deg)
            scan = scanner.capture(view, run_id=req.run_id)
            cache.put(req, scan)
        else:
            ctx.log.info("run %s: request %s again; replaying view %d, not re-capturing",
                         req.run_id, req.request_id, scan.view_id)
        # Publish before replying: fusion must have the scan however fast the planner moves on.
        ctx.publish(ctx.keys.scan(scan.run_id, scan.view_id), scan)
        ctx.log.debug("run %s: view %d, %d points", scan.run_id, scan.view_id, len(scan.points))
        return scan

    ctx.serve_declared(DECLARATION, "scan_request", capture,
                       key_args=(robot,) if robot else ())
    ctx.serve_json(key_views, lambda: views)
    ctx.log.info("holding %s: %d views on sphere %s, seed %d%s", scanner.name,
                 len(scanner.view_sphere), scanner.view_sphere.name, scanner.seed,
                 f", robot {robot}" if robot else "")


main = service_main("scanner", setup, add_args=add_args,
                    description="Serve scans of one object: ScanRequest in, Scan published on "
                                "<prefix>/scan/<run>/<view> and replied.")

if __name__ == "__main__":
    raise SystemExit(main())
