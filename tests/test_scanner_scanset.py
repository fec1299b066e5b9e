"""The real Stanford bunny scans: poses, placement, agreement with the zippered mesh, replay."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from common.geometry import invert_T, transform_points
from services.scanner.objects import ScanSetObject, load_object
from services.scanner.scanner import Scanner

pytestmark = pytest.mark.data

#: PROVENANCE.md's table: viewing direction of each scan (azimuth, elevation), degrees.
PROVENANCE_AZEL = {"bun000": (0.0, 0.0), "bun045": (34.3, 0.7), "bun090": (90.2, 0.0),
                   "bun180": (180.1, -0.2), "bun270": (270.0, -0.2), "bun315": (314.8, 0.0),
                   "top2": (153.8, 42.8), "top3": (78.7, 61.4), "chin": (324.0, -50.0),
                   "ear_back": (146.5, -27.6)}


@pytest.fixture(scope="module")
def bunny(data_dir) -> ScanSetObject:
    return load_object(str(data_dir / "stanford-bunny-scans"), up="y")


def test_ten_scans_load_in_conf_order_with_their_directions(bunny):
    names = [v.name for v in bunny.views]
    assert names == ["bun000", "bun045", "bun090", "bun180", "bun270", "top2", "top3",
                     "bun315", "chin", "ear_back"]
    assert sum(len(v.points) for v in bunny.views) == 362_272  # Stanford's figure
    for v in bunny.views:
        az, el = PROVENANCE_AZEL[v.name]
        assert (v.azimuth_deg - az + 180) % 360 - 180 == pytest.approx(0.0, abs=0.1), v.name
        assert v.elevation_deg == pytest.approx(el, abs=0.1), v.name
        np.testing.assert_allclose(v.T_world_sensor[:3, :3].T @ v.T_world_sensor[:3, :3],
                                   np.eye(3), atol=1e-9)
        assert 0.4e-3 < v.spacing_m < 0.7e-3  # native ~0.5 mm


def test_each_scan_lies_on_the_zippered_mesh(bunny, data_dir):
    mesh = o3d.io.read_triangle_mesh(str(data_dir / "stanford-bunny-mesh" / "bun_zipper.ply"))
    tree = cKDTree(transform_points(bunny.T_world_file, np.asarray(mesh.vertices)))
    for i, v in enumerate(bunny.views):
        d, _ = tree.query(bunny.points_world(i)[::4])
        assert np.median(d) < 1e-3, f"{v.name}: median distance {np.median(d) * 1e3:.2f} mm"


def test_the_wrong_conf_convention_would_misalign(bunny, data_dir):
    """Guards the R.T reading: applying R instead moves bun045 tens of mm off bun000."""
    ref = cKDTree(bunny.points_world(0))
    v = bunny.views[1]
    T_file_scan = invert_T(bunny.T_world_file) @ v.T_world_sensor
    wrong = T_file_scan.copy()
    wrong[:3, :3] = T_file_scan[:3, :3].T
    good = transform_points(v.T_world_sensor, v.points[::8])
    bad = transform_points(bunny.T_world_file @ wrong, v.points[::8])
    assert np.median(ref.query(good)[0]) < 1e-3
    assert np.median(ref.query(bad)[0]) > 10e-3


def test_placement_puts_the_bunny_on_the_table(bunny):
    world = np.concatenate([bunny.points_world(i) for i in range(len(bunny.views))])
    # One stray return of ear_back lies 10 mm below everything else; it must not set the
    # table, and it is the only point below it.
    assert np.sum(world[:, 2] < -1e-9) == 1
    assert np.percentile(world[:, 2], 0.01) < 1e-3
    assert 145e-3 < np.ptp(np.percentile(world[:, 2], [0.01, 99.99])) < 165e-3


def test_replay_through_the_scanner(bunny):
    scanner = Scanner(bunny, pose_sigma_m=0.0, pose_sigma_deg=0.0)
    assert scanner.view_sphere.name == "scanset"
    views = scanner.views()
    assert [v["id"] for v in views] == list(range(10)) and views[6]["name"] == "top3"
    scan = scanner.capture(0)
    assert scan.spacing_m == pytest.approx(1e-3)
    # Resampled from ~0.5 mm to a 1 mm grid: fewer points, coarser than native, all real.
    assert 0.2 < len(scan.points) / len(bunny.views[0].points) < 0.45
    xy = cKDTree(scan.points[:, :2]).query(scan.points[:, :2], k=2)[0][:, 1]
    assert 0.65e-3 < np.median(xy) < 1.2e-3  # native: 0.52 mm
    native = cKDTree(bunny.views[0].points)
    assert native.query(scan.points)[0].max() == 0.0
    np.testing.assert_array_equal(scan.T_world_sensor, bunny.views[0].T_world_sensor)
    same = scanner.capture((PROVENANCE_AZEL["top3"][0] + 0.5, PROVENANCE_AZEL["top3"][1]))
    assert same.view_id == 6
    with pytest.raises(KeyError, match="no view within 1.0 deg"):
        scanner.capture((10.0, 10.0))
    above = Scanner(bunny, min_elevation_deg=-1.0)
    assert [v["name"] for v in above.views()] == ["bun000", "bun045", "bun090", "bun180",
                                                  "bun270", "top2", "top3", "bun315"]
    with pytest.raises(KeyError):
        above.capture(8)  # chin, from below
