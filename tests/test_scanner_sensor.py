"""The orthographic range-sensor model: point counts, grazing limit, table, noise, dropout."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import pytest

from common.geometry import sensor_pose_from_direction, transform_points
from common.params import SensorModel
from common.viewsphere import REPORT17_TABLE
from services.scanner.objects import load_object
from services.scanner.scanner import Scanner
from services.scanner.sensor import (
    TABLE_EPS_M,
    RayScene,
    grid_resample,
    replay_view,
    simulate_view,
)

#: Report Table A.1, wooden-block column, ids 1..17.
TABLE_A1_BLOCK = (4054, 2950, 3674, 3276, 3039, 1900, 3360, 3253, 3436, 2861, 3306, 3220,
                  3307, 1886, 3961, 3336, 2892)


@pytest.fixture(scope="module")
def block():
    return load_object("block")


@pytest.fixture(scope="module")
def block_scene(block):
    return RayScene.from_mesh(block)


def _pose(obj, az, el):
    from common.geometry import direction_from_azel

    return sensor_pose_from_direction(direction_from_azel(az, el, degrees=True),
                                      target=obj.centre, standoff=0.3)


def test_sensor_model_rejects_bad_settings():
    for field, bad in [("spacing_m", 0.0), ("noise_sigma_m", -1e-6), ("grazing_limit_deg", 95),
                       ("dropout_patches", -1), ("dropout_radius_m", 0.0),
                       ("standoff_m", float("nan")), ("dropout_patches", 1.5)]:
        with pytest.raises(ValueError, match=f"SensorModel.{field}: expected"):
            SensorModel(**{field: bad})


def test_block_counts_match_the_reports_table_a1():
    scanner = Scanner("block", seed=0)
    counts = {i: len(scanner.capture(i).points) for i in range(1, 18)}
    rows = [f"{i:>3} {a:>5.0f} {v:>5.0f} {counts[i]:>6} {TABLE_A1_BLOCK[i - 1]:>6} "
            f"{100 * (counts[i] / TABLE_A1_BLOCK[i - 1] - 1):+6.1f}%"
            for i, a, v in sorted(REPORT17_TABLE)]
    print("\nid   az  from-vertical  ours  report  diff\n" + "\n".join(rows))
    mean = np.mean(list(counts.values()))
    print(f"mean {mean:.0f} vs {np.mean(TABLE_A1_BLOCK):.0f}")
    assert abs(mean / 3159 - 1) <= 0.20
    assert abs(counts[17] / 2892 - 1) <= 0.10  # top view: the 67 x 44 face
    assert abs(counts[2] / 2950 - 1) <= 0.10  # horizon, az 0: the 67 x 43 face
    for i in (6, 14):  # horizon, az 90 / 270: only the 44 x 43 end face
        assert abs(counts[i] / 1892 - 1) <= 0.03
        P = scanner.capture(i).points
        np.testing.assert_allclose(np.ptp(P[:, :2], axis=0), [43.0e-3, 42.0e-3], atol=1.01e-3)
        assert np.ptp(P[:, 2]) < 0.2e-3  # one flat face, seen square on


def test_top_view_grid_count_is_exact(block, block_scene):
    """A 44 x 67 mm face on a 1 mm grid at any sub-spacing offset: 44..45 x 67..68 samples."""
    T = _pose(block, 0.0, 90.0)
    for seed in range(5):
        P = simulate_view(block_scene, T, SensorModel(), np.random.default_rng(seed))
        nx, ny = (len(np.unique(np.round(P[:, k] * 1e4))) for k in (0, 1))
        assert len(P) == nx * ny and {nx, ny} <= {44, 45, 67, 68}, (nx, ny)
        # The grid is fixed in the sensor frame: one sub-spacing offset for every point.
        frac = np.mod(P[:, :2] / 1e-3, 1.0)
        assert np.ptp(frac, axis=0).max() < 1e-6
        z = transform_points(T, P)[:, 2]
        assert abs(np.mean(z) - 0.043) < 3e-6


def test_grazing_limit_is_a_hard_cut_at_the_faces_angle(block, block_scene):
    """From az 0 / el 45 the block shows two faces, both exactly 45 deg from the ray."""
    T = _pose(block, 0.0, 45.0)
    rng = np.random.default_rng
    assert len(simulate_view(block_scene, T, SensorModel(grazing_limit_deg=44.0), rng(0))) == 0
    assert len(simulate_view(block_scene, T, SensorModel(grazing_limit_deg=46.0), rng(0))) > 4000


def test_table_returns_nothing_and_blocks_views_from_below(block, block_scene):
    for az in (0.0, 90.0, 200.0):
        T = _pose(block, az, 0.0)
        P = simulate_view(block_scene, T, SensorModel(noise_sigma_m=1e-4),
                          np.random.default_rng(1))
        assert len(P) > 1500
        assert transform_points(T, P)[:, 2].min() > TABLE_EPS_M
    below = _pose(block, 0.0, -20.0)
    assert len(simulate_view(block_scene, below, SensorModel(), np.random.default_rng(0))) == 0


def test_dropout_removes_discs(block, block_scene):
    T = _pose(block, 0.0, 90.0)
    full = simulate_view(block_scene, T, SensorModel(), np.random.default_rng(4))
    dark = simulate_view(block_scene, T, SensorModel(dropout_patches=3, dropout_radius_m=4e-3),
                         np.random.default_rng(4))
    kept = {tuple(np.round(p, 9)) for p in dark}
    assert kept <= {tuple(np.round(p, 9)) for p in full}
    removed = len(full) - len(dark)
    # Three discs of 4 mm radius on a 1 mm grid: at most 3 * ~(pi 16 + perimeter) samples.
    assert 20 <= removed <= 3 * 65
    none = simulate_view(block_scene, T, SensorModel(dropout_patches=0), np.random.default_rng(4))
    np.testing.assert_array_equal(none, full)


def test_spacing_far_too_fine_is_refused(block, block_scene):
    with pytest.raises(ValueError, match="spacing too fine"):
        simulate_view(block_scene, _pose(block, 0, 90), SensorModel(spacing_m=1e-6),
                      np.random.default_rng(0))


def test_replay_resamples_to_one_real_point_per_cell():
    g = np.arange(0, 20e-3, 0.25e-3)
    X, Y = np.meshgrid(g, g)
    P = np.column_stack([X.ravel(), Y.ravel(), -0.1 - 1e-3 * X.ravel()])
    T = np.eye(4)
    T[2, 3] = 0.2  # the points are at world z = 0.1, above the table
    out, spacing = replay_view(P, T, 0.25e-3, SensorModel(spacing_m=1e-3),
                               np.random.default_rng(0))
    assert spacing == 1e-3
    assert 400 <= len(out) <= 441  # a 20 x 20 mm patch on a 1 mm grid, any offset
    assert {tuple(p) for p in out} <= {tuple(p) for p in P}
    same, s = replay_view(P, T, 0.25e-3, SensorModel(spacing_m=0.2e-3), np.random.default_rng(0))
    assert s == 0.25e-3 and len(same) == len(P)
    T[2, 3] = 0.1  # now every point is on the table plane: cut
    assert len(replay_view(P, T, 0.25e-3, SensorModel(), np.random.default_rng(0))[0]) == 0


def test_grid_resample_keeps_the_sample_nearest_each_cell_centre_in_scan_order():
    # a 4 x 4 mm patch sampled every 0.25 mm, shuffled: the kept indices are ascending (the
    # input's own order) and each is the sample nearest its 1 mm cell's centre
    g = np.arange(0, 4e-3, 0.25e-3) + 0.05e-3
    X, Y = np.meshgrid(g, g)
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    P = P[np.random.default_rng(1).permutation(len(P))]
    keep = grid_resample(P, 1e-3)
    assert len(keep) == 16 and np.all(np.diff(keep) > 0)
    cell = np.floor(P[:, :2] / 1e-3)
    for i in keep:
        same = np.all(cell == cell[i], axis=1)
        d = np.linalg.norm(P[same, :2] - (cell[i] + 0.5) * 1e-3, axis=1)
        assert np.isclose(np.linalg.norm(P[i, :2] - (cell[i] + 0.5) * 1e-3), d.min())
    # an offset grid keeps other samples; empty input, bad shapes and spacings
    assert set(grid_resample(P, 1e-3, (0.5e-3, 0.5e-3))) != set(keep)
    assert grid_resample(np.zeros((0, 3)), 1e-3).shape == (0,)
    with pytest.raises(ValueError, match=r"expected \(n, 3\) points and a spacing > 0"):
        grid_resample(P[:, :2], 1e-3)
    with pytest.raises(ValueError, match="spacing 0"):
        grid_resample(P, 0)


# --- a real-scan-derived mesh: the YCB foam brick -------------------------------------------

@pytest.fixture(scope="module")
def brick(data_dir):
    return load_object(str(data_dir / "ycb-meshes" / "YcbFoamBrick" /
                            "textured_simple_reoriented.obj"))


@pytest.fixture(scope="module")
def brick_check(brick):
    """An independent ray caster over the same mesh, returning hit depth and triangle id."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(brick.vertices.astype(np.float32)),
                        o3d.core.Tensor(brick.triangles.astype(np.uint32)))
    a, b, c = (brick.vertices[brick.triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    def recast(P, T):
        """Depth below the sensor plane z = 0 and unit normal of the face under each point."""
        origins = transform_points(T, np.column_stack([P[:, :2], np.zeros(len(P))]))
        rays = np.hstack([origins, np.broadcast_to(-T[:3, 2], origins.shape)])
        out = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        ids = out["primitive_ids"].numpy().astype(np.int64)
        return out["t_hit"].numpy().astype(np.float64), normals[ids]

    return recast


BRICK_VIEWS = [(0.0, 0.0), (30.0, 20.0), (135.0, 45.0), (250.0, 70.0), (0.0, 90.0)]


def test_brick_has_no_point_below_the_table(brick):
    scene = RayScene.from_mesh(brick)
    for az, el in BRICK_VIEWS:
        T = _pose(brick, az, el)
        P = simulate_view(scene, T, SensorModel(noise_sigma_m=1e-4), np.random.default_rng(2))
        assert len(P) > 1000
        assert transform_points(T, P)[:, 2].min() > 0.0


def test_brick_has_no_point_beyond_the_grazing_limit(brick, brick_check):
    scene = RayScene.from_mesh(brick)
    steep_seen = 0
    for az, el in BRICK_VIEWS:
        T = _pose(brick, az, el)
        for limit, check in ((75.0, True), (90.0, False)):
            P = simulate_view(scene, T, SensorModel(grazing_limit_deg=limit),
                              np.random.default_rng(3))
            t, n = brick_check(P, T)
            angle = np.degrees(np.arccos(np.clip(np.abs(n @ T[:3, 2]), 0, 1)))
            if check:
                assert angle.max() <= 75.0 + 1e-3, (az, el, angle.max())
            else:
                steep_seen += int(np.sum(angle > 75.0))
    assert steep_seen > 100  # the cut has something to remove


@pytest.mark.parametrize("sigma", [15e-6, 1e-4])
def test_brick_noise_is_gaussian_along_the_ray_with_the_set_sigma(brick, brick_check, sigma):
    scene = RayScene.from_mesh(brick)
    residuals = []
    for az, el in BRICK_VIEWS:
        T = _pose(brick, az, el)
        P = simulate_view(scene, T, SensorModel(noise_sigma_m=sigma), np.random.default_rng(5))
        t, _ = brick_check(P, T)
        residuals.append(-P[:, 2] - t)  # measured depth - true depth, same ray
        clean = simulate_view(scene, T, SensorModel(noise_sigma_m=0.0), np.random.default_rng(5))
        tc, _ = brick_check(clean, T)
        assert np.abs(-clean[:, 2] - tc).max() < 2e-6  # noise-free points are on the mesh
    r = np.concatenate(residuals)
    assert len(r) > 10_000
    assert abs(np.std(r) / sigma - 1) < 0.20
    assert abs(np.mean(r)) < 5 * sigma / np.sqrt(len(r)) + 1e-6


def test_scene_is_reused_and_equal_seeds_repeat(brick):
    scanner = Scanner(brick)
    scanner.capture(3)
    scene = scanner.ray_scene
    a, b = scanner.capture((12.5, 33.0)), scanner.capture((12.5, 33.0))
    assert scanner.ray_scene is scene
    np.testing.assert_array_equal(a.points, b.points)
    other = Scanner(brick, dataclasses.replace(SensorModel(), noise_sigma_m=0.0))
    c = other.capture((12.5, 33.0))
    np.testing.assert_array_equal(a.T_world_sensor, c.T_world_sensor)  # pose stream apart
