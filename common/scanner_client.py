"""The scanner's client side: ask a running scanner for its view sphere.

Lives in ``common`` so the planner service and ``nbv demo`` use it without importing the
scanner's service shell.
"""

from __future__ import annotations

from common.viewsphere import sphere_from_document

__all__ = ["fetch_views", "ViewsCache"]


def fetch_views(session, keys, timeout_s: float = 5.0, robot: str = ""):
    """Ask the scanner of ``robot`` (``""``: the default robot) for ``(object_name,
    ViewSphere)``.

    Raises
    ------
    common.transport.TransportError
        No scanner answered (``NoResponderError``), none in time (``RequestTimeoutError``),
        or the reply was not the JSON document.
    """
    from common.transport import TransportError, request_json

    key = keys.scanner_views(robot)
    doc = request_json(session, key, timeout_s,
                       f"scanner of robot {robot!r}" if robot else "scanner")
    try:
        return sphere_from_document(doc)
    except ValueError as exc:
        raise TransportError(f"{key}: the reply could not be used: "
                             f"{exc}") from exc


class ViewsCache:
    """:func:`fetch_views` asked once per scanner process rather than once per run.

    A scanner's object and view sphere are fixed for the life of its process, so the answer
    is kept per robot until a scanner's liveliness token (``<prefix>/alive/scanner/*``) comes
    or goes -- a scanner restarted, replaced or started for another robot -- and asked again
    after that. Saves the planner one query round trip at the start of every run
    (docs/deploy.md "Transport cost").

    An answer that was in flight while a token changed is not kept (a generation count), so
    a restart can never leave the views of the process it replaced behind.
    """

    def __init__(self, session, keys):
        import threading

        self.session, self.keys = session, keys
        self._lock = threading.Lock()
        self._views: dict[str, tuple] = {}
        self.generation = 0
        self.fetches = 0  # queries sent (for tests)
        self._sub = session.liveliness().declare_subscriber(keys.alive_all("scanner"),
                                                            self._changed)

    def _changed(self, sample) -> None:  # zenoh's thread: bookkeeping only
        with self._lock:
            self._views.clear()
            self.generation += 1

    def get(self, timeout_s: float = 5.0, robot: str = ""):
        """``(object_name, ViewSphere)`` of ``robot``'s scanner (:func:`fetch_views`)."""
        with self._lock:
            hit, generation = self._views.get(robot), self.generation
        if hit is not None:
            return hit
        value = fetch_views(self.session, self.keys, timeout_s, robot)
        with self._lock:
            self.fetches += 1
            if self.generation == generation:
                self._views[robot] = value
        return value

    def close(self) -> None:
        self._sub.undeclare()
