"""scripts/second_view_study.py: its summary's arithmetic on hand-made rows (no run is made),
its registrability terms on a real occupancy grid, and its rows and replay against the loop."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(ROOT / "scripts"))
    spec = importlib.util.spec_from_file_location("second_view_study",
                                                  ROOT / "scripts" / "second_view_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(obj, initial, cand, score, success, chosen=False, accepted=True, z=0.7, **terms):
    row = dict(condition="x35", object=obj, initial=initial, cand=cand, chosen=chosen,
               feasible=True, dir=[float(np.sqrt(1 - z * z)), 0.0, z], dir0=[0.0, 0.7, 0.7],
               score=score, one=score, two=0.0, ig=0.0, overlap=0.0, reg_share=0.5,
               reg_weakest=0.01, accepted=accepted, rule="accepted", success=success)
    row.update(terms)
    return row


def test_auc_ranks_and_refuses_one_class(study):
    assert study._auc([1, 2, 3, 4], [0, 0, 1, 1]) == 1.0
    assert study._auc([4, 3, 2, 1], [0, 0, 1, 1]) == 0.0
    assert study._auc([1, 1, 1, 1], [0, 1, 0, 1]) == 0.5  # ties count half
    assert np.isnan(study._auc([1, 2], [1, 1]))


def test_summary_counts_choices_and_the_gate(study, capsys):
    rows = [
        # block from 1: the chosen (best-scored) candidate completes the grasp
        _row("block", 1, 2, 0.9, True, chosen=True), _row("block", 1, 3, 0.1, False),
        # the can from 1: the best-scored one does not register; the gate removes it
        _row("YcbPottedMeatCan", 1, 2, 0.9, False, chosen=True, accepted=False, reg_share=0.0),
        _row("YcbPottedMeatCan", 1, 3, 0.5, True),
        # infeasible candidates are not among the choices
        {**_row("YcbPottedMeatCan", 1, 4, 2.0, True), "feasible": False},
    ]
    study.summary(rows, gate=("reg_share", 0.1))
    out = capsys.readouterr().out
    assert "## tuning: 1 first decisions, 2 feasible candidates" in out
    assert "## held out: 1 first decisions, 2 feasible candidates" in out
    assert "block: the choice completes 1 of 1, the best-scored with reg_share >= 0.1 1" in out
    assert ("YcbPottedMeatCan: the choice completes 0 of 1, the best-scored with "
            "reg_share >= 0.1 1") in out


def test_summary_rescales_by_a_term(study, capsys):
    # the can from 1: the best-scored candidate would barely register (share 0.01 of the
    # 1/30 gate scales 0.9 to 0.27), the runner-up (0.5, well above the gate) wins
    rows = [_row("YcbPottedMeatCan", 1, 2, 0.9, False, chosen=True, reg_share=0.01),
            _row("YcbPottedMeatCan", 1, 3, 0.5, True, reg_share=0.2),
            _row("block", 1, 2, 0.9, True, chosen=True), _row("block", 1, 3, 0.5, False)]
    study.summary(rows, scale=("reg_share", 1 / 30))
    out = capsys.readouterr().out
    assert ("YcbPottedMeatCan: the choice completes 0 of 1, the best by score x "
            "min(1, reg_share / 0.0333333) 1") in out
    assert "block: the choice completes 1 of 1, the best by score x min(1, reg_share" in out


def _patch_seen_from(d):
    """``antipodal`` after one scan of a flat 40 x 40 mm top face at z = 20 mm from unit
    direction ``d``."""
    from common.params import LoopParams
    from services.planner.planner import make_strategy
    from services.planner.strategies import Observation

    g = np.linspace(-0.02, 0.02, 41)
    P = np.array([[x, y, 0.02] for x in g for y in g])
    strategy = make_strategy("antipodal", LoopParams())
    d = np.asarray(d, float)
    strategy.observe(Observation(row=0, accepted=True, direction=d, points=P,
                                 view_dirs=np.tile(d, (len(P), 1)), mu=0.5, max_width_m=0.14))
    return strategy


def test_registrability_share_is_the_strategys(study):
    # the study's reg_share is the factor antipodal's opt-in registrable_share scales by
    strategy = _patch_seen_from([0.6, 0.0, 0.8])
    D = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-0.6, 0.0, 0.8]])
    front = strategy.grid.front_images(D)
    np.testing.assert_array_equal(study.registrability(strategy, D)["reg_share"],
                                  strategy.registrable(D, front))


def test_registrability_sees_the_model_from_above_not_from_below(study):
    strategy = _patch_seen_from([0.0, 0.0, 1.0])
    D = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    reg = study.registrability(strategy, D)
    assert reg["reg_occ"][0] > 0 and reg["reg_occ"][1] == 0
    assert 0 < reg["reg_share"][0] <= 1 and reg["reg_share"][1] == 0
    # one plane fixes three of six directions: its weakest direction is below the ratio at
    # which registration counts a direction as constrained
    from common.params import RegistrationParams

    assert reg["reg_weakest"][0] < RegistrationParams().min_eigen_ratio
    # the study's front share is the grid's (the term antipodal scales its score by)
    np.testing.assert_array_equal(reg["reg_front"], strategy.grid.front_share(D))
    assert reg["reg_front"][0] > reg["reg_front"][1]


@pytest.fixture(scope="module")
def block_rows(study):
    """The block from azimuth 0 (view 1) at ``x35``: every other cell as the second view."""
    return study.study("x35", ["block"], initial="0")


def test_a_study_row_is_what_taking_that_view_gives(block_rows):
    # every other cell is tried once; the one the strategy chose is marked, and a candidate
    # completes the grasp only if it registered
    rows = block_rows
    assert len(rows) == 16 and {r["initial"] for r in rows} == {1}
    assert sorted(r["cand"] for r in rows) == list(range(2, 18))
    assert sum(r["chosen"] for r in rows) == 1
    assert all(r["accepted"] for r in rows if r["success"])
    assert any(r["success"] for r in rows)  # the oracle needs 2 views here
    assert all(0.0 <= r["reg_share"] <= 1.0 and 0.0 <= r["one"] <= 1.0 for r in rows)


def test_the_replay_chooses_what_the_loop_chooses(study, block_rows):
    # the replay's first choice is the study's recorded one and the in-process loop's second
    # view (the same planner core), and its counts are that row's labels
    from services.planner.loop import run_search
    from services.planner.planner import make_strategy

    cond = study.nbv_suite.SUITE["x35"]
    loop, perc = study.nbv_suite.params(cond, "executable")
    scanner = study.nbv_suite.make_scanner("block", cond, 0)
    trace = run_search(scanner, scanner.view_sphere.index_of(1),
                       make_strategy("antipodal", loop), loop, perc)
    chosen = next(r for r in block_rows if r["chosen"])
    assert trace.result.views[1]["id"] == chosen["cand"]
    per = study.replay(block_rows)
    assert set(per) == {"block"}
    c = per["block"]
    assert (c["first_views"], c["chosen_registers"], c["chosen_completes"]) == (
        1, int(chosen["accepted"]), int(chosen["success"]))
    assert c["some_view_completes"] == 1
    best = max((r for r in block_rows if r["accepted"]), key=lambda r: r["score"])
    assert c["best_registered_completes"] == int(best["success"])
    assert c["refusals"] == 0 and c["completes_at_registered"] == int(chosen["success"])


def test_the_replay_follows_a_refusal_to_the_next_choice(study, block_rows):
    # recorded as refused, the chosen view costs one refusal; the planner then takes another
    # view, whose own labels decide the rest
    first = next(r for r in block_rows if r["chosen"])
    rows = [dict(r, accepted=False, rule="kinematic-bound", success=False)
            if r["cand"] == first["cand"] else r for r in block_rows]
    c = study.replay(rows)["block"]
    assert (c["chosen_registers"], c["chosen_completes"], c["refusals"]) == (0, 0, 1)
    assert c["completes_at_registered"] in (0, 1)
    # every other view refused too: the replay stops after MAX_REFUSALS, nothing completes
    rows = [dict(r, accepted=False, rule="distinct", success=False) for r in block_rows]
    c = study.replay(rows)["block"]
    assert c["refusals"] == study.MAX_REFUSALS and c["completes_at_registered"] == 0
    assert study.replay_table({"block": c}).splitlines()[2].startswith("| block | 1 | 0.00 |")
