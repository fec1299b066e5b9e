"""The nbv up config: embedded default, user file merged over it, strict validation."""

from __future__ import annotations

import pytest

from common.config import load_config, merge


def test_default_config_starts_the_four_services_and_the_recorder_on_loopback():
    c = load_config()
    assert c.router.endpoint == "tcp/127.0.0.1:7447"
    assert c.router.start is True
    assert c.enabled_services == ["scanner", "fusion", "grasp", "planner", "recorder"]
    assert c.services["echo"].enabled is False
    assert c.services["recorder"].args == ("--out-dir", "runs")
    assert c.supervisor.entry_module == "services.cli"
    assert 0 < c.supervisor.grace_s <= 1.5


def test_user_file_merges_table_by_table(tmp_path):
    p = tmp_path / "up.toml"
    p.write_text('[router]\nendpoint = "tcp/127.0.0.1:7500"\n'
                 '[services.echo]\nenabled = true\nargs = ["--log-level", "DEBUG"]\n'
                 '[services.scanner]\nenabled = false\n')
    c = load_config(p)
    assert c.router.endpoint == "tcp/127.0.0.1:7500"
    assert c.router.start is True  # kept from the default
    assert c.services["echo"].args == ("--log-level", "DEBUG")
    assert c.enabled_services == ["fusion", "grasp", "planner", "recorder", "echo"]


def test_merge_replaces_non_tables():
    assert merge({"a": {"b": 1, "c": [1]}, "d": 1}, {"a": {"c": [2]}, "d": {"x": 1}}) == \
        {"a": {"b": 1, "c": [2]}, "d": {"x": 1}}


@pytest.mark.parametrize(("text", "message"), [
    ("[router]\nendpont = 'tcp/127.0.0.1:1'\n", r"router: unknown key\(s\) \['endpont'\]"),
    ("[supervisor]\ngrace_s = 'one'\n", r"supervisor.grace_s: expected int or float, got str"),
    ("[supervisor]\ngrace_s = true\n", r"supervisor.grace_s: expected int or float, got bool"),
    ("[supervisor]\ngrace_s = 30\n", r"expected seconds in \(0, 10\], got 30.0"),
    ("[services.echo]\nargs = [1]\n", r"services.echo.args: expected a list of strings"),
    ("[router]\nendpoint = 'localhost'\n", r"expected <protocol>/<address>"),
    ("prefix = 'a/*'\n", r"key prefix"),
    ("[router\n", r"expected TOML"),
    ("[supervisor]\nthreads = -1\n", r"supervisor.threads: expected a count in \[0, 1024\]"),
    ("[supervisor]\nthreads = 1.5\n", r"supervisor.threads: expected int, got float"),
])
def test_bad_files_are_refused_naming_the_key(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_config(tmp_path / "nope.toml")
