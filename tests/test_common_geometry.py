"""Geometry conventions and view spheres, against hand-known answers."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import (
    as_points,
    azel_from_direction,
    cross_rows,
    direction_from_azel,
    invert_T,
    make_T,
    max_extent,
    perturb_pose,
    rotation_angle,
    sensor_pose_from_direction,
    transform_points,
)
from common.viewsphere import make_view_sphere, report_table_to_azel


def test_azel_directions_by_hand():
    assert np.allclose(direction_from_azel(0, 0, degrees=True), [1, 0, 0])
    assert np.allclose(direction_from_azel(90, 0, degrees=True), [0, 1, 0])
    assert np.allclose(direction_from_azel(123, 90, degrees=True), [0, 0, 1])
    s = np.sqrt(0.5)
    assert np.allclose(direction_from_azel(180, 45, degrees=True), [-s, 0, s])


def test_azel_round_trip():
    rng = np.random.default_rng(1)
    az = rng.uniform(0, 360, 200)
    el = rng.uniform(-89, 89, 200)
    a2, e2 = azel_from_direction(direction_from_azel(az, el, degrees=True), degrees=True)
    assert np.allclose(a2, az) and np.allclose(e2, el)


def test_transforms():
    R = make_T(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [1, 2, 3])
    p = np.array([[1.0, 0, 0]])
    assert np.allclose(transform_points(R, p), [[1, 3, 3]])
    assert np.allclose(invert_T(R) @ R, np.eye(4))
    assert np.isclose(np.degrees(rotation_angle(R)), 90)


def test_sensor_pose_looks_at_target():
    for az, el in [(0, 0), (135, 45), (0, 90), (270, 10)]:
        d = direction_from_azel(az, el, degrees=True)
        T = sensor_pose_from_direction(d, target=[0, 0, 0.02], standoff=0.3)
        assert np.allclose(T[:3, 2], d)
        assert np.allclose(T[:3, 3], [0, 0, 0.02] + 0.3 * d)
        assert np.isclose(np.linalg.det(T[:3, :3]), 1)
        assert abs(T[2, 0]) < 1e-12  # scan lines horizontal: 5 degrees of freedom


def test_perturb_pose_statistics():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    errs = np.array([perturb_pose(T, rng, 0.002, np.radians(1))[:3, 3] for _ in range(2000)])
    assert np.allclose(errs.std(axis=0), 0.002, rtol=0.1)


def test_as_points_errors():
    with pytest.raises(ValueError, match=r"expected an \(n, 3\) array of float, got shape \(4,\)"):
        as_points(np.zeros(4))
    with pytest.raises(ValueError, match="1 row"):
        as_points([[0, 0, np.nan], [0, 0, 0]])
    with pytest.raises(ValueError, match="at least one point"):
        as_points(np.zeros((0, 3)), allow_empty=False)


def test_as_points_names_the_first_bad_row():
    P = np.zeros((5, 3))
    P[3, 1], P[4, 0] = np.inf, np.nan
    with pytest.raises(ValueError, match=r"2 row\(s\) with NaN or Inf \(first at row 3\)"):
        as_points(P)


def test_fast_row_helpers_equal_numpy():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(1001, 3)), rng.normal(size=(1001, 3))
    assert np.array_equal(cross_rows(a, b), np.cross(a, b))
    assert max_extent(a) == float(np.ptp(a, axis=0).max())
    assert max_extent(np.zeros((0, 3))) == 0.0


def test_report17_numbering_matches_table_a1():
    s = make_view_sphere("report17")
    assert len(s) == 17 and list(s.ids) == list(range(1, 18))
    # Table A.1: index 1 = az 0 "45", 2 = az 0 "90" (horizon), 17 = "0 0" (top).
    assert (s.azimuth_deg[0], s.elevation_deg[0]) == (0.0, 45.0)
    assert (s.azimuth_deg[1], s.elevation_deg[1]) == (0.0, 0.0)
    assert s.elevation_deg[16] == 90.0
    assert (s.azimuth_deg[5], s.elevation_deg[5]) == (90.0, 0.0)  # id 6: sees the end face
    assert (s.azimuth_deg[13], s.elevation_deg[13]) == (270.0, 0.0)  # id 14
    assert report_table_to_azel(0, 90) == (0.0, 0.0)
    assert report_table_to_azel(0, 0) == (0.0, 90.0)
    assert s.index_of(9) == 8 and s.index_of((180, 45)) == 8


def test_grid5_has_1297_cells():
    s = make_view_sphere("grid5")
    assert len(s) == 1297
    assert s.elevation_deg.max() == 90 and s.elevation_deg.min() == 0


def test_geodesic_is_near_uniform_hemisphere():
    s = make_view_sphere("geodesic2")
    assert (s.elevation_deg >= -1e-6).all() and np.isclose(s.elevation_deg.max(), 90)
    dots = s.directions @ s.directions.T
    np.fill_diagonal(dots, -1)
    nn = np.degrees(np.arccos(dots.max(axis=1)))
    assert nn.max() / nn.min() < 1.5


def test_elevation_limits():
    s = make_view_sphere("grid5", min_elevation_deg=10, max_elevation_deg=60)
    assert s.elevation_deg.min() == 10 and s.elevation_deg.max() == 60
    assert len(s) == 72 * 11
    with pytest.raises(ValueError, match="no cell"):
        make_view_sphere("report17", min_elevation_deg=50, max_elevation_deg=80)
    with pytest.raises(ValueError, match="unknown view sphere"):
        make_view_sphere("cube")
