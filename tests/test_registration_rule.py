"""The registration rule as a default and as flags (issue 12, session 10): the strict
acceptance and the tensor normals are the defaults; ``--registration lenient`` restores the
rule of sessions 1-9; ``--multiview-min-views`` turns the joint refinement on."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.params import (
    LENIENT_REGISTRATION,
    REGISTRATION_RULES,
    STRICT_REGISTRATION,
    PerceptionParams,
    RegistrationParams,
)
from common.params_cli import add_registration_args, perception_params_from_args

REPO = Path(__file__).resolve().parent.parent


def _parse(*argv: str):
    ap = argparse.ArgumentParser()
    add_registration_args(ap)
    return perception_params_from_args(ap.parse_args(list(argv))).registration


def test_the_strict_rule_and_the_tensor_normals_are_the_defaults():
    p = RegistrationParams()
    assert p == STRICT_REGISTRATION == PerceptionParams().registration
    assert (p.resolve_starts, p.min_degenerate_fitness, p.min_weakest_information,
            p.normals_method) == (3, 0.2, 5e-4, "tensor")
    # the lenient rule differs in exactly the acceptance fields, the normals and the pose
    # prior (session 12's default; the lenient rule reproduces sessions 1-9, without one)
    lenient = LENIENT_REGISTRATION
    assert (lenient.resolve_starts, lenient.min_degenerate_fitness,
            lenient.min_weakest_information, lenient.normals_method,
            lenient.prior_weight) == (0, 0.0, 0.0, "legacy", 0.0)
    assert p.prior_weight == 1e-3 and p.prior_min_frozen == 1
    import dataclasses

    same = {f.name for f in dataclasses.fields(p)} - {
        "resolve_starts", "min_degenerate_fitness", "min_weakest_information", "normals_method",
        "prior_weight"}
    assert all(getattr(p, n) == getattr(lenient, n) for n in same)
    assert set(REGISTRATION_RULES) == {"strict", "lenient"}


def test_the_flags_choose_the_rule_and_the_multiview_refinement():
    assert _parse() == STRICT_REGISTRATION
    assert _parse("--registration", "lenient") == LENIENT_REGISTRATION
    assert _parse("--registration", "strict") == STRICT_REGISTRATION
    p = _parse("--registration", "lenient", "--multiview-min-views", "3")
    assert p.multiview_min_views == 3 and p.resolve_starts == 0  # on top of the rule
    assert _parse("--multiview-min-views", "0").multiview_min_views == 0
    with pytest.raises(ValueError, match="--multiview-min-views: expected an int"):
        _parse("--multiview-min-views", "-1")
    with pytest.raises(SystemExit):  # "default" was the old name of the lenient rule
        _parse("--registration", "default")


def test_nbv_grasp_with_the_refinement_fuses_the_model_again(tmp_path):
    # the flag reaches the fusion core through the command: three block views registered,
    # refined together once the model holds two, and the model fused again from the refined
    # poses (other points than the chain's)
    out = {}
    for flags in ([], ["--multiview-min-views", "2"]):
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "grasp", "--object", "block", "--views",
             "5", "13", "6", "--json", *flags], cwd=REPO, capture_output=True, text=True,
            timeout=120)
        assert proc.returncode == 0, proc.stderr
        out[bool(flags)] = json.loads(proc.stdout)
    for doc in out.values():
        assert [r["accepted"] for r in doc["registration"]] == [True, True, True]
        assert doc["best"] is not None
    assert out[True]["points"] != out[False]["points"]


def _tree_under(value: str) -> subprocess.CompletedProcess:
    code = ("from common.params import RegistrationParams, LENIENT_REGISTRATION, "
            "STRICT_REGISTRATION, DEFAULTS\n"
            "from services.planner.strategies import AntipodalParams\n"
            "p = RegistrationParams()\n"
            "print(DEFAULTS, p == LENIENT_REGISTRATION, STRICT_REGISTRATION.normals_method, "
            "STRICT_REGISTRATION.resolve_starts, AntipodalParams().front_share_scale, "
            "AntipodalParams().lookahead_weight, p.prior_weight)\n")
    import os

    env = {**os.environ, "NBV_DEFAULTS": value}
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


def test_nbv_defaults_session9_restores_the_defaults_of_sessions_1_to_9():
    # the figures measured before session 10 reproduce with NBV_DEFAULTS=session9 in the
    # environment of their commands (docs/architecture.md, "Defaults that changed")
    old = _tree_under("session9")
    assert old.returncode == 0, old.stderr
    assert old.stdout.split() == ["session9", "True", "legacy", "3", "0.05", "0.5", "0.0"]
    now = _tree_under("")
    assert now.returncode == 0, now.stderr
    assert now.stdout.split() == ["session12", "False", "tensor", "3", "0.2", "0.25", "0.001"]
    bad = _tree_under("session8")
    assert bad.returncode != 0
    assert ("NBV_DEFAULTS: expected one of ('session12', 'session11', 'session10', "
            "'session9') (or unset), got 'session8'") in bad.stderr


def test_nbv_defaults_session10_restores_session_10s_planner():
    # session 11 changed antipodal's look-ahead weight only (0.5 -> 0.25); the figures
    # measured in session 10 reproduce with NBV_DEFAULTS=session10
    ten = _tree_under("session10")
    assert ten.returncode == 0, ten.stderr
    assert ten.stdout.split() == ["session10", "False", "tensor", "3", "0.2", "0.5", "0.0"]


def test_nbv_defaults_session11_restores_session_11s_registration():
    # session 12 made the declared pose error a prior of the degenerate solves (0 -> 0.001);
    # the figures measured in session 11 reproduce with NBV_DEFAULTS=session11
    eleven = _tree_under("session11")
    assert eleven.returncode == 0, eleven.stderr
    assert eleven.stdout.split() == ["session11", "False", "tensor", "3", "0.2", "0.25", "0.0"]


def test_the_fusion_service_reports_its_rule_by_name():
    # nbv status shows a service's flags; the fusion service's --registration left at the
    # tree's default is named (strict), not shown as null
    import types

    from common.service import ServiceContext
    from services.fusion.main import add_args

    ap = argparse.ArgumentParser()
    add_args(ap)
    for argv, rule in (([], "strict"), (["--registration", "lenient"], "lenient")):
        params = ServiceContext.params(types.SimpleNamespace(args=ap.parse_args(argv)))
        assert params["registration"] == rule and params["multiview_min_views"] is None
