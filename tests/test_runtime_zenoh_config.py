"""Connection flags -> zenoh.Config: loopback-only, multicast off, overrides applied."""

from __future__ import annotations

import argparse
import json

import pytest

from common.zenoh_config import (
    DEFAULT_PEER_LISTEN,
    DEFAULT_ROUTER_ENDPOINT,
    add_connection_args,
    config_from_args,
    make_config,
    parse_override,
)


def get(config, key):
    return json.loads(config.get_json(key))


def test_default_is_a_client_of_the_loopback_router_with_multicast_off():
    c = make_config()
    assert get(c, "mode") == "client"
    assert get(c, "connect/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert get(c, "listen/endpoints") == []
    assert get(c, "scouting/multicast/enabled") is False


def test_peer_listens_only_on_a_loopback_port():
    c = make_config(mode="peer")
    assert get(c, "listen/endpoints") == [DEFAULT_PEER_LISTEN] == ["tcp/127.0.0.1:0"]
    assert get(c, "connect/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert get(c, "scouting/multicast/enabled") is False
    assert get(c, "scouting/gossip/enabled") is True


def test_router_listens_on_loopback_7447_and_connects_nowhere():
    c = make_config(mode="router")
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(c, "connect/endpoints") == []


def test_explicit_endpoints_multicast_and_overrides():
    c = make_config(mode="peer", connect=["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"],
                    listen=["tcp/127.0.0.1:9100"], multicast=True,
                    overrides=["transport/link/tx/lease:5000", "scouting/delay:100"])
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:9100"]
    assert get(c, "scouting/multicast/enabled") is True
    assert get(c, "transport/link/tx/lease") == 5000
    assert get(c, "scouting/delay") == 100


def test_config_file_values_are_kept_and_its_gaps_get_safe_defaults(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9999"] } }')
    c = make_config(config_file=path, mode_given=False)
    assert get(c, "mode") == "peer"
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:9999"]
    # The file says nothing about listening: zenoh's own default would be every interface.
    assert get(c, "listen/endpoints") == [DEFAULT_PEER_LISTEN]
    assert get(c, "scouting/multicast/enabled") is False
    c = make_config(config_file=path, connect=["tcp/127.0.0.1:1234"], mode="client")
    assert get(c, "mode") == "client"
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:1234"]


def test_errors_name_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match=r"expected <protocol>/<address>.*got '127.0.0.1:7447'"):
        make_config(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="expected one of"):
        make_config(mode="broker")
    with pytest.raises(ValueError, match="not found"):
        make_config(config_file=tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="bad.json5"):
        make_config(config_file=bad)
    with pytest.raises(ValueError, match="expected KEY:VALUE"):
        parse_override("scouting/delay")
    with pytest.raises(ValueError, match="zenoh rejected it") as info:
        make_config(overrides=["no/such/key:1"])
    assert "unknown key" in str(info.value) and ".rs:" not in str(info.value)


def test_flags_round_trip_through_argparse():
    parser = add_connection_args(argparse.ArgumentParser())
    args = parser.parse_args(["--mode", "peer", "-e", "tcp/127.0.0.1:7500", "--listen",
                              "tcp/127.0.0.1:7600", "--cfg", "scouting/delay:50"])
    c = config_from_args(args)
    assert get(c, "mode") == "peer"
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:7500"]
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:7600"]
    assert get(c, "scouting/delay") == 50
    assert get(c, "scouting/multicast/enabled") is False
    router = add_connection_args(argparse.ArgumentParser(), include_mode=False,
                                 default_mode="router")
    c = config_from_args(router.parse_args([]))
    assert get(c, "mode") == "router"
    assert get(c, "listen/endpoints") == [DEFAULT_ROUTER_ENDPOINT]


def test_a_config_file_cannot_turn_the_router_into_a_peer(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer" }')
    parser = add_connection_args(argparse.ArgumentParser(), include_mode=False,
                                 default_mode="router")
    c = config_from_args(parser.parse_args(["--config", str(path)]))
    assert get(c, "mode") == "router"
    assert get(c, "listen/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
