"""Thin helpers over zenoh: sessions, typed publish/subscribe, request/reply, liveliness.

Every payload is a :mod:`common.messages` object encoded by :func:`common.codec.encode`.
Inputs are decoded and validated on arrival; a bad one is answered (``reply_err``) or reported
(an ``ErrorReport`` on the service's error key), never silently dropped, and never stops the
service. Subscribers and queryables hand their samples to one worker thread through a bounded
FIFO, so slow handlers (ICP, ray casting) never run on zenoh's network threads and a full
queue pushes back on the sender instead of losing what was already accepted.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import dataclass

from common.codec import DecodeError, decode, encode
from common.keys import KeySpace, check_chunk
from common.messages import ErrorReport, now
from common.trace import event as _trace
from common.zenoh_config import zenoh_error_text

__all__ = [
    "TransportError", "NoRouterError", "Declined", "RemoteError", "RequestTimeoutError",
    "NoResponderError",
    "ServiceUnavailableError", "QoS", "qos_for", "open_session", "wait_connected",
    "Publisher", "publish", "Subscription", "Dispatcher", "subscribe", "serve_queryable",
    "request",
    "new_counts", "decode_sample",
    "request_json",
    "AliveInfo", "AliveHandle", "CURRENT_RUN_S", "declare_alive", "list_alive", "wait_for",
    "AliveWatch", "default_instance",
]

log = logging.getLogger("nbv.transport")

MSGPACK = "application/msgpack"
#: zenoh's own ``reply_err`` text when a query times out before every queryable answered.
_ZENOH_TIMEOUT_TEXT = "Timeout"


class TransportError(RuntimeError):
    """A zenoh operation failed; the text names the key and what went wrong."""


class NoRouterError(TransportError):
    """No router (or peer) reachable at the connect endpoints within the wait."""

    def __init__(self, endpoints: list[str], waited_s: float, detail: str = ""):
        waited = (f"within {waited_s:g} s" if waited_s > 0 else "(not waiting: --wait-router 0)")
        super().__init__(f"expected a router at {endpoints}, none reachable {waited}"
                         f"{': ' + detail if detail else ''} (start one with `nbv router` or "
                         f"`nbv up`, or point --connect at it; --wait-router S waits longer)")
        self.endpoints, self.waited_s = endpoints, waited_s


class Declined(Exception):
    """Raised by a :func:`serve_queryable` handler to leave the query to another member of
    its pool (:mod:`common.pool`): no reply is sent and the query is not counted."""


class RemoteError(TransportError):
    """The remote queryable answered with an error; ``text`` is its message."""

    def __init__(self, key: str, text: str):
        super().__init__(f"{key}: the service replied with an error: {text}")
        self.key, self.text = key, text


class RequestTimeoutError(TransportError, TimeoutError):
    """No reply within the timeout."""

    def __init__(self, key: str, timeout_s: float):
        super().__init__(f"{key}: no reply within the {timeout_s:g} s timeout "
                         "(the service is busy or stuck)")
        self.key, self.timeout_s = key, timeout_s


class NoResponderError(TransportError):
    """No queryable matched the key."""

    def __init__(self, key: str):
        super().__init__(f"{key}: no queryable answered: expected a running service serving "
                         "this key (check `nbv status`)")
        self.key = key


class ServiceUnavailableError(TransportError, TimeoutError):
    """:func:`wait_for` timed out; ``missing`` lists the services that never appeared."""

    def __init__(self, missing: list[str], present: list[str], timeout_s: float):
        super().__init__(f"expected service(s) {', '.join(missing)} to be alive within "
                         f"{timeout_s:g} s; alive: {', '.join(present) or 'none'}")
        self.missing, self.present = missing, present


# -- quality of service ---------------------------------------------------------------------
@dataclass(frozen=True)
class QoS:
    """Delivery settings: ``congestion`` is ``"block"`` or ``"drop"``; ``priority`` a zenoh
    ``Priority`` name in lower case."""

    congestion: str = "block"
    reliable: bool = True
    priority: str = "data"

    def zenoh_kwargs(self) -> dict:
        import zenoh
        return {"congestion_control": getattr(zenoh.CongestionControl, self.congestion.upper()),
                "priority": getattr(zenoh.Priority, self.priority.upper())}


#: Point clouds and state messages block rather than drop (a lost scan or decision stalls a
#: run); error reports drop, so a flood of bad input can never stall the service reporting it.
_QOS = {"ErrorReport": QoS("drop", True, "data_low")}
_DEFAULT_QOS = QoS()


def qos_for(msg_type) -> QoS:
    """QoS for a message class, instance or class name (``None``: the default)."""
    if msg_type is None:
        return _DEFAULT_QOS
    name = msg_type if isinstance(msg_type, str) else (
        msg_type.__name__ if isinstance(msg_type, type) else type(msg_type).__name__)
    return _QOS.get(name, _DEFAULT_QOS)


def _encoding(type_name: str):
    import zenoh
    return zenoh.Encoding(MSGPACK).with_schema(type_name)


# -- sessions -------------------------------------------------------------------------------
def _endpoints(config, what: str) -> list[str]:
    value = json.loads(config.get_json(f"{what}/endpoints"))
    if isinstance(value, dict):  # zenoh's per-mode default
        return [e for per_mode in value.values() for e in per_mode]
    return list(value or [])


#: zenoh's text when a client could not reach any of its connect endpoints.
_NO_ROUTER_TEXT = "Unable to connect"
#: Seconds between two attempts to reach the router while waiting for it.
ROUTER_RETRY_S = 0.25


@contextmanager
def open_session(config, *, wait_connected_s: float | None = None,
                 wait_router_s: float | None = None, on_wait: Callable[[str], None] | None = None,
                 stop: Callable[[], bool] | None = None):
    """Open a zenoh session for the ``with`` block and close it after.

    Parameters
    ----------
    config : zenoh.Config
    wait_connected_s : float, optional
        Also wait this long (seconds) for a link to a router or peer; ``TransportError``
        naming the connect endpoints if none comes up.
    wait_router_s : float, optional
        A client that finds no router at its connect endpoints tries again (every
        :data:`ROUTER_RETRY_S`) for this long before :class:`NoRouterError` (``None``: fail at
        once, as zenoh does). ``on_wait(text)`` is called once when the waiting starts;
        ``stop()`` returning true ends the wait with :class:`NoRouterError` at once.
    """
    import zenoh

    deadline = None if wait_router_s is None else time.monotonic() + max(0.0, wait_router_s)
    waited = False
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as exc:
            text = zenoh_error_text(exc)
            if _NO_ROUTER_TEXT not in text:
                raise TransportError(f"could not open a zenoh session (listen "
                                     f"{_endpoints(config, 'listen')}, connect "
                                     f"{_endpoints(config, 'connect')}): {text}") from exc
            if deadline is None or time.monotonic() >= deadline or (stop and stop()):
                raise NoRouterError(_endpoints(config, "connect"), wait_router_s or 0.0,
                                    "stopped while waiting" if stop and stop() else "") \
                    from exc
            if not waited and on_wait is not None:
                on_wait(f"no router at {_endpoints(config, 'connect')} yet; waiting up to "
                        f"{wait_router_s:g} s for one (--wait-router)")
            waited = True
            time.sleep(min(ROUTER_RETRY_S, max(0.0, deadline - time.monotonic())))
    try:
        if wait_connected_s is not None and not wait_connected(session, wait_connected_s):
            raise TransportError(f"expected a router or peer at {_endpoints(config, 'connect')}, "
                                 f"none reachable within {wait_connected_s:g} s")
        if waited:
            log.info("connected to the router at %s", _endpoints(config, "connect"))
        yield session
    finally:
        session.close()


def wait_connected(session, timeout_s: float) -> bool:
    """Whether the session has a router or peer link within ``timeout_s`` seconds."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if info.routers_zid() or info.peers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


# -- publish --------------------------------------------------------------------------------
class Publisher:
    """A declared zenoh publisher on one concrete key that encodes messages.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Concrete key (no wildcards).
    msg_type : message class, optional
        When given, :meth:`put` refuses other types and the QoS is chosen for it.
    qos : QoS, optional
        Overrides :func:`qos_for`.
    """

    def __init__(self, session, key: str, msg_type: type | None = None, qos: QoS | None = None):
        import zenoh

        self.key, self.msg_type = key, msg_type
        qos = qos or qos_for(msg_type)
        kwargs = qos.zenoh_kwargs()
        if msg_type is not None:
            kwargs["encoding"] = _encoding(msg_type.__name__)
        reliability = zenoh.Reliability.RELIABLE if qos.reliable else zenoh.Reliability.BEST_EFFORT
        self._pub = session.declare_publisher(key, reliability=reliability, **kwargs)

    def put(self, msg) -> None:
        if self.msg_type is not None and not isinstance(msg, self.msg_type):
            raise TypeError(f"publisher on {self.key}: expected a {self.msg_type.__name__}, "
                            f"got {type(msg).__name__}")
        self._pub.put(encode(msg), encoding=_encoding(type(msg).__name__))

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def publish(session, key: str, msg, *, remote_only: bool = False) -> None:
    """Encode and put one message on a concrete key with its QoS (reliable, the put default).

    ``remote_only``: not delivered to the session's own subscribers. Error reports are sent so:
    a worker that reports onto a key it also reads (the recorder's ``nbv/**``, the planner's
    ``nbv/*/error``) would otherwise wait on its own full queue, which only it drains.
    """
    import zenoh

    kwargs = qos_for(msg).zenoh_kwargs()
    if remote_only:
        kwargs["allowed_destination"] = zenoh.Locality.REMOTE
    _trace("pub.enc", key)
    data = encode(msg)
    session.put(key, data, encoding=_encoding(type(msg).__name__), **kwargs)
    _trace("pub.done", key)


def _report(session, error_key: str | None, service: str, key: str, text: str,
            outcome: str = "failed", msg=None) -> None:
    log.warning("%s: %s", key, text)
    if error_key is None:
        return
    try:
        publish(session, error_key, ErrorReport(service=service, key=key, error=text,
                                                stamp=now(), outcome=outcome,
                                                views=_views_of(msg)), remote_only=True)
    except Exception as exc:  # reporting must never take the receiving loop down with it
        log.error("could not publish an ErrorReport on %s: %s", error_key, exc)


def _views_of(msg) -> list[int]:
    """The view id(s) a decoded input is about (``[]`` for none or an undecoded sample)."""
    views = getattr(msg, "views", None)
    if isinstance(views, (list, tuple)) and all(isinstance(v, int) for v in views):
        return [int(v) for v in views]
    view_id = getattr(msg, "view_id", None)
    return [int(view_id)] if isinstance(view_id, int) else []


def decode_sample(payload_bytes: bytes, expected):
    """:func:`decode`, with anything but a ``DecodeError`` turned into one: a codec bug on an
    outside payload must still be counted and reported, never escape the worker."""
    try:
        return decode(payload_bytes, expected)
    except DecodeError:
        raise
    except Exception as exc:  # noqa: BLE001 - the codec must not crash on outside bytes
        raise DecodeError(f"payload: expected a message, got one the codec failed on "
                          f"({type(exc).__name__}: {exc})") from exc


def new_counts() -> dict:
    """``{received, handled, rejected, failed}``, all zero (see :class:`Subscription`)."""
    return {"received": 0, "handled": 0, "rejected": 0, "failed": 0}


# -- workers --------------------------------------------------------------------------------
class Dispatcher:
    """One thread that handles the samples of several subscriptions, in arrival order.

    :func:`subscribe` gives every subscription a thread of its own; starting one waits until
    the new thread has run, 0.2-6 ms on a loaded host. Several subscriptions can share one
    dispatcher instead, started once (the planner: its inputs for all its runs, and a model
    strategy's per-run clouds). Back-pressure as with a FIFO channel: when ``capacity``
    samples wait, zenoh's thread waits to hand over the next.
    """

    def __init__(self, name: str, capacity: int = 256):
        import queue

        self._queue: queue.Queue = queue.Queue(capacity)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, process: Callable, item) -> None:
        if not self._closed:  # closed: nobody would take it, and zenoh must never wait on us
            self._queue.put((process, item))

    def _run(self) -> None:
        while True:
            process, item = self._queue.get()
            if process is None:
                return
            try:
                process(item)
            except Exception:  # last guard: one bad item must not end the loop
                log.exception("%s: unexpected error while handling an input", self._thread.name)

    def close(self, timeout_s: float = 0.5) -> None:
        """Handle what is queued, then stop (up to ``timeout_s``); later samples are dropped."""
        self._closed = True
        try:
            self._queue.put((None, None), timeout=timeout_s)
        except Exception:  # full: the thread is busy; it is a daemon and dies with us
            return
        self._thread.join(timeout_s)


class _Worker:
    """Drains a zenoh entity declared with a FIFO channel on one thread (or, declared with a
    callback, hands its items to a shared :class:`Dispatcher`)."""

    def __init__(self, entity, process: Callable, name: str, dispatched: bool = False):
        self._entity, self._process = entity, process
        self._thread = None
        if not dispatched:
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    def _run(self) -> None:
        for item in self._entity.handler:
            try:
                self._process(item)
            except Exception:  # last guard: one bad item must not end the loop
                log.exception("%s: unexpected error while handling an input", self._thread.name)

    @property
    def key_expr(self) -> str:
        return str(self._entity.key_expr)

    def close(self, timeout_s: float = 0.5) -> None:
        """Undeclare, then let the worker finish what was already queued (up to ``timeout_s``;
        a dispatcher's queue is its own)."""
        self._entity.undeclare()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Subscription(_Worker):
    """Returned by :func:`subscribe`; :meth:`close` undeclares it.

    ``counts`` tallies the samples taken from zenoh: ``received`` = ``handled`` + ``rejected``
    (undecodable or of the wrong type) + ``failed`` (the handler raised), once each is done;
    ``last["input"]``: ``(run id or None, time.monotonic())`` of the last decoded sample.
    """

    counts: dict
    last: dict


def subscribe(session, key_expr: str, handler: Callable, expected: type | None = None, *,
              error_key: str | None = None, service: str = "nbv",
              capacity: int = 64, with_key: bool = False,
              key_filter: Callable[[str], bool] | None = None,
              dispatcher: Dispatcher | None = None) -> Subscription:
    """Subscribe with decoding: ``handler(msg)`` runs on one worker thread, in arrival order.

    Parameters
    ----------
    key_expr : str
        Key or wildcard, e.g. ``keys.scans()``.
    handler : callable(msg) -> None
    expected : message class, optional
        Other types are reported, not handed over.
    error_key, service : str
        Where and as whom to publish an ``ErrorReport`` for an undecodable sample or a handler
        failure (``None``: log only).
    capacity : int
        Samples queued before zenoh is made to wait.
    with_key : bool
        Call ``handler(msg, key)`` with the sample's key (e.g. the run of a wildcard).
    key_filter : callable(key) -> bool, optional
        Samples whose key it refuses are dropped before decoding and not counted: a pool
        worker skips the runs it does not own (``common.pool``) at the cost of a key test.
    dispatcher : Dispatcher, optional
        Handle the samples on this shared thread instead of a new one (``capacity`` is then
        the dispatcher's).
    """
    import zenoh

    # Counted by the receiving process itself, so a sender can prove nothing was dropped.
    counts = new_counts()
    last: dict = {"input": None}  # (run id, monotonic time) of the last decoded input

    def process(sample) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            return
        if key_filter is not None and not key_filter(key):
            return
        _trace("sub.recv", key)
        try:
            msg = decode_sample(sample.payload.to_bytes(), expected)
            _trace("sub.decoded", key)
        except DecodeError as exc:
            _count(counts, "rejected")
            _report(session, error_key, service, key, f"rejected a sample: {exc}", "rejected")
            return
        last["input"] = (_run_of_input(msg), time.monotonic())
        try:
            handler(msg, key) if with_key else handler(msg)
        except Exception as exc:  # a handler bug on one input must not kill the subscription
            _count(counts, "failed")
            log.exception("%s: handler failed", key)
            _report(session, error_key, service, key,
                    f"handler failed on a {type(msg).__name__}: {type(exc).__name__}: {exc}",
                    "failed", msg)
            return
        _trace("sub.handled", key)
        _count(counts, "handled")

    if dispatcher is None:
        sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        subscription = Subscription(sub, process, f"sub {key_expr}")
    else:
        sub = session.declare_subscriber(key_expr,
                                         lambda sample: dispatcher.put(process, sample))
        subscription = Subscription(sub, process, f"sub {key_expr}", dispatched=True)
    subscription.counts, subscription.last = counts, last
    return subscription


def _run_of_input(msg) -> str | None:
    """The run an input is about (its ``run_id``), for ``nbv status``'s current runs."""
    run_id = getattr(msg, "run_id", None)
    return run_id if isinstance(run_id, str) and run_id else None


def _count(counts: dict, outcome: str) -> None:
    # Only the worker thread writes; readers (the liveliness info) see whole ints.
    counts[outcome] += 1
    counts["received"] += 1


def serve_queryable(session, key: str, handler: Callable, expected: type | None = None, *,
                    error_key: str | None = None, service: str = "nbv",
                    capacity: int = 16) -> _Worker:
    """Answer queries on ``key`` with ``handler(request_msg) -> reply_msg``.

    Every query gets exactly one answer: the encoded reply, or ``reply_err`` with a text that
    names the service, the key, what was expected and what arrived (bad payload, handler
    exception, invalid reply). Bad and refused requests are also reported on ``error_key``.
    The returned worker's ``counts`` tally the queries like :class:`Subscription`'s samples.
    """
    import zenoh

    who = f"{service} on {key}"
    counts = new_counts()
    last: dict = {"input": None}  # (run id, monotonic time) of the last decoded request

    def process(query) -> None:
        _trace("q.recv", key)
        with query:
            payload = query.payload
            if payload is None:
                want = expected.__name__ if expected else "message"
                text = f"{who}: expected a {want} payload, got no payload"
                _count(counts, "rejected")
                _report(session, error_key, service, key, text, "rejected")
                query.reply_err(text, encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            try:
                msg = decode_sample(payload.to_bytes(), expected)
            except DecodeError as exc:
                text = f"{who}: rejected the request: {exc}"
                _count(counts, "rejected")
                _report(session, error_key, service, key, text, "rejected")
                query.reply_err(text, encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            last["input"] = (_run_of_input(msg), time.monotonic())
            try:
                reply = handler(msg)
                data = encode(reply)
            except Declined:
                return  # another pool member answers
            except Exception as exc:  # the caller must hear why, not wait for a timeout
                text = f"{who}: failed on a {type(msg).__name__}: {type(exc).__name__}: {exc}"
                _count(counts, "failed")
                log.exception("%s: handler failed", who)
                _report(session, error_key, service, key, text, "failed", msg)
                query.reply_err(text, encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            _trace("q.reply", key)
            query.reply(key, data, encoding=_encoding(type(reply).__name__))
            _trace("q.replied", key)
            _count(counts, "handled")

    queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity))
    worker = _Worker(queryable, process, f"queryable {key}")
    worker.counts, worker.last = counts, last
    return worker


def _text(zbytes) -> str:
    raw = zbytes.to_bytes()
    return raw.decode("utf-8", errors="replace")


def request(session, key: str, msg, expected: type | None = None, timeout_s: float = 10.0):
    """Send ``msg`` to the queryable on ``key`` and return its decoded reply.

    Parameters
    ----------
    msg : message or bytes
        Bytes are sent unchanged (for tools and tests that send raw payloads).
    expected : message class, optional
        The reply must be of this type.
    timeout_s : float
        Seconds to wait for the reply.

    Raises
    ------
    RequestTimeoutError
        No reply within ``timeout_s`` (also a ``TimeoutError``).
    RemoteError
        The service answered with an error; its text is kept.
    NoResponderError
        No queryable serves ``key``.
    TransportError
        The reply could not be decoded as ``expected``.
    """
    import zenoh

    if isinstance(msg, (bytes, bytearray)):
        payload, encoding = bytes(msg), zenoh.Encoding.APPLICATION_OCTET_STREAM
    else:
        payload, encoding = encode(msg), _encoding(type(msg).__name__)
    errors = []
    _trace("req.send", key)
    replies = session.get(key, payload=payload, encoding=encoding, timeout=timeout_s,
                          **qos_for(msg).zenoh_kwargs())
    for reply in replies:
        if reply.ok is not None:
            _trace("req.reply", key)
            try:
                return decode(reply.ok.payload.to_bytes(), expected)
            except DecodeError as exc:
                raise TransportError(f"{key}: the reply could not be used: {exc}") from exc
        errors.append(_text(reply.err.payload))
    remote = [e for e in errors if e != _ZENOH_TIMEOUT_TEXT]
    if remote:
        raise RemoteError(key, remote[0])
    if errors:
        raise RequestTimeoutError(key, timeout_s)
    raise NoResponderError(key)


def request_json(session, key: str, timeout_s: float, what: str):
    """Query ``key`` (no payload) and return its JSON reply, decoded.

    ``what`` names the answering service in errors. Raises ``TransportError`` for an error
    reply or a reply that is not JSON, ``RequestTimeoutError`` when none came in time, and
    ``NoResponderError`` when nobody serves ``key``.
    """
    import json

    errors = []
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            errors.append(_text(reply.err.payload))
            continue
        try:
            return json.loads(reply.ok.payload.to_bytes())
        except ValueError as exc:
            raise TransportError(f"{key}: expected a JSON reply from the {what}, got "
                                 f"{exc}") from exc
    if errors and errors != ["Timeout"]:
        raise TransportError(f"{key}: the {what} replied with an error: {errors[0]}")
    if errors:
        raise RequestTimeoutError(key, timeout_s)
    raise NoResponderError(key)


# -- liveliness -----------------------------------------------------------------------------
#: Seconds after its last input during which a run counts as one a service is working on.
CURRENT_RUN_S = 10.0

@dataclass(frozen=True)
class AliveInfo:
    """One live service instance, from its liveliness token and info queryable."""

    service: str
    instance: str
    key: str
    version: str = "?"
    pid: int | None = None
    host: str = "?"
    started: float | None = None
    #: ``{key_expr: {received, handled, rejected, failed}}`` of the service's subscriptions
    #: when it was asked (``None``: it does not say).
    inputs: dict | None = None
    #: How many times its supervisor (``nbv up``) restarted it; ``0`` for a process started by
    #: hand, ``None`` when it does not say (an older version, or no info reply).
    restarts: int | None = None
    #: The parameters it was started with: its own flags, without the connection flags
    #: (``None``: it does not say).
    params: dict | None = None
    #: The runs it is working on: those it holds per-run subscriptions for (the planner), or
    #: whose input arrived within :data:`CURRENT_RUN_S` (``None``: it does not say).
    runs: list | None = None

    def as_dict(self) -> dict:
        return {"service": self.service, "instance": self.instance, "key": self.key,
                "version": self.version, "pid": self.pid, "host": self.host,
                "started": self.started, "inputs": self.inputs, "restarts": self.restarts,
                "params": self.params, "runs": self.runs}


class AliveHandle:
    """The token and info queryable of :func:`declare_alive`; :meth:`close` withdraws both."""

    def __init__(self, token, queryable, info: AliveInfo):
        self._token, self._queryable, self.info = token, queryable, info

    def close(self) -> None:
        self._token.undeclare()  # the reverse of declaring: token gone before its details
        self._queryable.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def default_instance() -> str:
    """``<host>-<pid>``, reduced to characters a key chunk allows."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    return f"{host or 'host'}-{os.getpid()}"


def declare_alive(session, service: str, instance: str | None = None, version: str = "?", *,
                  keys: KeySpace | None = None, inputs: Callable[[], dict] | None = None,
                  restarts: int = 0, params: dict | None = None,
                  runs: Callable[[], list] | None = None) -> AliveHandle:
    """Declare the liveliness token ``<prefix>/alive/<service>/<instance>``.

    Liveliness tokens carry no payload, so a queryable on the same key answers with the
    instance's details as JSON: ``{service, instance, key, version, pid, host, started,
    inputs, restarts, params, runs}``; ``inputs()`` and ``runs()``, when given, are called for
    each answer (e.g. the subscriptions' :attr:`Subscription.counts`, the current runs);
    ``restarts``: how many times a supervisor restarted this process
    (:func:`common.service.supervised_restarts`); ``params``: its parameters (JSON values).
    """
    import zenoh

    keys = keys or KeySpace()
    instance = check_chunk(instance or default_instance(), "instance")
    key = keys.alive(service, instance)
    info = AliveInfo(service, instance, key, str(version), os.getpid(), socket.gethostname(),
                     time.time(), restarts=int(restarts), params=params)

    def answer(query) -> None:
        doc = info.as_dict()
        if inputs is not None:
            doc["inputs"] = inputs()
        if runs is not None:
            doc["runs"] = runs()
        with query:
            query.reply(key, json.dumps(doc).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)

    # The details queryable first: whoever sees the token can already ask who it is.
    queryable = session.declare_queryable(key, answer)
    token = session.liveliness().declare_token(key)
    return AliveHandle(token, queryable, info)


def list_alive(session, timeout_s: float = 1.0, *, keys: KeySpace | None = None) -> list[AliveInfo]:
    """Every live instance (by liveliness token), with the details its info queryable gives."""
    keys = keys or KeySpace()
    pattern = keys.alive_all()
    live = {str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=timeout_s)
            if r.ok is not None}
    details = {}
    if live:
        for reply in session.get(pattern, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                details[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                log.warning("%s: info reply is not JSON", reply.ok.key_expr)
    out = []
    for key in sorted(live):
        try:
            service, instance = keys.parse_alive(key)
        except ValueError:
            continue
        d = details.get(key, {})
        restarts, params, runs = d.get("restarts"), d.get("params"), d.get("runs")
        out.append(AliveInfo(service, instance, key, str(d.get("version", "?")), d.get("pid"),
                             str(d.get("host", "?")), d.get("started"), d.get("inputs"),
                             restarts if isinstance(restarts, int) else None,
                             params if isinstance(params, dict) else None,
                             runs if isinstance(runs, list) else None))
    return out


class AliveWatch:
    """Which services have a live instance, kept current by one liveliness subscriber
    (``history``: tokens declared before it are reported too), so "is X up?" costs no query.

    :func:`wait_for` asks the router and every instance's info queryable each time (a few ms
    and a wake-up of every service); a service that checks before every piece of work (the
    planner's ``--require``, once per run) watches instead.
    """

    def __init__(self, session, keys: KeySpace | None = None):
        self.keys = keys or KeySpace()
        self._cond = threading.Condition()
        self._alive: dict[str, set[str]] = {}
        self._sub = session.liveliness().declare_subscriber(self.keys.alive_all(), self._on,
                                                            history=True)

    def _on(self, sample) -> None:  # zenoh's thread: bookkeeping only
        import zenoh

        try:
            service, instance = self.keys.parse_alive(str(sample.key_expr))
        except ValueError:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.setdefault(service, set()).add(instance)
            else:
                self._alive.get(service, set()).discard(instance)
            self._cond.notify_all()

    def services(self) -> list[str]:
        """Services with at least one live instance, sorted."""
        with self._cond:
            return sorted(s for s, inst in self._alive.items() if inst)

    def wait(self, services: Iterable[str], timeout_s: float = 10.0) -> None:
        """Return once every named service has a live instance; else, after ``timeout_s``,
        :class:`ServiceUnavailableError` naming the missing ones (as :func:`wait_for`)."""
        wanted = list(dict.fromkeys(services))
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                missing = [s for s in wanted if not self._alive.get(s)]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    present = sorted(s for s, inst in self._alive.items() if inst)
                    raise ServiceUnavailableError(missing, present, timeout_s)
                self._cond.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


def wait_for(session, services: Iterable[str], timeout_s: float = 10.0, *,
             keys: KeySpace | None = None) -> list[AliveInfo]:
    """Wait until every named service has a live instance; return what is alive then.

    Raises
    ------
    ServiceUnavailableError
        Naming the services still missing after ``timeout_s`` seconds.
    """
    wanted = list(dict.fromkeys(services))
    deadline = time.monotonic() + timeout_s
    while True:
        alive = list_alive(session, timeout_s=max(0.05, min(1.0, deadline - time.monotonic())),
                           keys=keys)
        present = sorted({a.service for a in alive})
        missing = [s for s in wanted if s not in present]
        if not missing:
            return alive
        if time.monotonic() >= deadline:
            raise ServiceUnavailableError(missing, present, timeout_s)
        time.sleep(0.05)
