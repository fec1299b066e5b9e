"""scripts/nbv_suite.py: the two suites' conditions, what is dropped from the headline, and
the Done-when checks (pure functions over run summaries; no run is made)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def suite():
    spec = importlib.util.spec_from_file_location("nbv_suite", ROOT / "scripts" / "nbv_suite.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _entry(mean_views, success=1.0, within_3=1.0, runs=8):
    return {"summary": {"mean_views": mean_views, "success_rate": success, "within_3": within_3,
                        "runs": runs}}


def test_each_condition_is_measured_with_its_suites_criterion(suite):
    assert set(suite.SUITES) == {"executable", "report"}
    assert not set(suite.EXECUTABLE_SUITE) & set(suite.REPORT_SUITE)
    loop, perc = suite.params(suite.SUITE["x80"], "executable")
    assert (loop.criterion, loop.measure, loop.threshold) == ("executable", "q_gravity", 0.8)
    assert loop.weight_rule and perc.executable_search and perc.grasps.mu == 0.5
    loop, perc = suite.params(suite.SUITE["x35"], "executable")
    assert loop.threshold == 0.35   # the criterion's calibrated default
    loop, perc = suite.params(suite.SUITE["xmu3"], "executable")
    assert perc.grasps.mu == 0.3
    loop, perc = suite.params(suite.SUITE["q09"], "report")
    assert (loop.criterion, loop.threshold, perc.executable_search) == ("report", 0.9, False)
    assert [suite.criterion_of(c) for c in ("x35", "xgeo", "q09", "hard")] == [
        "executable", "executable", "report", "report"]


def test_a_cell_where_the_oracle_fails_is_dropped_and_not_counted(suite):
    ok = {"oracle": _entry(2.0), "antipodal": _entry(2.0), "seed": _entry(2.0),
          "ig": _entry(2.5), "random": _entry(3.0)}
    bad = dict(ok, oracle=_entry(3.25, success=0.875))
    assert suite.dropped(ok) is None
    assert "7 of 8" in suite.dropped(bad)
    none = {s: _entry(12.0, success=0.0, within_3=0.0) for s in ("antipodal", "seed")}
    assert "no strategy succeeds" in suite.dropped(none)
    assert suite.dropped(dict(none, seed=_entry(5.0))) is None
    partial = {"antipodal": _entry(2.0), "random": _entry(3.0)}   # not every strategy run
    text = "\n".join(suite.tally({"x35": {"block": ok, "stone": bad, "bunny": none,
                                           "brick": partial}}))
    assert "1 (object, condition) cells" in text and "every target: 1 of 1" in text


def test_targets_are_the_issues_figures(suite):
    per_s = {"oracle": _entry(2.0), "antipodal": _entry(2.30, within_3=0.9),
             "seed": _entry(2.19), "ig": _entry(2.5), "random": _entry(3.2)}
    got = {name: ok for name, ok, _ in suite.checks(per_s)}
    assert got == {"within 0.25 of oracle": False,   # 0.30 above
                   "<= seed + 0.1": False,           # 0.11 above
                   "<= ig + 0.1": True,
                   ">= 30% below random": False,     # 0.7 x 3.2 = 2.24
                   ">= 95% within 3": False}
    per_s["antipodal"] = _entry(2.24, within_3=0.95)
    assert all(ok for _, ok, _ in suite.checks(per_s))


def _run(n_views, success=True):
    return {"n_views": n_views, "success": success, "final_quality": None, "travel_deg": 90.0}


def test_pool_puts_the_runs_of_several_scanner_seeds_together(suite, tmp_path, monkeypatch):
    a = {"x35": {"block": {"antipodal": {"runs": [_run(2), _run(3)], "scanner_seeds": [0]},
                           "seed": {"runs": [_run(2)]}},   # before --scanner-seed: seed 0
                 "stone": {"antipodal": {"runs": [_run(4)], "scanner_seeds": [0]}}}}
    b = {"x35": {"block": {"antipodal": {"runs": [_run(2), _run(5, success=False)],
                                         "scanner_seeds": [1]},
                           "seed": {"runs": [_run(4)], "scanner_seeds": [1]}}}}
    fa, fb = tmp_path / "a.json", tmp_path / "b.json"
    fa.write_text(json.dumps(a))
    fb.write_text(json.dumps(b))
    pooled = suite.pool([str(fa), str(fb)])
    assert set(pooled["x35"]) == {"block"}   # the stone is not in every file
    e = pooled["x35"]["block"]["antipodal"]
    assert e["scanner_seeds"] == [0, 1] and e["summary"]["runs"] == 4
    assert e["summary"]["mean_views"] == pytest.approx((2 + 3 + 2 + 12) / 4)  # a failure: 12
    assert pooled["x35"]["block"]["seed"]["summary"]["mean_views"] == 3.0
    with pytest.raises(ValueError, match="each scanner seed once"):
        suite.pool([str(fa), str(fa)])
    head = suite.pooled_head(pooled, [str(fa), str(fb)])
    assert "scanner seeds 0, 1" in head and "--pool a.json b.json" in head
    # a pooled file's markdown comes only through --pool (its header), never as a one-seed
    # suite with that suite's notes
    fp = tmp_path / "pooled.json"
    fp.write_text(json.dumps(pooled))
    md = tmp_path / "pooled.md"
    monkeypatch.setattr("sys.argv", ["nbv_suite.py", "--json", str(fp), "--from-json",
                                     "--markdown", str(md)])
    with pytest.raises(SystemExit):
        suite.main()
    assert not md.exists()


def test_strict_registration_and_antipodal_overrides_reach_the_runs(suite, monkeypatch):
    import argparse

    import services.planner.strategies as strategies
    from common.params import (
        LENIENT_REGISTRATION,
        STRICT_REGISTRATION,
        LoopParams,
        RegistrationParams,
    )
    from services.planner.planner import make_strategy

    _, perc = suite.params(suite.SUITE["x35"], "executable", "strict")
    assert perc.registration == STRICT_REGISTRATION
    _, perc = suite.params(suite.SUITE["x35"], "executable", "lenient")
    assert perc.registration == LENIENT_REGISTRATION
    _, perc = suite.params(suite.SUITE["x35"], "executable")
    assert perc.registration == RegistrationParams()
    # an entry records its rule by name, the tree's default too
    from common.params import registration_rule_name

    assert [registration_rule_name(p) for p in (LENIENT_REGISTRATION, STRICT_REGISTRATION,
                                                 None)] == ["lenient", "strict", "strict"]
    # --antipodal-set wraps AntipodalParams for this process: the strategy the loop builds
    # carries the override (a fraction is read exactly), the gripper-derived fields stay
    monkeypatch.setattr(strategies, "AntipodalParams", strategies.AntipodalParams)
    monkeypatch.setattr(suite, "ANTIPODAL_SET", {})
    ap = argparse.ArgumentParser()
    suite.set_antipodal(ap, ["registrable_share=1/30", "shortlist=12"])
    s = make_strategy("antipodal", LoopParams(criterion="executable"))
    assert s.params.registrable_share == 1 / 30 and s.params.shortlist == 12
    assert s.params.ig_weight == s.params.executable_ig_weight
    assert suite.overrides() == {"antipodal": {"registrable_share": 1 / 30, "shortlist": 12}}
    for bad in ("nope=1", "pair_rate=x", "occupancy=1"):
        with pytest.raises(SystemExit):
            suite.set_antipodal(ap, [bad])


def test_registration_overrides_reach_every_condition(suite, monkeypatch):
    import argparse

    from common.params import STRICT_REGISTRATION

    monkeypatch.setattr(suite, "REGISTRATION_SET", {})
    monkeypatch.setattr(suite, "ANTIPODAL_SET", {})
    ap = argparse.ArgumentParser()
    suite.set_registration(ap, ["prior_weight=1/100", "max_iterations=20"])
    for cname in suite.SUITE:
        _, perc = suite.params(suite.SUITE[cname], "executable")
        assert perc.registration.prior_weight == 0.01
        assert perc.registration.max_iterations == 20
    # on top of --registration strict: the strict fields stay
    _, perc = suite.params(suite.SUITE["x35"], "executable", "strict")
    assert perc.registration.resolve_starts == STRICT_REGISTRATION.resolve_starts
    assert perc.registration.prior_weight == 0.01
    for bad in ("nope=1", "prior_weight=x", "normals_method=1", "normals_method=fast",
                "prior_weight=-1", "prior_min_frozen=7"):
        with pytest.raises(SystemExit):
            suite.set_registration(ap, [bad])
    assert suite.overrides() == {"registration": {"prior_weight": 0.01, "max_iterations": 20}}
    # a text field: the normals (what names the figures measured before a default changed)
    suite.set_registration(ap, ["normals_method=tensor"])
    _, perc = suite.params(suite.SUITE["xgeo"], "executable")
    assert perc.registration.normals_method == "tensor"
    assert suite.overrides()["registration"]["normals_method"] == "tensor"


def test_executable_overrides_reach_every_condition(suite, monkeypatch):
    import argparse

    monkeypatch.setattr(suite, "REGISTRATION_SET", {})
    monkeypatch.setattr(suite, "ANTIPODAL_SET", {})
    monkeypatch.setattr(suite, "EXECUTABLE_SET", {})
    ap = argparse.ArgumentParser()
    suite.set_executable(ap, ["rest_depth_m=1/100"])
    for cname in suite.SUITE:
        _, perc = suite.params(suite.SUITE[cname], "executable")
        assert perc.executable.rest_depth_m == 0.01
        assert perc.executable.contact_tol_m == 3e-3  # the other fields keep the tree's
    assert suite.overrides() == {"executable": {"rest_depth_m": 0.01}}
    for bad in ("nope=1", "rest_depth_m=x", "rest_depth_m=-1", "rank_by=best"):
        with pytest.raises(SystemExit):
            suite.set_executable(ap, [bad])


def test_a_bad_text_field_names_what_was_expected(suite, capsys):
    import argparse

    with pytest.raises(SystemExit):
        suite.set_registration(argparse.ArgumentParser(), ["normals_method=fast"])
    err = capsys.readouterr().err
    assert "normals_method" in err and "legacy" in err and "'fast'" in err


def _suite_files(tmp_path, *docs) -> list:
    """Each suite document written to its own file; their paths."""
    files = []
    for i, doc in enumerate(docs):
        files.append(tmp_path / f"suite{i}.json")
        files[-1].write_text(json.dumps(doc))
    return files


def test_pool_refuses_runs_made_with_other_experiment_flags(suite, tmp_path):
    flagged = {"registration": {"prior_weight": 0.01}}
    a = {"x35": {"block": {"antipodal": {"runs": [_run(2)], "scanner_seeds": [0]}}}}
    b = {"x35": {"block": {"antipodal": {"runs": [_run(3)], "scanner_seeds": [1],
                                         "overrides": flagged}}}}
    c = {"x35": {"block": {"antipodal": {"runs": [_run(2)], "scanner_seeds": [2],
                                         "overrides": flagged}}}}
    files = _suite_files(tmp_path, a, b, c)
    with pytest.raises(ValueError, match="same experiment flags"):
        suite.pool([str(files[0]), str(files[1])])
    pooled = suite.pool([str(files[1]), str(files[2])])
    assert pooled["x35"]["block"]["antipodal"]["overrides"] == flagged


def test_pool_refuses_runs_of_different_registration_rules(suite, tmp_path):
    a = {"x35": {"block": {"antipodal": {"runs": [_run(2)], "scanner_seeds": [0],
                                         "registration": "strict"}}}}
    b = {"x35": {"block": {"antipodal": {"runs": [_run(3)], "scanner_seeds": [1],
                                         "registration": "lenient"}}}}
    c = {"x35": {"block": {"antipodal": {"runs": [_run(3)], "scanner_seeds": [2]}}}}
    files = _suite_files(tmp_path, a, b, c)
    for other in files[1:]:  # another rule, or none recorded (a file before session 10)
        with pytest.raises(ValueError, match="same registration rule"):
            suite.pool([str(files[0]), str(other)])
    assert suite.pool([str(files[0])])["x35"]["block"]["antipodal"]["registration"] == "strict"


def test_a_suite_entry_records_its_rule_and_defaults(suite):
    # a real cell (the block at x35 with the seed vote: 8 short runs), so that --pool can
    # refuse entries of other defaults
    from common.params import DEFAULTS, registration_rule_name

    doc = suite.run_one("block", "block", suite.SUITE["x35"], "seed", 1, "executable")
    assert len(doc["runs"]) == 8 and doc["scanner_seeds"] == [0]
    assert doc["registration"] == registration_rule_name()
    assert doc["defaults"] == DEFAULTS


def test_pool_refuses_runs_of_different_defaults(suite, tmp_path):
    # antipodal's look-ahead weight differs between NBV_DEFAULTS=session10 and session 11's
    # defaults: their runs are not one experiment
    a = {"x35": {"block": {"antipodal": {"runs": [_run(2)], "scanner_seeds": [0],
                                         "defaults": "session11"}}}}
    b = {"x35": {"block": {"antipodal": {"runs": [_run(3)], "scanner_seeds": [1],
                                         "defaults": "session10"}}}}
    c = {"x35": {"block": {"antipodal": {"runs": [_run(3)], "scanner_seeds": [2]}}}}
    d = {"x35": {"block": {"antipodal": {"runs": [_run(2)], "scanner_seeds": [3],
                                         "defaults": "session11"}}}}
    files = _suite_files(tmp_path, a, b, c, d)
    for other in files[1:3]:  # other defaults, or none recorded (a file before session 11)
        with pytest.raises(ValueError, match="same defaults"):
            suite.pool([str(files[0]), str(other)])
    pooled = suite.pool([str(files[0]), str(files[3])])["x35"]["block"]["antipodal"]
    assert pooled["defaults"] == "session11" and pooled["scanner_seeds"] == [0, 3]
