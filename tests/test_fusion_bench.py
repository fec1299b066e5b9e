"""The benchmark's prepared inputs and timers work (figures are printed, not asserted)."""

from __future__ import annotations

import numpy as np
import pytest

from services.bench.fusion import main, make_case, run, time_fusion, time_registration


def test_synthetic_case_registers_and_fuses():
    case = make_case(2000, "synthetic")
    assert abs(len(case.scan_points) - 2000) < 100
    reg = time_registration(case.state.points, case.scan_points, case.state.normals,
                            spacing_m=case.scan.spacing_m,
                            view_direction=case.scan.view_direction,
                            scan_normals=case.scan_normals, repeats=1)
    assert reg["rule"] == "accepted" and reg["ms_median"] > 0
    fusion = time_fusion(case.state, case.scan, repeats=1)
    # from a start 0.63 mm off, coarse 2.2 mm sampling still ends within a tenth of a spacing
    assert fusion["rule"] == "accepted"
    assert fusion["pose_error_mm"] < 0.1 * case.scan.spacing_m * 1e3
    # 80 % of the area is shared, so about a fifth of the scan is new
    assert len(case.state) < fusion["n_fused"] < len(case.state) + 0.3 * fusion["n_points"]


def test_run_rows_and_cli(capsys):
    rows = run(sizes=(1000,), sources=("synthetic",), repeats=1)
    assert [r["case"] for r in rows] == ["synthetic-1000"] and rows[0]["target_ms"] is None
    assert main(["--sizes", "1000", "--sources", "synthetic", "--repeats", "1"]) == 0
    assert "synthetic-1000" in capsys.readouterr().out


def test_unknown_source_is_refused():
    with pytest.raises(ValueError, match="synthetic"):
        make_case(1000, "teapot")


def test_bunny_case_thins_as_the_scanner_does_in_raster_order(data_dir):
    # grid thinning (the default) keeps real samples in the scans' own order; voxel thinning
    # (the figures before session 9) averages them; both reach the requested size
    import open3d as o3d

    raw = np.asarray(o3d.io.read_point_cloud(
        str(data_dir / "stanford-bunny-scans" / "bun045.ply")).points)
    grid, voxel = make_case(15_000, "bunny"), make_case(15_000, "bunny", thinning="voxel")
    for case in (grid, voxel):
        assert abs(len(case.scan.points) - 15_000) < 300
    index = {tuple(p): i for i, p in enumerate(raw)}
    at = [index.get(tuple(p), -1) for p in grid.scan.points]
    assert min(at) >= 0 and np.all(np.diff(at) > 0)
    assert sum(tuple(p) in index for p in voxel.scan.points) < 0.5 * len(voxel.scan.points)
    with pytest.raises(ValueError, match="thinning"):
        make_case(15_000, "bunny", thinning="random")
