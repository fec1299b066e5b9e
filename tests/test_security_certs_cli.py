"""``nbv certs``: the files it writes, and a real ``nbv router --config`` deployment from them."""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from helpers_zenoh import REPO, Proc, child_env, free_port, wait_until

from common.keys import KeySpace
from common.transport import list_alive, open_session
from common.zenoh_config import make_config
from services.runtime.certs import add_commands, main

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="the `openssl` command is not on PATH: no test PKI")

K = KeySpace()


def run_certs(capsys, *argv) -> tuple[int, dict | None, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if rc == 0 else None), err


def test_writes_pki_and_configs_and_prints_their_paths(tmp_path, capsys):
    rc, out, _ = run_certs(capsys, "--out", str(tmp_path), "--names", "router", "planner",
                           "grasp", "--endpoint", "tls/127.0.0.1:17447")
    assert rc == 0
    assert set(out["identities"]) == {"router", "planner", "grasp"}
    assert set(out["configs"]) == {"router", "planner", "grasp"}
    assert out["endpoint"] == "tls/127.0.0.1:17447"
    for ident in out["identities"].values():
        assert Path(ident["certificate"]).is_file() and Path(ident["private_key"]).is_file()
    router = zenoh.Config.from_file(out["configs"]["router"])
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/127.0.0.1:17447"]
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False
    grasp = zenoh.Config.from_file(out["configs"]["grasp"])
    assert json.loads(grasp.get_json("mode")) == "client"
    assert json.loads(grasp.get_json("connect/endpoints")) == ["tls/127.0.0.1:17447"]
    assert json.loads(grasp.get_json("transport/link/tls/connect_certificate")) == \
        out["identities"]["grasp"]["certificate"]


def test_refuses_to_replace_a_pki_without_force(tmp_path, capsys):
    assert run_certs(capsys, "--out", str(tmp_path), "--names", "planner")[0] == 0
    before = (tmp_path / "ca.pem").read_bytes()
    rc, _, err = run_certs(capsys, "--out", str(tmp_path), "--names", "planner")
    assert rc == 2 and "expected a folder without a PKI" in err and "--force" in err
    assert (tmp_path / "ca.pem").read_bytes() == before
    assert run_certs(capsys, "--out", str(tmp_path), "--names", "planner", "--force")[0] == 0
    assert (tmp_path / "ca.pem").read_bytes() != before


def test_bad_arguments_name_what_was_expected(tmp_path, capsys):
    rc, _, err = run_certs(capsys, "--out", str(tmp_path), "--endpoint", "tcp/127.0.0.1:7447")
    assert rc == 2 and "expected tls/HOST:PORT, got 'tcp/127.0.0.1:7447'" in err
    rc, _, err = run_certs(capsys, "--out", str(tmp_path), "--names", "a/b")
    assert rc == 2 and "identity name: expected" in err


def test_registers_a_certs_command_whose_import_is_light():
    parser = argparse.ArgumentParser(prog="nbv")
    add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["certs", "--out", "x", "--names", "planner", "grasp"])
    assert args.command == "certs" and args.names == ["planner", "grasp"] and callable(args.func)
    code = "import sys, services.runtime.certs; print(sorted({'zenoh', 'common.security'} & " \
           "set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.integration
def test_router_and_clients_run_from_the_written_configs(tmp_path, capsys):
    port = free_port()
    rc, out, _ = run_certs(capsys, "--out", str(tmp_path), "--names", "router", "planner",
                           "grasp", "intruder", "--endpoint", f"tls/127.0.0.1:{port}")
    assert rc == 0
    with Proc(["router", "--config", out["configs"]["router"], "--log-level", "WARNING"]) as r:
        def accepting() -> bool:
            assert r.popen.poll() is None, f"router exited early: {r.stderr_text()}"
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    return True
            except OSError:
                return False

        wait_until(accepting, 20.0, what=f"the TLS router on port {port}")

        def session(name):
            return open_session(make_config(config_file=out["configs"][name], mode_given=False),
                                wait_connected_s=5)

        with session("planner") as planner, session("grasp") as grasp, \
                session("intruder") as intruder:
            alive = wait_until(lambda: list_alive(planner, 1.0), 10.0, what="the router token")
            assert [a.service for a in alive] == ["router"]
            got: list[bytes] = []
            sub = planner.declare_subscriber(K.grasps(), lambda s: got.append(
                s.payload.to_bytes()))

            def heard() -> bool:
                grasp.put(K.grasps("r1"), b"genuine")
                return b"genuine" in got

            wait_until(heard, 5.0, what="the grasp service's result at the planner")
            intruder.put(K.grasps("r1"), b"forged")
            grasp.put(K.grasps("r1"), b"genuine-2")
            wait_until(lambda: b"genuine-2" in got, 5.0, what="the second genuine result")
            time.sleep(0.4)
            assert b"forged" not in got
            sub.undeclare()
        assert r.stop() == 0, r.stderr_text()
