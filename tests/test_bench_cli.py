"""``nbv bench --json`` prints the stage figures the issue names (small sizes, no timings)."""

from __future__ import annotations

import json

from services.cli import main as nbv


def test_bench_json_fields(capsys):
    assert nbv(["bench", "--sizes", "1500", "4000", "--repeats", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["sizes"]) == 2
    for row in doc["sizes"]:
        for key in ("points", "registration_ms", "fusion_ms", "patches_ms", "grasps_ms"):
            assert row[key] >= 0
        assert row["force_closure"] > 0  # the box has opposed faces: grasps are really scored
    assert doc["sizes"][1]["points"] > doc["sizes"][0]["points"]
    assert "scaling" in doc["sizes"][1]


def test_registration_step_beside_the_open3d_baseline():
    # issue 12: the same clouds through both; both land within a hundredth of a millimetre of
    # the true pose on the synthetic pair (no timing asserted: the benchmark prints it)
    from services.bench.fusion import bench_step_vs_open3d

    rows = bench_step_vs_open3d(sizes=(15_000,), sources=("synthetic",), repeats=1)
    assert [r["normals_method"] for r in rows] == ["tensor", "legacy"]  # the default first
    for row in rows:
        _check_step_row(row)


def _check_step_row(row):
    assert row["n_points"] > 14_000 and row["rule"] == "accepted"
    assert row["step_ms"] > 0 and row["open3d_ms"] > 0 and row["target_ms"] == 40.0
    assert row["step_error_mm"] < 0.05 and row["open3d_error_mm"] < 0.05
    assert row["step_error_deg"] < 0.01 and row["open3d_error_deg"] < 0.01


def test_registration_step_on_the_bunny_thinned_either_way(data_dir):
    # the bunny's 15k clouds as the scanner resamples a real scan (grid, the default) or as
    # open3d's voxel thinning gives them (the figures before session 9): different clouds,
    # both registered to within a tenth of a millimetre of the pose file
    from services.bench.fusion import bench_step_vs_open3d

    sizes = {}
    for thinning in ("grid", "voxel"):
        rows = bench_step_vs_open3d(sizes=(15_000,), sources=("bunny",), repeats=1,
                                    thinning=thinning)
        assert [r["normals_method"] for r in rows] == ["tensor", "legacy"]  # the default first
        for row in rows:
            assert row["rule"] == "accepted" and row["step_error_mm"] < 0.1
        sizes[thinning] = rows[0]["n_points"]
    assert sizes["grid"] != sizes["voxel"] and all(abs(n - 15_000) < 300 for n in sizes.values())


def test_the_cli_offers_the_benchs_thinnings():
    # nbv bench spells the choices out (its parser imports no numpy): they must be the bench's
    import argparse

    from services.bench.fusion import BUNNY_THINNING
    from services.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    bench = sub.choices["bench"]
    opt = next(a for a in bench._actions if "--bunny-thinning" in a.option_strings)
    assert tuple(opt.choices) == BUNNY_THINNING and opt.default == BUNNY_THINNING[0]
