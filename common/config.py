"""The deployment config read by ``nbv up``: router endpoint, supervisor limits, services.

The embedded default is ``common/default_config.toml``; a user file is merged over it table by
table, so it need only hold what changes. Unknown keys and wrong types are errors that name the
key, what was expected and what arrived -- a typo must not silently start the wrong thing.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from common.keys import KeySpace, check_chunk
from common.zenoh_config import check_endpoint

__all__ = ["NbvConfig", "RouterSpec", "SupervisorSpec", "ServiceSpec", "RESTART_POLICIES",
           "RESTARTS_ENV", "load_config", "default_config_text", "merge"]

#: The environment variable in which ``nbv up`` tells each child how many times it has been
#: restarted (``0`` at the first start); the child reports it in its liveliness info.
RESTARTS_ENV = "NBV_RESTARTS"

#: What ``nbv up`` does when a child exits on its own: ``on-failure`` restarts it (non-zero
#: exit code or killed by a signal) with backoff, ``never`` stops every child (exit 1).
RESTART_POLICIES = ("on-failure", "never")


@dataclass(frozen=True)
class RouterSpec:
    """The router ``nbv up`` starts (or finds, when ``start`` is false)."""

    endpoint: str = "tcp/127.0.0.1:7447"
    start: bool = True
    args: tuple[str, ...] = ()
    #: ``None``: ``supervisor.restart``.
    restart: str | None = None


@dataclass(frozen=True)
class SupervisorSpec:
    """Shutdown grace (seconds), start-up wait (seconds), the children's entry module and the
    restart policy: a child that fails is restarted after ``restart_delay_s``, doubled for each
    restart of it within the last ``restart_window_s`` (at most ``restart_delay_max_s``); one
    that would need more than ``restart_max`` restarts in that window stops everything."""

    grace_s: float = 1.5
    ready_timeout_s: float = 15.0
    entry_module: str = "services.cli"
    restart: str = "on-failure"
    restart_max: int = 5
    restart_window_s: float = 60.0
    restart_delay_s: float = 0.1
    restart_delay_max_s: float = 5.0
    #: Compute threads of each child (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``,
    #: ``MKL_NUM_THREADS``; a variable already set in the environment wins); 0: the
    #: libraries' defaults (one thread per core in each process). One keeps the processes of
    #: one host from spinning on each other's cores: docs/deploy.md, "Transport cost".
    threads: int = 1


@dataclass(frozen=True)
class ServiceSpec:
    """One service: started by a bare ``nbv up`` when ``enabled``; ``args`` go to ``serve``."""

    name: str
    enabled: bool = True
    args: tuple[str, ...] = ()
    #: ``None``: ``supervisor.restart``.
    restart: str | None = None


@dataclass(frozen=True)
class NbvConfig:
    prefix: str = "nbv"
    router: RouterSpec = field(default_factory=RouterSpec)
    supervisor: SupervisorSpec = field(default_factory=SupervisorSpec)
    services: dict[str, ServiceSpec] = field(default_factory=dict)

    @property
    def enabled_services(self) -> list[str]:
        return [name for name, spec in self.services.items() if spec.enabled]

    def restart_policy(self, child: str) -> str:
        """The restart policy of the child ``child`` (``"router"`` or a service name)."""
        own = self.router.restart if child == "router" else getattr(
            self.services.get(child), "restart", None)
        return own or self.supervisor.restart


def default_config_text() -> str:
    """The embedded default config (TOML)."""
    return resources.files("common").joinpath("default_config.toml").read_text("utf-8")


def merge(base: dict, over: dict) -> dict:
    """Recursive merge: tables merge key by key, every other value in ``over`` replaces."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None = None) -> NbvConfig:
    """The default config, with the TOML file at ``path`` (if any) merged over it.

    Raises
    ------
    ValueError
        Missing or malformed file, unknown key, or a value of the wrong type.
    """
    data = tomllib.loads(default_config_text())
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"nbv config: expected a TOML file, got {str(p)!r} (not found)")
        try:
            user = tomllib.loads(p.read_text("utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"nbv config {str(p)!r}: expected TOML, {exc}") from exc
        data = merge(data, user)
    return _from_dict(data)


def _take(table: dict, where: str, spec: dict) -> dict:
    """Check ``table`` against ``spec`` ({key: type or tuple of types}) and return it."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(spec))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(spec)}")
    for key, value in table.items():
        want = spec[key] if isinstance(spec[key], tuple) else (spec[key],)
        # bool is an int to Python, but `grace_s = true` is a typo, not one second.
        if not isinstance(value, want) or (isinstance(value, bool) and bool not in want):
            names = " or ".join(t.__name__ for t in want)
            raise ValueError(f"{where}.{key}: expected {names}, got {type(value).__name__} "
                             f"{value!r}")
        if isinstance(value, list) and not all(isinstance(v, str) for v in value):
            raise ValueError(f"{where}.{key}: expected a list of strings, got {value!r}")
    return table


def _from_dict(data: dict) -> NbvConfig:
    top = _take(data, "config", {"prefix": str, "router": dict, "supervisor": dict,
                                 "services": dict})
    prefix = top.get("prefix", "nbv")
    KeySpace(prefix)  # validates
    r = _take(top.get("router", {}), "router", {"endpoint": str, "start": bool, "args": list,
                                                "restart": str})
    router = RouterSpec(endpoint=check_endpoint(r.get("endpoint", RouterSpec.endpoint)),
                        start=r.get("start", True), args=tuple(r.get("args", ())),
                        restart=_policy(r.get("restart"), "router.restart"))
    seconds = (int, float)
    s = _take(top.get("supervisor", {}), "supervisor",
              {"grace_s": seconds, "ready_timeout_s": seconds, "entry_module": str,
               "restart": str, "restart_max": int, "restart_window_s": seconds,
               "restart_delay_s": seconds, "restart_delay_max_s": seconds, "threads": int})
    d = SupervisorSpec()
    supervisor = SupervisorSpec(
        grace_s=float(s.get("grace_s", d.grace_s)),
        ready_timeout_s=float(s.get("ready_timeout_s", d.ready_timeout_s)),
        entry_module=s.get("entry_module", d.entry_module),
        restart=_policy(s.get("restart", d.restart), "supervisor.restart"),
        restart_max=s.get("restart_max", d.restart_max),
        restart_window_s=float(s.get("restart_window_s", d.restart_window_s)),
        restart_delay_s=float(s.get("restart_delay_s", d.restart_delay_s)),
        restart_delay_max_s=float(s.get("restart_delay_max_s", d.restart_delay_max_s)),
        threads=s.get("threads", d.threads))
    if not 0.0 < supervisor.grace_s <= 10.0:
        raise ValueError(f"supervisor.grace_s: expected seconds in (0, 10], "
                         f"got {supervisor.grace_s}")
    if supervisor.ready_timeout_s <= 0.0:
        raise ValueError(f"supervisor.ready_timeout_s: expected seconds > 0, "
                         f"got {supervisor.ready_timeout_s}")
    if supervisor.restart_max < 0:
        raise ValueError(f"supervisor.restart_max: expected a count >= 0, "
                         f"got {supervisor.restart_max}")
    if supervisor.restart_window_s <= 0.0:
        raise ValueError(f"supervisor.restart_window_s: expected seconds > 0, "
                         f"got {supervisor.restart_window_s}")
    if not 0.0 <= supervisor.restart_delay_s <= supervisor.restart_delay_max_s:
        raise ValueError(f"supervisor.restart_delay_s, restart_delay_max_s: expected seconds "
                         f"with 0 <= restart_delay_s <= restart_delay_max_s, got "
                         f"{supervisor.restart_delay_s} and {supervisor.restart_delay_max_s}")
    if not 0 <= supervisor.threads <= 1024:
        raise ValueError(f"supervisor.threads: expected a count in [0, 1024] (0: the "
                         f"libraries' defaults), got {supervisor.threads}")
    services = {}
    for name, table in _take(top.get("services", {}), "services",
                             {k: dict for k in top.get("services", {})}).items():
        check_chunk(name, f"services.{name}")
        t = _take(table, f"services.{name}", {"enabled": bool, "args": list, "restart": str})
        services[name] = ServiceSpec(name, t.get("enabled", True), tuple(t.get("args", ())),
                                     _policy(t.get("restart"), f"services.{name}.restart"))
    return NbvConfig(prefix=prefix, router=router, supervisor=supervisor, services=services)


def _policy(value: str | None, where: str) -> str | None:
    if value is not None and value not in RESTART_POLICIES:
        raise ValueError(f"{where}: expected one of {list(RESTART_POLICIES)}, got {value!r}")
    return value
