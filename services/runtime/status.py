"""``nbv status``: the live services (liveliness tokens) with their versions, restarts,
parameters and current runs, and what the scanner holds.

Each service's entry (``--json``: ``services[]``) is its liveliness info document
(:class:`common.transport.AliveInfo`): ``service, instance, key, version, pid, host, started,
inputs, restarts, params, runs``. ``params``: the flags it was started with (without the
connection flags); ``runs``: the runs it works on (the planner's runs in progress, or a
run whose input arrived in the last 10 s). ``scanner`` (``--json``; in the text, the
scanner's ``holds`` below the table): ``{object, sphere, views}`` from the scanner's views
queryable. The text output is the table, then a blank line and each service's runs and
parameters.

``restarts`` is how many times ``nbv up`` restarted that process (it passes
the count to the child in ``NBV_RESTARTS``); 0 for a process started by hand, ``null`` for one
that does not say (an older version, or no info reply within ``--timeout``).

Exit code 0 when the router answered (even with no service alive), 1 when no router or peer
was reachable within ``--wait-router`` (2 s: a probe) or a service named by ``--wait`` did not
appear in time, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from common.keys import DEFAULT_PREFIX
from common.zenoh_config import add_connection_args, add_wait_router_arg

__all__ = ["add_status_args", "run_status", "format_table"]


def add_status_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_connection_args(parser)
    add_wait_router_arg(parser, 2.0)
    parser.add_argument("--prefix", default=DEFAULT_PREFIX,
                        help=f"key expression prefix (default: {DEFAULT_PREFIX})")
    parser.add_argument("--timeout", type=float, default=2.0, metavar="S",
                        help="seconds to wait for the router and the replies (default 2)")
    parser.add_argument("--wait", default="", metavar="NAMES",
                        help="comma-separated services to wait for (up to --timeout)")
    parser.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    return parser


def format_table(alive, scanner: dict | None = None) -> str:
    """Aligned text table of :class:`common.transport.AliveInfo` rows; then, after a blank
    line, each service's current runs and parameters (its flags) when it says, and what the
    scanner holds (``scanner``: the running scanner's ``{object, sphere, views}``)."""
    rows = [("SERVICE", "INSTANCE", "VERSION", "PID", "UP", "RESTARTS")]
    t = time.time()
    for a in alive:
        up = "?" if a.started is None else f"{max(0.0, t - a.started):.0f}s"
        restarts = "?" if a.restarts is None else str(a.restarts)
        rows.append((a.service, a.instance, a.version, str(a.pid or "?"), up, restarts))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]
    details = []
    for a in alive:
        parts = []
        if a.service == "scanner" and scanner is not None:
            parts.append(f"holds {scanner['object']} ({scanner['views']} views on sphere "
                         f"{scanner['sphere']})")
        if a.runs is not None:
            parts.append("runs: " + (", ".join(a.runs) or "none"))
        if not parts and not a.params:
            continue
        details.append(f"{a.service} {a.instance}: " + ("; ".join(parts) or "-"))
        if a.params:
            details.append("    params: " + " ".join(f"{k}={_short(v)}"
                                                     for k, v in a.params.items()))
    return "\n".join(lines + ([""] + details if details else []))


def _short(value) -> str:
    text = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _held(session, keys, alive, timeout_s: float) -> dict | None:
    """What the running scanner holds (its views queryable), ``None`` without a scanner."""
    from common.scanner_client import fetch_views
    from common.transport import TransportError

    if not any(a.service == "scanner" for a in alive):
        return None
    try:
        name, sphere = fetch_views(session, keys, timeout_s)
    except TransportError as exc:
        return {"object": None, "sphere": None, "views": 0, "error": str(exc)}
    return {"object": name, "sphere": sphere.name, "views": len(sphere)}


def run_status(args: argparse.Namespace) -> int:
    from common.keys import KeySpace
    from common.transport import TransportError, list_alive, open_session, wait_for
    from common.zenoh_config import config_from_args

    keys = KeySpace(args.prefix)
    config = config_from_args(args)
    connect = json.loads(config.get_json("connect/endpoints"))
    wanted = [w.strip() for w in args.wait.split(",") if w.strip()]
    report = {"connect": connect, "services": [], "missing": [], "error": None,
              "scanner": None}
    try:
        with open_session(config, wait_connected_s=args.timeout, wait_router_s=args.wait_router,
                          on_wait=lambda t: print(f"nbv status: {t}", file=sys.stderr,
                                                  flush=True)) as session:
            if wanted:
                alive = wait_for(session, wanted, args.timeout, keys=keys)
            else:
                alive = list_alive(session, timeout_s=args.timeout, keys=keys)
            report["scanner"] = _held(session, keys, alive, args.timeout)
    except TransportError as exc:
        report["error"] = str(exc)
        report["missing"] = list(getattr(exc, "missing", []))
        alive = []
    report["services"] = [a.as_dict() for a in alive]
    report["count"] = len(alive)
    if args.json:
        print(json.dumps(report))
    elif report["error"] is None:
        print(format_table(alive, report["scanner"]) if alive
              else f"no live service under {keys.prefix}/alive/")
    if report["error"] is not None:
        print(f"nbv status: error: {report['error']}", file=sys.stderr)
        return 1
    return 0
