"""A small runner for service processes: flags, session, liveliness, clean exit on signals.

A service is a ``setup(ctx)`` function that declares its subscribers and queryables through
the :class:`ServiceContext`; :func:`service_main` turns it into an importable
``main(argv) -> int``. A service started before the router waits for it (``--wait-router
S``, 30 s by default) and then exits 1 naming the endpoints. Exit codes: 0 after a stop
signal, 2 for a usage error (a bad flag or value), 1 for a failure (no router, a link that
could not be opened). SIGINT and SIGTERM set a stop event; the runner then undeclares
everything and closes the session. A watchdog ends the process with ``os._exit`` if that has
not happened within :data:`EXIT_DEADLINE_S`, so a stuck handler can never keep a service
alive past its supervisor's grace period. Logs go to stderr.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from common.config import RESTARTS_ENV
from common.keys import DEFAULT_PREFIX, KeySpace
from common.zenoh_config import (
    DEFAULT_MODE,
    add_connection_args,
    add_wait_router_arg,
    config_from_args,
)

__all__ = ["ServiceContext", "add_service_args", "run", "service_main", "package_version",
           "configure_logging", "install_stop_handlers", "supervised_restarts",
           "EXIT_DEADLINE_S"]

#: Seconds from the stop signal to a forced exit.
EXIT_DEADLINE_S = 1.5


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("nbv-grasp")
    except PackageNotFoundError:
        return "0+unknown"


def configure_logging(level: str = "INFO", name: str = "nbv") -> logging.Logger:
    """Log records of ``nbv.*`` to stderr, one line each, with the service name."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(name)s: "
                                           "%(message)s", "%H:%M:%S"))
    root = logging.getLogger("nbv")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
    return logging.getLogger(f"nbv.{name}")


def add_service_args(parser: argparse.ArgumentParser, *, default_mode: str = DEFAULT_MODE,
                     include_mode: bool = True) -> argparse.ArgumentParser:
    """The connection flags plus ``--wait-router``, ``--instance``, ``--prefix`` and
    ``--log-level``."""
    add_connection_args(parser, include_mode=include_mode, default_mode=default_mode)
    group = parser.add_argument_group("service")
    if default_mode != "router":  # a router waits for nobody
        add_wait_router_arg(group)
    group.add_argument("--instance", default=None,
                       help="instance name in the liveliness key (default: <host>-<pid>)")
    group.add_argument("--prefix", default=DEFAULT_PREFIX,
                       help=f"key expression prefix (default: {DEFAULT_PREFIX})")
    group.add_argument("--log-level", default="INFO",
                       choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="stderr log level")
    return parser


@dataclass
class ServiceContext:
    """What a service's ``setup`` gets: the session, its keys and helpers that clean up.

    Everything declared through :meth:`subscribe`, :meth:`serve` and :meth:`publisher` is
    undeclared when the service stops.
    """

    name: str
    instance: str
    version: str
    session: object
    keys: KeySpace
    args: argparse.Namespace
    log: logging.Logger
    stop_event: threading.Event
    _closers: list = field(default_factory=list)
    _subscriptions: list = field(default_factory=list)
    #: Counts of tracked inputs that were closed, by the name they are counted under.
    _retired: dict = field(default_factory=dict)
    _count_lock: threading.Lock = field(default_factory=threading.Lock)
    #: Callables listing runs in progress (:meth:`add_runs`).
    _run_sources: list = field(default_factory=list)

    @property
    def error_key(self) -> str:
        return self.keys.error(self.name)

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    def subscribe(self, key_expr: str, handler: Callable, expected: type | None = None, **kw):
        from common.transport import subscribe
        sub = subscribe(self.session, key_expr, handler, expected, error_key=self.error_key,
                        service=self.name, **kw)
        self._closers.append(sub.close)
        self._subscriptions.append(sub)
        return sub

    def subscribe_declared(self, decl, handlers: dict[str, Callable], *,
                           key_filters: dict[str, Callable] | None = None, **kw) -> None:
        """Subscribe to every input of ``decl`` (a :class:`common.declaration.ServiceDeclaration`)
        with ``handlers[port.key]``, decoding its declared message type: the declaration is
        the service's subscriptions. ``ValueError`` if the handlers and the declared inputs
        are not the same set of keys. ``key_filters[port.key]``, when given, is that input's
        ``key_filter`` (:func:`common.transport.subscribe`)."""
        from common.codec import MESSAGE_TYPES

        declared = {p.key for p in decl.inputs}
        if declared != set(handlers):
            raise ValueError(f"{decl.name}: expected handlers for the declared inputs "
                             f"{sorted(declared)}, got {sorted(handlers)}")
        filters = key_filters or {}
        for port in decl.inputs:
            extra = {"key_filter": filters[port.key]} if port.key in filters else {}
            self.subscribe(port.expr(self.keys), handlers[port.key],
                           MESSAGE_TYPES[port.message], **kw, **extra)

    def serve_declared(self, decl, key: str, handler: Callable, *, key_args: tuple = (),
                       **kw):
        """Serve the declared queryable ``key`` of ``decl`` with ``handler`` (request decoded
        as its declared message type); ``KeyError`` for a queryable ``decl`` does not declare.
        ``key_args`` are passed to the key method (e.g. a scanner's robot id)."""
        from common.codec import MESSAGE_TYPES

        port = next((p for p in decl.serves if p.key == key), None)
        if port is None:
            raise KeyError(f"{decl.name}: no queryable {key!r} declared; declared: "
                           f"{[p.key for p in decl.serves]}")
        expr = getattr(self.keys, port.key)(*key_args) if key_args else port.expr(self.keys)
        return self.serve(expr, handler, MESSAGE_TYPES[port.message], **kw)

    def input_counts(self) -> dict:
        """``{key_expr: {received, handled, rejected, failed}}`` of every input: the
        subscriptions of :meth:`subscribe`, the queryables of :meth:`serve` and whatever was
        :meth:`track`-ed (what the liveliness info reports)."""
        with self._count_lock:
            out = {name: dict(c) for name, c in self._retired.items()}
            subs = list(self._subscriptions)
        for sub in subs:
            name = getattr(sub, "count_as", None) or sub.key_expr
            total = out.setdefault(name, dict.fromkeys(sub.counts, 0))
            for k, v in dict(sub.counts).items():
                total[k] = total.get(k, 0) + v
        return out

    def track(self, sub, count_as: str | None = None):
        """Count ``sub`` (anything with ``key_expr`` and ``counts``) among the inputs, under
        ``count_as`` (default its key expression): e.g. per-run subscriptions (a planner's
        fused clouds), all counted under one wildcard key. Returns ``sub``."""
        sub.count_as = count_as or sub.key_expr  # read now: undeclared, it cannot be read
        sub.run_of = self.keys.run_of(sub.key_expr)  # a per-run subscription's run
        with self._count_lock:
            self._subscriptions.append(sub)
        return sub

    def add_runs(self, source: Callable[[], list]) -> None:
        """Also report ``source()`` among the current runs (e.g. the planner's runs in
        progress, whose inputs come through shared subscriptions)."""
        self._run_sources.append(source)

    def current_runs(self) -> list[str]:
        """The runs this service works on (``nbv status``): those it holds per-run
        subscriptions for (:meth:`track`) or an :meth:`add_runs` source lists, and those
        whose input arrived within :data:`common.transport.CURRENT_RUN_S`."""
        import time

        from common.transport import CURRENT_RUN_S

        with self._count_lock:
            subs = list(self._subscriptions)
        runs = {r for source in self._run_sources for r in source()}
        now_s = time.monotonic()
        for sub in subs:
            if getattr(sub, "run_of", None):
                runs.add(sub.run_of)
            last = (getattr(sub, "last", None) or {}).get("input")
            if last is not None and last[0] and now_s - last[1] <= CURRENT_RUN_S:
                runs.add(last[0])
        return sorted(runs)

    def params(self) -> dict:
        """The service's own flags as JSON values (``nbv status``), without the connection
        and logging flags every service shares."""
        skip = {"mode", "connect", "listen", "zenoh_config", "multicast_scouting", "cfg",
                "default_mode", "instance", "prefix", "log_level", "wait_router", "command"}
        out = {}
        for name, value in sorted(vars(self.args).items()):
            if name in skip or callable(value):
                continue
            if isinstance(value, (tuple, list)):
                value = [v if isinstance(v, (int, float, str, bool)) else str(v) for v in value]
            elif value is not None and not isinstance(value, (int, float, str, bool)):
                value = str(value)
            out[name] = value
        if "run_log" in out:  # the run-log root it writes to, not the flag's raw default
            from common.runlog import default_root
            root = default_root(out["run_log"])
            out["run_log"] = None if root is None else str(root)
        return out

    def untrack(self, sub) -> None:
        """Stop tracking ``sub``; its counts stay in the totals of its name."""
        with self._count_lock:
            if sub not in self._subscriptions:
                return
            self._subscriptions.remove(sub)
            total = self._retired.setdefault(getattr(sub, "count_as", None) or sub.key_expr,
                                             dict.fromkeys(sub.counts, 0))
            for k, v in dict(sub.counts).items():
                total[k] = total.get(k, 0) + v

    def serve(self, key: str, handler: Callable, expected: type | None = None, **kw):
        from common.transport import serve_queryable
        worker = serve_queryable(self.session, key, handler, expected, error_key=self.error_key,
                                 service=self.name, **kw)
        self._closers.append(worker.close)
        self._subscriptions.append(worker)
        return worker

    def serve_json(self, key: str, document: Callable[[], dict | bytes]):
        """A queryable on ``key`` answering every query with ``document()`` as JSON (a dict,
        or bytes already encoded); undeclared when the service stops."""
        import json

        import zenoh

        def answer(query) -> None:
            with query:
                doc = document()
                query.reply(key, doc if isinstance(doc, bytes) else json.dumps(doc).encode(),
                            encoding=zenoh.Encoding.APPLICATION_JSON)

        queryable = self.session.declare_queryable(key, answer)
        self._closers.append(queryable.undeclare)
        return queryable

    def on_close(self, closer: Callable[[], object]) -> None:
        """Call ``closer()`` when the service stops (in reverse order of registration)."""
        self._closers.append(closer)

    def publisher(self, key: str, msg_type: type | None = None):
        from common.transport import Publisher
        pub = Publisher(self.session, key, msg_type)
        self._closers.append(pub.close)
        return pub

    def publish(self, key: str, msg) -> None:
        from common.transport import publish
        publish(self.session, key, msg)

    def close(self) -> None:
        """Undeclare in reverse order; keep going if one fails (the session closes anyway)."""
        while self._closers:
            closer = self._closers.pop()
            try:
                closer()
            except Exception as exc:  # shutdown must reach session.close() regardless
                self.log.warning("while stopping: %s", exc)


def install_stop_handlers(stop: threading.Event, log: logging.Logger,
                          deadline_s: float = EXIT_DEADLINE_S) -> None:
    """SIGINT/SIGTERM set ``stop`` and arm a watchdog that forces the exit after ``deadline_s``."""

    def on_signal(signum, _frame):
        if stop.is_set():
            return
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()
        timer = threading.Timer(deadline_s, _force_exit, args=(log, deadline_s))
        timer.daemon = True
        timer.start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def _force_exit(log: logging.Logger, deadline_s: float) -> None:
    log.error("did not stop within %.1f s of the signal; forcing exit", deadline_s)
    logging.shutdown()
    os._exit(1)


def supervised_restarts(environ=None, log: logging.Logger | None = None) -> int:
    """How many times ``nbv up`` restarted this process: ``$NBV_RESTARTS``
    (:data:`common.config.RESTARTS_ENV`), ``0`` when unset; a value that is not a count >= 0
    is reported and counted as 0 (the service still starts)."""
    text = (os.environ if environ is None else environ).get(RESTARTS_ENV)
    if text is None:
        return 0
    try:
        n = int(text)
        if n < 0:
            raise ValueError
    except ValueError:
        if log is not None:
            log.warning("%s: expected a count >= 0, got %r; reporting 0 restarts",
                        RESTARTS_ENV, text)
        return 0
    return n


#: Runs a service keeps in memory at once (fusion's models, grasp's answers; ``--max-runs``).
MAX_RUNS = 16

SetupFn = Callable[[ServiceContext], "Callable[[ServiceContext], int | None] | None"]


def run(name: str, args: argparse.Namespace, setup: SetupFn | None = None, *,
        version: str | None = None) -> int:
    """Run a service until SIGINT/SIGTERM; return the exit code.

    Parameters
    ----------
    name : str
        Service name (liveliness key, error key, log lines).
    args : argparse.Namespace
        Parsed :func:`add_service_args` flags (plus the service's own).
    setup : callable(ctx), optional
        Declares the service's entities. It may return ``loop(ctx) -> int | None`` to run on
        the main thread instead of idling; the loop should return once ``ctx.stopping``.
    version : str, optional
        Reported in liveliness (default: the package version).
    """
    import zenoh

    from common.transport import TransportError, declare_alive, default_instance, open_session

    # Zenoh's own diagnostics (a refused link, a TLS handshake that failed) reach the user at
    # "error" unless RUST_LOG asks for more, as zenoh-python's examples do.
    zenoh.init_log_from_env_or("error")
    log = configure_logging(args.log_level, name)
    from common.trace import set_process_name
    set_process_name(name)  # this process's lines of $NBV_TRACE (common.trace)
    stop = threading.Event()
    install_stop_handlers(stop, log)
    version = version or package_version()
    try:
        keys = KeySpace(args.prefix)
        config = config_from_args(args)
        from common.exposure import warn_plaintext
        warn_plaintext(config, log, f"nbv {name}")
        with open_session(config, wait_router_s=getattr(args, "wait_router", None),
                          on_wait=log.warning, stop=stop.is_set) as session:
            ctx = ServiceContext(name, args.instance or default_instance(), version, session,
                                 keys, args, log, stop)
            try:
                loop = setup(ctx) if setup is not None else None
                # Declared once every subscription and queryable is: alive means serving, and
                # the token is withdrawn first on the way out.
                alive = declare_alive(session, name, ctx.instance, version, keys=keys,
                                      inputs=ctx.input_counts,
                                      restarts=supervised_restarts(log=log),
                                      params=ctx.params(), runs=ctx.current_runs)
                ctx._closers.append(alive.close)
                log.info("%s %s ready as %s (pid %d)%s", name, version, ctx.instance,
                         os.getpid(), f", restart {alive.info.restarts}"
                         if alive.info.restarts else "")
                if loop is not None:
                    rc = loop(ctx)
                else:
                    rc = 0
                    while not stop.wait(0.2):
                        pass
            finally:
                ctx.close()
    except ValueError as exc:  # a usage error: a bad flag or value
        log.error("%s", exc)
        return 2
    except TransportError as exc:  # a failure: no router, a link that could not be opened
        if stop.is_set():
            log.info("%s stopped before it was connected", name)
            return 0
        log.error("%s", exc)
        return 1
    log.info("%s stopped", name)
    return int(rc or 0)


def service_main(name: str, setup: SetupFn | None, *, add_args: Callable | None = None,
                 description: str | None = None, default_mode: str = DEFAULT_MODE,
                 include_mode: bool = True, version: str | None = None):
    """Build ``main(argv=None) -> int`` for a service (what ``nbv serve <name>`` calls)."""

    def main(argv: list[str] | None = None) -> int:
        parser = argparse.ArgumentParser(prog=f"nbv serve {name}", description=description)
        add_service_args(parser, default_mode=default_mode, include_mode=include_mode)
        if add_args is not None:
            add_args(parser)
        args = parser.parse_args(argv)
        return run(name, args, setup, version=version)

    main.__doc__ = f"Run the {name} service until SIGINT/SIGTERM; return the exit code."
    return main
