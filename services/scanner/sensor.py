"""Orthographic laser range-sensor model (the report's Reversa scanner, section 2.1.1).

Rays are parallel to the sensor's -z on a square grid fixed in the sensor frame. Each returns
its first hit only (self-occlusion), and nothing where

* the surface is beyond the grazing limit (the angle between its normal and the reversed ray
  exceeds ``grazing_limit_deg``: the stripe is not seen by both cameras);
* the point is on or below the table (the table is covered in black paper: no return), or
  the ray comes from below the table (which blocks it);
* a seeded dark patch (``dropout_patches`` discs in the sensor's x, y) covers it.

Depth gets Gaussian noise along the ray. Real scan sets are replayed instead, optionally
resampled to a coarser grid in the sensor's x, y.

Beside it, :func:`simulate_depth_view` models a perspective depth camera
(:class:`common.params.DepthCamera`: pinhole rays through each pixel, depth noise growing
with the square of range, no return at grazing angles, at depth edges, or out of range);
:func:`simulate` picks the model of ``SensorModel.kind``.
"""

from __future__ import annotations

import numpy as np

from common.params import SensorModel

__all__ = ["RayScene", "simulate", "simulate_view", "simulate_depth_view", "replay_view",
           "grid_resample", "TABLE_EPS_M", "MAX_RAYS"]

#: Points this close above the table (metres) count as table: the floor threshold of 2.2.2.
TABLE_EPS_M = 1e-4
#: Largest ray grid one view may cast (guards against a spacing far too fine for the object).
MAX_RAYS = 4_000_000




class RayScene:
    """A triangle mesh ready for ray casting (build once, cast many views).

    Parameters
    ----------
    vertices : (n, 3) float64
        World coordinates, metres.
    triangles : (m, 3) int
        Vertex indices.
    """

    def __init__(self, vertices, triangles):
        import open3d as o3d

        V = np.asarray(vertices, dtype=np.float32)
        F = np.asarray(triangles, dtype=np.uint32)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
        lo, hi = V.min(axis=0).astype(np.float64), V.max(axis=0).astype(np.float64)
        #: (8, 3) float64 corners of the world bounding box, metres.
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                 for z in (lo[2], hi[2])])

    @classmethod
    def from_mesh(cls, mesh) -> RayScene:
        """From any object with ``vertices`` and ``triangles`` (e.g. a ``MeshObject``)."""
        return cls(mesh.vertices, mesh.triangles)

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of ``(n, 6)`` rays (origin, unit direction): ``t_hit (n,)`` (inf on a
        miss) and ``normals (n, 3)`` of the triangles hit."""
        import open3d as o3d

        out = self._scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        return (out["t_hit"].numpy().astype(np.float64),
                out["primitive_normals"].numpy().astype(np.float64))


def _grid(lo: float, hi: float, offset: float, spacing: float) -> np.ndarray:
    """Grid coordinates ``(i + offset) * spacing`` covering ``[lo, hi]``."""
    i = np.arange(np.floor(lo / spacing - offset), np.ceil(hi / spacing - offset) + 1)
    return (i + offset) * spacing


def simulate_view(scene: RayScene, T_world_sensor, sensor: SensorModel,
                  rng: np.random.Generator) -> np.ndarray:
    """Ray-cast one orthographic range view.

    Parameters
    ----------
    scene : RayScene
        The object.
    T_world_sensor : (4, 4) float64
        TRUE sensor pose; the sensor looks down its -z.
    sensor : SensorModel
        Spacing, noise, grazing limit, dropout, table height.
    rng : numpy Generator
        Draws, in order: the grid's sub-spacing offset (2 values), the depth noise (one per
        ray hitting the object), then the dropout discs. Same seed, same view -> same points.

    Returns
    -------
    (n, 3) float64
        Points in the sensor frame, metres (z = -depth below the sensor plane).
    """
    T = np.asarray(T_world_sensor, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    s = sensor.spacing_m
    C = (scene.corners - t) @ R  # bounding-box corners in the sensor frame
    offset = rng.random(2)
    gx = _grid(C[:, 0].min(), C[:, 0].max(), offset[0], s)
    gy = _grid(C[:, 1].min(), C[:, 1].max(), offset[1], s)
    if gx.size * gy.size > MAX_RAYS:
        raise ValueError(f"simulate_view: expected at most {MAX_RAYS} rays, got "
                         f"{gx.size} x {gy.size} at spacing {s * 1e3:g} mm (spacing too fine "
                         f"for an object this size)")
    X, Y = (a.ravel() for a in np.meshgrid(gx, gy, indexing="xy"))
    # Start the rays just in front of the object (float32 depth stays precise); nothing
    # behind the sensor plane (z > 0) is seen.
    z0 = min(0.0, float(C[:, 2].max()) + 1e-3)
    origins = t + np.column_stack([X, Y, np.full_like(X, z0)]) @ R.T
    direction = -R[:, 2]
    t_hit, normals = scene.cast(np.hstack([origins, np.broadcast_to(direction, origins.shape)]))
    hit = np.isfinite(t_hit)
    # Winding may be inward or open (holes): only the angle to the ray matters.
    cos = np.abs(normals @ direction)
    hit &= cos >= np.cos(np.deg2rad(sensor.grazing_limit_deg)) - 1e-9
    # A ray leaving the sensor plane below the table meets the table before any object.
    hit &= t[2] + X * R[2, 0] + Y * R[2, 1] > sensor.table_z
    depth = t_hit[hit]
    if sensor.noise_sigma_m > 0:
        depth = depth + rng.normal(0.0, sensor.noise_sigma_m, depth.shape[0])
    P = np.column_stack([X[hit], Y[hit], z0 - depth])
    P = _cut_table(P, T, sensor)
    return _dropout(P, sensor, rng)


def simulate(scene: RayScene, T_world_sensor, sensor: SensorModel,
             rng: np.random.Generator) -> np.ndarray:
    """One view with the model ``sensor.kind`` selects (``laser`` or ``depth``)."""
    if sensor.kind == "depth":
        return simulate_depth_view(scene, T_world_sensor, sensor, rng)
    return simulate_view(scene, T_world_sensor, sensor, rng)


def simulate_depth_view(scene: RayScene, T_world_sensor, sensor: SensorModel,
                        rng: np.random.Generator) -> np.ndarray:
    """Ray-cast one perspective depth-camera view (``sensor.camera``).

    One ray per pixel from the optical centre (the sensor origin) through the pixel centre
    of a pinhole camera (``fx, fy, cx, cy``), along the sensor's -z (the camera's optical
    axis). The table plane ``z = table_z`` is part of the scene: it ends rays that miss the
    object, so the object's outline against the table is a depth edge; its own points are
    cut as the laser's are. No return where

    * the surface normal is further than ``camera.grazing_limit_deg`` from the reversed ray;
    * the depth differs by more than ``camera.edge_jump_m`` from a 4-neighbour pixel's, or a
      neighbour has no depth (stereo matching fails at occlusion edges);
    * the depth (along the optical axis) is outside ``[min_range_m, max_range_m]``;
    * the optical centre is at or below the table (which blocks the view);
    * a seeded dark disc (``dropout_patches``) covers it.

    Depth along the optical axis gets Gaussian noise of sigma ``camera.noise_sigma_m(z)``
    (proportional to ``z^2``); each point moves along its own ray.

    Parameters
    ----------
    scene : RayScene
    T_world_sensor : (4, 4) float64
        TRUE sensor pose; the camera looks down the sensor's -z.
    sensor : SensorModel
        ``camera`` (intrinsics and noise), ``table_z``, dropout.
    rng : numpy Generator
        Draws the depth noise (one per returned pixel), then the dropout discs.

    Returns
    -------
    (n, 3) float64
        Points in the sensor frame, metres (z < 0 in front of the camera), in pixel order.
    """
    cam = sensor.camera
    T = np.asarray(T_world_sensor, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    if t[2] <= sensor.table_z:
        return np.zeros((0, 3))
    cx, cy = cam.principal_point
    u, v = np.meshgrid(np.arange(cam.width_px, dtype=np.float64),
                       np.arange(cam.height_px, dtype=np.float64), indexing="xy")
    # Optical frame: x right, y down, z forward; the sensor frame is (x, -y, -z) of it.
    d_sensor = np.stack([(u - cx) / cam.fx_px, -(v - cy) / cam.fy_px,
                         -np.ones_like(u)], axis=-1).reshape(-1, 3)
    d_unit = d_sensor / np.linalg.norm(d_sensor, axis=1, keepdims=True)
    d_world = d_unit @ R.T
    t_hit, normals = scene.cast(np.hstack([np.broadcast_to(t, d_world.shape), d_world]))
    obj = np.isfinite(t_hit)
    # The table plane ends what misses the object (and what hits it below the table top).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = np.where(d_world[:, 2] < 0, (sensor.table_z - t[2]) / d_world[:, 2], np.inf)
    obj &= t_hit < t_table
    t_any = np.where(obj, t_hit, t_table)
    # Depth along the optical axis: a ray at unit direction d_unit has z = t * |d_unit_z|.
    axial = np.abs(d_unit[:, 2])
    depth = (t_any * axial).reshape(cam.height_px, cam.width_px)
    valid = np.isfinite(depth) & (depth >= cam.min_range_m) & (depth <= cam.max_range_m)
    ok = valid.copy()
    filled = np.where(valid, depth, np.inf)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(filled, shift, axis=axis)
            # np.roll wraps around: the image border has no neighbour there (kept).
            if axis == 0:
                border = (slice(0, 1) if shift == 1 else slice(-1, None), slice(None))
            else:
                border = (slice(None), slice(0, 1) if shift == 1 else slice(-1, None))
            with np.errstate(invalid="ignore"):  # inf - inf where neither has depth
                jump = ~(np.abs(nb - filled) <= cam.edge_jump_m)
            jump[border] = False
            ok &= ~jump
    ok = ok.ravel() & obj
    cos = np.abs(np.einsum("ij,ij->i", normals, d_world))
    ok &= cos >= np.cos(np.deg2rad(cam.grazing_limit_deg)) - 1e-9
    z = depth.ravel()[ok]
    if cam.subpixel > 0 and z.size:
        z = z + rng.normal(0.0, 1.0, z.size) * cam.noise_sigma_m(z)
    P = d_unit[ok] * (z / axial[ok])[:, None]
    P = _cut_table(P, T, sensor)
    return _dropout(P, sensor, rng)


def _cut_table(P: np.ndarray, T: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Drop measured points on or below the table (the report's floor threshold)."""
    z_world = P @ T[2, :3] + T[2, 3]
    return P[z_world > sensor.table_z + TABLE_EPS_M]


def _dropout(P: np.ndarray, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Remove ``dropout_patches`` seeded discs (centred on returned points) in sensor x, y."""
    k = int(sensor.dropout_patches)
    if k == 0 or P.shape[0] == 0:
        return P
    centres = P[rng.choice(P.shape[0], size=min(k, P.shape[0]), replace=False), :2]
    d2 = ((P[:, None, :2] - centres[None]) ** 2).sum(axis=2)
    return P[(d2 > sensor.dropout_radius_m ** 2).all(axis=1)]


def replay_view(points_sensor, T_world_sensor, native_spacing_m: float, sensor: SensorModel,
                rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Replay a real scan: table cut, grid resampling to ``sensor.spacing_m``, dropout.

    Resampling keeps, per ``spacing_m`` cell of the sensor's x, y grid, the real sample
    nearest to the cell centre (no averaging across depth edges). It happens only when the
    spacing is coarser than the scan's native spacing. No noise is added: the data is real.

    Returns
    -------
    points : (n, 3) float64
        Points in the sensor frame, metres.
    spacing_m : float
        Effective spacing: ``max(sensor.spacing_m, native_spacing_m)``.
    """
    P = _cut_table(np.asarray(points_sensor, dtype=np.float64),
                   np.asarray(T_world_sensor, dtype=np.float64), sensor)
    s = sensor.spacing_m
    if s > native_spacing_m and P.shape[0]:
        P = P[grid_resample(P, s, rng.random(2) * s)]
    return _dropout(P, sensor, rng), max(s, float(native_spacing_m))


def grid_resample(points_sensor, spacing_m: float, offset_m=(0.0, 0.0)) -> np.ndarray:
    """Indices of the samples a coarser sensor grid keeps, in their original order.

    Per ``spacing_m`` cell of the sensor's x, y grid (cell edges at ``offset_m + k *
    spacing_m``), the sample nearest to the cell centre; no averaging across depth edges. The
    kept samples stay in the scan's own (raster) order, as a scanner delivers them.

    Parameters
    ----------
    points_sensor : (n, 3) float64
        Points in the sensor frame (the sensor looks down its -z), metres.
    spacing_m : float
        The coarser grid's spacing, metres.
    offset_m : (2,) float
        The grid's x, y offset, metres.

    Returns
    -------
    (m,) int64
        Ascending indices into ``points_sensor``.
    """
    P = np.asarray(points_sensor, dtype=np.float64)
    offset = np.asarray(offset_m, dtype=np.float64)
    s = float(spacing_m)
    if P.ndim != 2 or P.shape[1] != 3 or not s > 0:
        raise ValueError(f"grid_resample: expected (n, 3) points and a spacing > 0, got "
                         f"shape {P.shape} and spacing {spacing_m!r}")
    if P.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cell = np.floor((P[:, :2] - offset) / s)
    d2 = (((cell + 0.5) * s + offset - P[:, :2]) ** 2).sum(axis=1)
    order = np.lexsort((d2, cell[:, 1], cell[:, 0]))
    c = cell[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = (c[1:] != c[:-1]).any(axis=1)
    return np.sort(order[first])
