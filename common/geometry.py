"""SE(3) helpers and viewing-direction conventions.

Conventions (used everywhere in the project):

* World frame: z up, the object rests on the table plane ``z = 0``.
* Azimuth is measured in the table plane from +x towards +y; elevation is the
  angle above the table plane (0 = horizon, 90 deg = straight down from above).
* A *viewing direction* ``d`` is the unit vector from the object towards the
  sensor. The sensor looks along ``-d``.
* Poses are ``(4, 4) float64`` homogeneous matrices named ``T_<to>_<from>``:
  ``p_world = T_world_sensor @ p_sensor``.
* Angles are radians inside the code; functions that take degrees say so in
  their name or with a ``degrees=True`` flag.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "as_points",
    "direction_from_azel",
    "azel_from_direction",
    "make_T",
    "invert_T",
    "transform_points",
    "rotation_angle",
    "perturb_pose",
    "sensor_pose_from_direction",
]


def as_points(points, name: str = "points", allow_empty: bool = True) -> np.ndarray:
    """Coerce ``points`` to a finite ``(n, 3) float64`` array or raise ``ValueError``.

    The error names what was expected and what arrived.
    """
    arr = np.asanyarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (n, 3) array of float, got shape {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one point, got an empty (0, 3) array")
    if np.isfinite(arr).all():  # the common case, ~25x cheaper than the row-wise test
        return arr
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{name}: expected finite coordinates, got {int(bad.sum())} row(s) with NaN or Inf "
            f"(first at row {int(np.flatnonzero(bad)[0])})"
        )
    return arr


def direction_from_azel(azimuth, elevation, degrees: bool = False) -> np.ndarray:
    """Unit viewing direction(s) from azimuth and elevation.

    Parameters
    ----------
    azimuth, elevation : float or (n,) array
        Angles; radians unless ``degrees=True``.

    Returns
    -------
    (3,) or (n, 3) float64
        ``(cos el cos az, cos el sin az, sin el)``.
    """
    az = np.asanyarray(azimuth, dtype=np.float64)
    el = np.asanyarray(elevation, dtype=np.float64)
    if degrees:
        az, el = np.deg2rad(az), np.deg2rad(el)
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)


def azel_from_direction(direction, degrees: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth in ``[0, 2 pi)`` and elevation in ``[-pi/2, pi/2]`` of direction(s).

    The azimuth of a vertical direction is reported as 0.
    """
    d = np.asanyarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    el = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
    horiz = np.hypot(d[..., 0], d[..., 1])
    az = np.where(horiz < 1e-9, 0.0, np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * np.pi))
    # Round-off must not turn 359.9999999 deg into a separate cell from 0 deg.
    az = np.where(np.isclose(az, 2 * np.pi, atol=1e-9), 0.0, az)
    if degrees:
        return np.rad2deg(az), np.rad2deg(el)
    return az, el


def make_T(R=None, t=None) -> np.ndarray:
    """Homogeneous ``(4, 4)`` transform from a ``(3, 3)`` rotation and ``(3,)`` translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asanyarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asanyarray(t, dtype=np.float64)
    return T


def invert_T(T) -> np.ndarray:
    """Inverse of a rigid transform (no general matrix inverse)."""
    T = np.asanyarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def cross_rows(a, b) -> np.ndarray:
    """Row-wise cross product of two ``(n, 3)`` arrays (``np.cross``'s result, ~3x faster)."""
    out = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def max_extent(points) -> float:
    """Largest extent of ``(n, 3)`` points along a world axis (0 for none)."""
    P = np.asanyarray(points, dtype=np.float64)
    return max(float(np.ptp(P[:, i])) for i in range(3)) if len(P) else 0.0


def contact_axes(p1, p2, who: str) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes ``(p2 - p1) / |p2 - p1|`` and widths of ``(k, 3)`` contact pairs;
    ``ValueError`` naming ``who`` if a pair coincides."""
    axis = np.asarray(p2, dtype=np.float64) - np.asarray(p1, dtype=np.float64)
    width = np.linalg.norm(axis, axis=1)
    if (width <= 0).any():
        raise ValueError(f"{who}: expected distinct contacts, got {int((width <= 0).sum())} "
                         f"pair(s) with p1 == p2")
    return axis / width[:, None], width


def transform_points(T, points) -> np.ndarray:
    """Apply ``(4, 4)`` transform ``T`` to ``(n, 3)`` points."""
    P = np.asanyarray(points, dtype=np.float64)
    T = np.asanyarray(T, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def rotation_angle(R) -> float:
    """Rotation angle (radians, in ``[0, pi]``) of a ``(3, 3)`` rotation or ``(4, 4)`` transform."""
    R = np.asanyarray(R, dtype=np.float64)[:3, :3]
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def perturb_pose(T, rng: np.random.Generator, trans_sigma: float, rot_sigma: float) -> np.ndarray:
    """Return ``T`` composed with a random rigid error (robot kinematic inaccuracy).

    Parameters
    ----------
    T : (4, 4) float64
        True pose ``T_world_sensor``.
    rng : numpy Generator
        Seeded source of randomness.
    trans_sigma : float
        Standard deviation of the translation error per axis, metres.
    rot_sigma : float
        Standard deviation of the rotation error per axis (rotation vector), radians.
    """
    dR = Rotation.from_rotvec(rng.normal(0.0, rot_sigma, 3)).as_matrix()
    dt = rng.normal(0.0, trans_sigma, 3)
    return make_T(dR, dt) @ np.asanyarray(T, dtype=np.float64)


def sensor_pose_from_direction(direction, target=(0.0, 0.0, 0.0), standoff: float = 0.3,
                               roll: float = 0.0) -> np.ndarray:
    """``T_world_sensor`` of a sensor at ``target + standoff * d`` looking along ``-d``.

    The sensor frame's +z axis is ``d`` (the scanner looks down its own -z, as in
    the Stanford scans); +x is horizontal (the scan-line direction), so the pose
    has the report's five degrees of freedom (x, y, z, rotation about x and z)
    unless ``roll`` (radians, about the viewing axis) is given.
    """
    d = np.asanyarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(up, d)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: scan lines along world +y
        x = np.array([0.0, 1.0, 0.0])
        x = x - d * (x @ d)
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    R = np.stack([x, y, d], axis=1)
    if roll:
        R = R @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
    return make_T(R, np.asanyarray(target, dtype=np.float64) + standoff * d)
