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

__all__ = ["NbvConfig", "RouterSpec", "SupervisorSpec", "ServiceSpec", "load_config",
           "default_config_text", "merge"]


@dataclass(frozen=True)
class RouterSpec:
    """The router ``nbv up`` starts (or finds, when ``start`` is false)."""

    endpoint: str = "tcp/127.0.0.1:7447"
    start: bool = True
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class SupervisorSpec:
    """Shutdown grace (seconds), start-up wait (seconds) and the children's entry module."""

    grace_s: float = 1.0
    ready_timeout_s: float = 15.0
    entry_module: str = "services.cli"


@dataclass(frozen=True)
class ServiceSpec:
    """One service: started by a bare ``nbv up`` when ``enabled``; ``args`` go to ``serve``."""

    name: str
    enabled: bool = True
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class NbvConfig:
    prefix: str = "nbv"
    router: RouterSpec = field(default_factory=RouterSpec)
    supervisor: SupervisorSpec = field(default_factory=SupervisorSpec)
    services: dict[str, ServiceSpec] = field(default_factory=dict)

    @property
    def enabled_services(self) -> list[str]:
        return [name for name, spec in self.services.items() if spec.enabled]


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
    r = _take(top.get("router", {}), "router", {"endpoint": str, "start": bool, "args": list})
    router = RouterSpec(endpoint=check_endpoint(r.get("endpoint", RouterSpec.endpoint)),
                        start=r.get("start", True), args=tuple(r.get("args", ())))
    s = _take(top.get("supervisor", {}), "supervisor",
              {"grace_s": (int, float), "ready_timeout_s": (int, float), "entry_module": str})
    supervisor = SupervisorSpec(grace_s=float(s.get("grace_s", SupervisorSpec.grace_s)),
                                ready_timeout_s=float(s.get("ready_timeout_s",
                                                            SupervisorSpec.ready_timeout_s)),
                                entry_module=s.get("entry_module", SupervisorSpec.entry_module))
    if not 0.0 < supervisor.grace_s <= 10.0:
        raise ValueError(f"supervisor.grace_s: expected seconds in (0, 10], "
                         f"got {supervisor.grace_s}")
    if supervisor.ready_timeout_s <= 0.0:
        raise ValueError(f"supervisor.ready_timeout_s: expected seconds > 0, "
                         f"got {supervisor.ready_timeout_s}")
    services = {}
    for name, table in _take(top.get("services", {}), "services",
                             {k: dict for k in top.get("services", {})}).items():
        check_chunk(name, f"services.{name}")
        t = _take(table, f"services.{name}", {"enabled": bool, "args": list})
        services[name] = ServiceSpec(name, t.get("enabled", True), tuple(t.get("args", ())))
    return NbvConfig(prefix=prefix, router=router, supervisor=supervisor, services=services)
