"""docker/: the Dockerfile, compose.yaml and router.json5 are well formed and consistent, and
every command the compose file runs starts (translated to loopback ports) and works together.

No Docker engine runs here, so the image is never built and `docker compose config` is never
run. PyYAML is not installed either: compose.yaml is written in a small block-style subset
(mappings, `- item` lists, one-line `[...]` lists, plain or double-quoted scalars, comments)
that :func:`load_yaml_subset` parses strictly -- any other construct is an error, so what it
returns is what a YAML parser would.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_zenoh import (
    REPO,
    Proc,
    child_env,
    free_port,
    loopback,
    pid_running,
    proc_stats,
    wait_until,
)

DOCKER = REPO / "docker"
SERVICES = {"router", "scanner", "fusion", "grasp", "planner", "recorder", "viewer"}
_PLAIN = re.compile(r"[A-Za-z0-9_./:+=@-][A-Za-z0-9_./:+=@ -]*")
# YAML 1.1 reads these as booleans or null: refused, so that only true/false mean a boolean.
_RESERVED = {"yes", "no", "on", "off", "null", "~", "y", "n"}


# -- a strict parser for the YAML subset compose.yaml uses -------------------------------------
def _scalar(text: str, where: str):
    text = text.strip()
    if text.startswith('"'):
        value, end = json.JSONDecoder().raw_decode(text)
        if text[end:].strip():
            raise ValueError(f"{where}: text after a quoted string: {text!r}")
        return value
    if text.startswith("["):
        if not text.endswith("]"):
            raise ValueError(f"{where}: expected a one-line [...] list, got {text!r}")
        inner = text[1:-1].strip()
        return [_scalar(item, where) for item in _split(inner, where)] if inner else []
    if not _PLAIN.fullmatch(text) or text.lower() in _RESERVED or text.endswith(":") \
            or ": " in text:
        raise ValueError(f"{where}: expected a plain scalar without YAML specials, got {text!r}")
    if text in ("true", "false"):
        return text == "true"
    return int(text) if text.isdigit() else text


def _split(inner: str, where: str) -> list[str]:
    items, buf, quoted, escape = [], "", False, False
    for ch in inner:
        if quoted:
            buf += ch
            quoted = not (ch == '"' and not escape)
            escape = ch == "\\" and not escape
        elif ch == '"':
            buf, quoted = buf + ch, True
        elif ch == ",":
            items.append(buf)
            buf = ""
        elif ch in "[]{}":
            raise ValueError(f"{where}: nested flow collections are outside the subset")
        else:
            buf += ch
    return [*items, buf]


def _strip_comment(line: str) -> str:
    quoted = False
    for i, ch in enumerate(line):
        if ch == '"':
            quoted = not quoted
        elif ch == "#" and not quoted and (i == 0 or line[i - 1] == " "):
            return line[:i].rstrip()
    return line.rstrip()


def load_yaml_subset(text: str):
    lines = []
    for n, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw:
            raise ValueError(f"line {n}: tabs are not YAML indentation")
        line = _strip_comment(raw)
        if line.strip():
            lines.append((n, len(line) - len(line.lstrip(" ")), line.strip()))

    def block(i: int, indent: int):
        n, ind, body = lines[i]
        if body.startswith("- "):
            out = []
            while i < len(lines) and lines[i][1] == indent and lines[i][2].startswith("- "):
                out.append(_scalar(lines[i][2][2:], f"line {lines[i][0]}"))
                i += 1
            return out, i
        out = {}
        while i < len(lines) and lines[i][1] == indent:
            n, _, body = lines[i]
            key, sep, rest = body.partition(":")
            if not sep or not re.fullmatch(r"[A-Za-z0-9_.-]+", key) or (rest and rest[0] != " "):
                raise ValueError(f"line {n}: expected `key: value` or `key:`, got {body!r}")
            if key in out:
                raise ValueError(f"line {n}: duplicate key {key!r}")
            i += 1
            if rest.strip():
                out[key] = _scalar(rest, f"line {n}")
            elif i < len(lines) and lines[i][1] > indent:
                out[key], i = block(i, lines[i][1])
            else:
                raise ValueError(f"line {n}: {key!r} has no value")
        if i < len(lines) and lines[i][1] > indent:
            raise ValueError(f"line {lines[i][0]}: unexpected indentation")
        return out, i

    doc, end = block(0, lines[0][1])
    if end != len(lines):
        raise ValueError(f"line {lines[end][0]}: unexpected dedent or content")
    return doc


def test_the_subset_parser_refuses_what_it_does_not_understand():
    assert load_yaml_subset('a:\n  b: [x, "y z", 3, true]  # c\n  d:\n    - e\n') == \
        {"a": {"b": ["x", "y z", 3, True], "d": ["e"]}}
    for bad in ("a: &x 1\n", "a: yes\n", "a: b: c\n", "a: {b: 1}\n", "a:\n  <<: *x\n",
                "a: [b, [c]]\n", "a: 1\na: 2\n", "a: |\n  text\n"):
        with pytest.raises(ValueError):
            load_yaml_subset(bad)


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_yaml_subset((DOCKER / "compose.yaml").read_text())


# -- the files ----------------------------------------------------------------------------------
def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1].strip())
            for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_dockerfile_base_libraries_sources_and_entrypoint():
    ins = dockerfile_instructions()
    assert ins[0] == ("FROM", "python:3.11-slim-bookworm")
    (apt,) = [arg for op, arg in ins if op == "RUN" and "apt-get install" in arg]
    setup = (REPO / "scripts" / "setup.sh").read_text()
    libs = re.search(r"for pkg in ([^;]+);", setup).group(1).split()
    assert libs == ["libusb-1.0-0", "libgomp1", "libgl1", "libegl1"]
    assert all(lib in apt.split() for lib in libs)
    copies = [shlex.split(arg) for op, arg in ins if op == "COPY"]
    sources = [src for parts in copies for src in parts[:-1]]
    missing = [src for src in sources if not (REPO / src).exists()]
    assert not missing, f"Dockerfile COPYs what the build context lacks: {missing}"
    assert {"pyproject.toml", "common", "services"} <= set(sources)
    assert any(op == "RUN" and "pip install" in arg and arg.split()[-1] == "." for op, arg in ins)
    assert ("ENTRYPOINT", '["nbv"]') in ins


def test_compose_services_connect_to_the_router_and_reference_what_exists(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    router = services["router"]
    assert router["build"] == {"context": "..", "dockerfile": "docker/Dockerfile"}
    assert (DOCKER / router["build"]["context"] / router["build"]["dockerfile"]).is_file()
    assert router["command"] == ["router", "--config", "/etc/nbv/router.json5"]
    copies = [shlex.split(arg) for op, arg in dockerfile_instructions() if op == "COPY"]
    assert ["docker/router.json5", "/etc/nbv/router.json5"] in copies
    assert router["ports"] == ["7447:7447"]
    for name in ("scanner", "fusion", "grasp", "planner", "recorder"):
        cmd = services[name]["command"]
        assert cmd[:2] == ["serve", name], name
        assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447", name
        assert services[name]["depends_on"]["router"]["condition"] == "service_healthy"
    for spec in services.values():
        assert spec["image"] == "nbv-grasp:latest"
        assert set(spec.get("depends_on", {})) <= SERVICES
    assert services["recorder"]["volumes"] == ["../runs:/runs"]
    rec = services["recorder"]["command"]
    assert rec[rec.index("--out-dir") + 1] == "/runs"
    assert rec[rec.index("--connect-url") + 1] == "rerun+http://viewer:9876/proxy"
    assert services["viewer"]["entrypoint"] == ["rerun"]
    assert services["viewer"]["init"] is True
    assert services["router"]["healthcheck"]["test"][:3] == ["CMD", "nbv", "status"]


def test_router_config_listens_on_7447_with_multicast_off():
    from common.zenoh_config import make_config

    config = make_config(mode="router", config_file=DOCKER / "router.json5", mode_given=False)
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


# -- every command starts, on loopback ----------------------------------------------------------
def _accepting(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _without(args: list[str], flag: str) -> list[str]:
    i = args.index(flag)
    return args[:i] + args[i + 2:]


@pytest.mark.integration
def test_the_compose_commands_start_on_loopback_and_run_a_search(compose, tmp_path):
    """The compose commands with container names and 0.0.0.0 replaced by loopback: the viewer
    (`rerun --serve-web`) alone, the rest through `nbv up` (the supervisor adds each
    `--connect`); a search through them; SIGINT stops the whole set within 2 s."""
    services = compose["services"]
    ep = loopback(free_port())
    grpc_port, web_port = free_port(), free_port()
    viewer_cmd = [a.replace("0.0.0.0", "127.0.0.1").replace("9876", str(grpc_port))
                  .replace("9090", str(web_port)) for a in services["viewer"]["command"]]
    rerun = Path(sys.executable).with_name(services["viewer"]["entrypoint"][0])
    # Its own process group: `rerun` is a wrapper whose child is the viewer (compose: init).
    viewer = subprocess.Popen([str(rerun), *viewer_cmd], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              process_group=0)
    try:
        wait_until(lambda: _accepting(grpc_port) and _accepting(web_port), 20,
                   what="rerun --serve-web on both ports")
        router_args = services["router"]["command"][1:]
        router_args[router_args.index("/etc/nbv/router.json5")] = str(DOCKER / "router.json5")
        lines = [f'[router]\nendpoint = "{ep}"\nargs = {json.dumps(router_args)}\n']
        for name in ("scanner", "fusion", "grasp", "planner", "recorder"):
            args = _without(services[name]["command"][2:], "--connect")
            args = [str(tmp_path / "runs") if a == "/runs" else
                    a.replace("viewer:9876", f"127.0.0.1:{grpc_port}") for a in args]
            lines.append(f"[services.{name}]\nargs = {json.dumps(args)}\n")
        config = tmp_path / "compose-on-loopback.toml"
        config.write_text("".join(lines))
        up = Proc(["up", "--config", str(config), "--json", "--log-level", "WARNING"],
                  stdout=subprocess.PIPE)
        with up:
            line = up.popen.stdout.readline()
            assert line, up.stderr_text()
            pids = {c["name"]: c["pid"] for c in json.loads(line)["children"]}
            health = [a.replace("tcp/127.0.0.1:7447", ep)
                      for a in services["router"]["healthcheck"]["test"][2:]]
            done = subprocess.run([sys.executable, "-m", "services.cli", *health, "--wait",
                                   "scanner,fusion,grasp,planner,recorder", "--timeout", "30"],
                                  cwd=REPO, env=child_env(), capture_output=True, text=True,
                                  timeout=60)
            assert done.returncode == 0, done.stderr + up.stderr_text()
            demo = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--connect", ep,
                                   "--json"], cwd=REPO, env=child_env(), capture_output=True,
                                  text=True, timeout=120)
            assert demo.returncode == 0, demo.stderr + up.stderr_text()
            doc = json.loads(demo.stdout)
            assert doc["success"] and doc["processes"] == {}
            assert Path(doc["recording"]).parent.parent == (tmp_path / "runs").resolve()
            t0 = time.monotonic()
            up.popen.send_signal(signal.SIGINT)
            rc = up.popen.wait(10)
            elapsed = time.monotonic() - t0
            assert rc == 0, up.stderr_text()
            assert elapsed < 2.0, f"nbv up took {elapsed:.2f} s to stop"
            assert not [n for n, p in pids.items() if pid_running(p)], "orphans left"
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(5)
        wait_until(lambda: not _group_members(viewer.pid), 5, what="the viewer's processes")


def _group_members(pgid: int) -> list[int]:
    return [pid for pid, state, _, g in proc_stats() if g == pgid and state not in ("Z", "X")]


def test_pyyaml_reads_compose_the_same_way(compose):
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed in .venv; the strict "
                                              "subset parser above is the only YAML check")
    assert yaml.safe_load((DOCKER / "compose.yaml").read_text()) == compose
