"""Object sources for the scanner: built-in solids, mesh files and real range-scan sets.

``load_object(src)`` accepts

* a built-in name: ``block`` (the report's 67 x 44 x 43 mm wooden block) or ``stone``
  (a smooth, seeded pebble about 46 x 26 x 16 mm);
* a triangle-mesh file open3d reads (PLY, OBJ, STL, OFF, glTF/GLB), in metres;
* a scan-set directory: a Stanford ``.conf`` file or a ``views.json`` manifest next to the
  per-view point files (see docs/scanner.md).

Every source ends up in our world frame (z up) resting on the table ``z = 0`` with the centre
of its x, y bounding box at the origin. Mesh files are put in a stable resting pose (see
:func:`resting_transform`); scan sets are only translated (their shape must not change).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from common.geometry import azel_from_direction, direction_from_azel, make_T, transform_points

__all__ = ["BUILTIN_OBJECTS", "MESH_SUFFIXES", "MANIFEST_NAME", "MeshObject", "ObjectSource",
           "ScanSetObject", "ScanView", "centre_of_mass", "load_object", "resting_transform",
           "up_rotation"]

BUILTIN_OBJECTS = ("block", "stone")
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb")
#: File name of a scan-set manifest (see docs/scanner.md).
MANIFEST_NAME = "views.json"


@dataclass(frozen=True, eq=False)
class MeshObject:
    """A triangle mesh resting on the table, world frame.

    Attributes
    ----------
    name : str
        Built-in name or file stem.
    vertices : (n, 3) float64
        World coordinates, metres; ``min z == 0``.
    triangles : (m, 3) int32
        Vertex indices, wound so that normals point outwards where the mesh is closed.
    source : str
        What was loaded (built-in name or file path).
    T_world_file : (4, 4) float64
        Rigid map from the file frame (after ``scale``) to the world: ``p_world =
        T_world_file @ (scale * p_file)``. The identity for built-ins.
    scale : float
        Factor applied to the file's coordinates.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    source: str
    T_world_file: np.ndarray
    scale: float = 1.0

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` world bounding box: rows min, max (metres)."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` centre of the world bounding box, metres."""
        return self.bounds.mean(axis=0)

    def to_open3d(self):
        """The mesh as an ``open3d.geometry.TriangleMesh`` (with triangle normals)."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))
        mesh.compute_triangle_normals()
        return mesh


def load_object(src: str, scale: float = 1.0, up: str = "z",
                rest: str = "stable") -> ObjectSource:
    """Load a built-in object, a mesh file or a scan-set directory.

    Parameters
    ----------
    src : str
        ``block``, ``stone``, a mesh file path or a scan-set directory.
    scale : float
        Factor applied to the coordinates (file units must be metres otherwise).
    up : {"z", "y", "x"}
        Which axis of the file frame is up; mapped to our +z (``"y"`` for the Stanford bunny).
        Ignored by the built-ins.
    rest : {"stable", "keep"}
        Mesh files only: ``"stable"`` puts the mesh on its most stable convex-hull face
        (:func:`resting_transform`); ``"keep"`` keeps the ``up``-mapped orientation and only
        translates it onto the table.

    Raises
    ------
    FileNotFoundError
        ``src`` is neither a built-in name nor an existing path.
    ValueError
        The file or directory cannot be used (unknown type, unreadable or empty mesh, ...).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale: expected a positive finite factor, got {scale!r}")
    if rest not in ("stable", "keep"):
        raise ValueError(f"rest: expected 'stable' or 'keep', got {rest!r}")
    up_rotation(up)  # validate even where it is not used
    key = str(src).strip()
    if key.lower() in BUILTIN_OBJECTS:
        return _builtin(key.lower(), float(scale))
    path = Path(key).expanduser()
    if not path.exists():
        raise FileNotFoundError(
            f"object {src!r}: expected a built-in name ({', '.join(BUILTIN_OBJECTS)}), a mesh "
            f"file ({' '.join(MESH_SUFFIXES)}) or a scan-set directory, got a path that does "
            f"not exist")
    if path.is_dir():
        return _load_scan_set(path, float(scale), up)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"object {src!r}: expected a mesh file with suffix one of "
                         f"{', '.join(MESH_SUFFIXES)}, got {path.suffix or 'no suffix'!r}")
    return _load_mesh(path, float(scale), up, rest)


def up_rotation(up: str) -> np.ndarray:
    """``(3, 3)`` rotation taking a file frame whose ``up`` axis is up to ours (z up).

    The maps are cyclic permutations, so for the y-up Stanford bunny the file's +z (its
    azimuth-0 scan) becomes our +x (azimuth 0).
    """
    maps = {"z": np.eye(3),
            "y": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
            "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])}
    key = str(up).strip().lower().lstrip("+")
    if key not in maps:
        raise ValueError(f"up: expected one of 'z', 'y', 'x', got {up!r}")
    return maps[key]


def _load_mesh(path: Path, scale: float, up: str, rest: str) -> MeshObject:
    import open3d as o3d

    # Missing texture images are irrelevant to range simulation; keep open3d quiet about them.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(mesh.vertices, dtype=np.float64) * scale
    F = np.asarray(mesh.triangles, dtype=np.int32)
    if F.shape[0] == 0 or V.shape[0] < 4:
        raise ValueError(f"mesh {path}: expected a triangle mesh, got {V.shape[0]} vertices and "
                         f"{F.shape[0]} triangles (unreadable, empty, or a point cloud?)")
    if not np.isfinite(V).all():
        raise ValueError(f"mesh {path}: expected finite vertex coordinates, got NaN/Inf")
    T_up = make_T(up_rotation(up))
    V = transform_points(T_up, V)
    T = resting_transform(V, F) if rest == "stable" else _table_placement(V)
    V = transform_points(T, V)
    return MeshObject(_mesh_name(path), V, _outward(V, F), str(path), T @ T_up, scale)


def _mesh_name(path: Path) -> str:
    """The file stem, or the folder's name when the stem is generic (YCB's
    ``YcbFoamBrick/textured_simple_reoriented.obj`` -> ``YcbFoamBrick``)."""
    stem = path.stem.lower()
    generic = stem.startswith(("textured", "nontextured", "model", "mesh", "google_"))
    return path.parent.name if generic and path.parent.name else path.stem


def _table_placement(V: np.ndarray) -> np.ndarray:
    """Translation putting the lowest point on ``z = 0`` and the x, y box centre at 0."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    return make_T(t=[-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])


def _signed_volume_and_centroid(V: np.ndarray, F: np.ndarray) -> tuple[float, np.ndarray]:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    total = float(vol.sum())
    if total == 0.0:
        return 0.0, V.mean(axis=0)
    return total, ((a + b + c) / 4.0 * vol[:, None]).sum(axis=0) / total


def _outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangles re-wound so a closed mesh has a positive signed volume."""
    vol, _ = _signed_volume_and_centroid(V, F)
    return F[:, ::-1].copy() if vol < 0 else F


def centre_of_mass(V: np.ndarray, F: np.ndarray, hull: ConvexHull | None = None) -> np.ndarray:
    """Centre of mass of the solid, or of its convex hull when the mesh is not a closed solid.

    A mesh whose |signed volume| is not between half of and its hull's volume is taken to be
    open (holes, loose sheets), and the hull's centroid stands in.
    """
    hull = ConvexHull(V) if hull is None else hull
    vol, com = _signed_volume_and_centroid(V, F)
    if 0.5 * hull.volume <= abs(vol) <= 1.001 * hull.volume:
        return com
    H = V[hull.simplices]
    apex = V[hull.vertices].mean(axis=0)
    tet = np.abs(np.einsum("ij,ij->i", H[:, 0] - apex,
                           np.cross(H[:, 1] - apex, H[:, 2] - apex))) / 6.0
    return ((H.sum(axis=1) + apex) / 4.0 * tet[:, None]).sum(axis=0) / tet.sum()


def resting_transform(V, F) -> np.ndarray:
    """Rigid ``(4, 4)`` transform putting a mesh in a stable resting pose on ``z = 0``.

    Rule: among the planes of the convex-hull faces, take the one nearest to the centre of
    mass (the lowest centre-of-mass height once it is the table) whose support polygon (hull
    vertices within 0.1 % of the object size of that plane) contains the centre of mass's
    projection with a positive margin. The nearest hull plane always contains that
    projection, so this is a stable equilibrium of least potential energy. The face is
    rotated onto ``z = 0`` by the smallest rotation, then x, y are centred on the bounding box.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices, metres.
    F : (m, 3) int
        Triangles.
    """
    V = np.asanyarray(V, dtype=np.float64)
    try:
        hull = ConvexHull(V)
    except QhullError as exc:
        raise ValueError(f"mesh: expected a solid with a 3-D extent, got a degenerate (flat or "
                         f"collinear) vertex set of extent {np.ptp(V, axis=0)} m") from exc
    com = centre_of_mass(V, np.asanyarray(F), hull)
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    heights = -(normals @ com + offsets)
    hv = V[hull.vertices]
    tol = 1e-3 * float(np.ptp(V, axis=0).max())
    chosen = None
    for k in np.argsort(heights, kind="stable"):
        margin = _support_margin(hv, normals[k], offsets[k], com, tol)
        if margin > 0:
            chosen = k
            break
    if chosen is None:  # only for pathological hulls: fall back to the nearest plane
        chosen = int(np.argmin(heights))
    rot, _ = Rotation.align_vectors([[0.0, 0.0, -1.0]], [normals[chosen]])
    T = make_T(rot.as_matrix())
    return _table_placement(transform_points(T, V)) @ T


def _support_margin(hv, n, off, com, tol) -> float:
    """Signed distance (metres) from the centre of mass's projection to the support polygon."""
    support = hv[hv @ n + off > -tol]
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    P = np.column_stack([support @ u, support @ w])
    p = np.array([com @ u, com @ w])
    try:
        poly = ConvexHull(P)
    except QhullError:  # an edge or a vertex: no area to stand on
        return -np.inf
    return float(-(poly.equations[:, :2] @ p + poly.equations[:, 2]).max())


def _builtin(name: str, scale: float) -> MeshObject:
    V, F = _block() if name == "block" else _stone()
    V = V * scale
    return MeshObject(name, V, _outward(V, F), name, np.eye(4), scale)


def _block() -> tuple[np.ndarray, np.ndarray]:
    """The report's wooden block: 44 (x) by 67 (y) by 43 (z) mm on the table."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.044, 0.067, 0.043)
    V = np.asarray(box.vertices) - [0.022, 0.0335, 0.0]
    return V, np.asarray(box.triangles, dtype=np.int32)


#: Stone size, metres (x, y, z once resting).
STONE_SIZE_M = (0.046, 0.026, 0.016)


def _stone(seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A smooth pebble: an ellipsoid with seeded low-frequency radial bumps, resting stably.

    After the resting pose its footprint's major axis is turned onto x and the box is scaled
    (about the table plane, which keeps the pose stable) to exactly :data:`STONE_SIZE_M`.
    """
    import open3d as o3d

    ico = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(4)
    U = np.asarray(ico.vertices)
    U = U / np.linalg.norm(U, axis=1, keepdims=True)
    F = np.asarray(ico.triangles, dtype=np.int32)
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(6, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    amps = rng.uniform(-0.12, 0.12, 6)
    # Wide Gaussian bumps on the sphere (width ~ 1 rad) keep the surface smooth, like a pebble.
    r = 1.0 + (amps * np.exp((U @ centres.T - 1.0) / 0.5)).sum(axis=1)
    V = U * r[:, None] * np.array(STONE_SIZE_M) / 2.0
    V = transform_points(resting_transform(V, F), V)
    xy = V[:, :2] - V[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    major = vecs[:, -1]
    yaw = -np.arctan2(major[1], major[0])
    V = transform_points(make_T(Rotation.from_rotvec([0, 0, yaw]).as_matrix()), V)
    V = transform_points(_table_placement(V), V)
    V *= np.array(STONE_SIZE_M) / np.ptp(V, axis=0)
    return V, F


@dataclass(frozen=True, eq=False)
class ScanView:
    """One real range view of a scan set.

    Attributes
    ----------
    name : str
        View name (file stem or the manifest's ``name``).
    file : str
        Point file it was read from.
    points : (n, 3) float64
        Points in the sensor (scan) frame, metres; the scanner looks down its -z.
    T_world_sensor : (4, 4) float64
        True pose of the scan frame in our world.
    azimuth_deg, elevation_deg : float
        Viewing direction (object -> sensor), degrees: declared, or from ``T_world_sensor[:3, 2]``.
    spacing_m : float
        Native sample spacing: median nearest-neighbour distance, metres.
    """

    name: str
    file: str
    points: np.ndarray
    T_world_sensor: np.ndarray
    azimuth_deg: float
    elevation_deg: float
    spacing_m: float

    @property
    def direction(self) -> np.ndarray:
        """``(3,)`` unit viewing direction in the world (the pose's z axis)."""
        return self.T_world_sensor[:3, 2].copy()


@dataclass(frozen=True, eq=False)
class ScanSetObject:
    """A set of real range scans of one object, placed on our table.

    Attributes
    ----------
    name : str
        Directory name or the manifest's ``name``.
    views : tuple of ScanView
        In file order (``.conf`` line order or manifest order); view id = position.
    source : str
        Directory loaded.
    T_world_file : (4, 4) float64
        Rigid map from the set's own world frame (after ``scale``) to ours: the ``up``
        rotation, then the table placement. Apply it to ground-truth models of the set
        (e.g. ``bun_zipper.ply``) to compare them with the scans.
    scale : float
        Factor applied to the file coordinates.
    """

    name: str
    views: tuple[ScanView, ...]
    source: str
    T_world_file: np.ndarray
    scale: float = 1.0

    def points_world(self, i: int) -> np.ndarray:
        """``(n, 3)`` points of view ``i`` in the world, through the TRUE pose."""
        v = self.views[i]
        return transform_points(v.T_world_sensor, v.points)

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` world bounding box of all points, strays included: rows min, max (m)."""
        P = np.concatenate([self.points_world(i) for i in range(len(self.views))])
        return np.stack([P.min(axis=0), P.max(axis=0)])

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` centre of the world bounding box, metres."""
        return self.bounds.mean(axis=0)


ObjectSource = MeshObject | ScanSetObject


def _read_points(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"scan set: expected a point file at {path}, it does not exist")
    if path.suffix.lower() == ".npy":
        P = np.load(path, allow_pickle=False)
    else:
        import open3d as o3d

        P = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] == 0:
        raise ValueError(f"scan set: expected a non-empty (n, 3) point set in {path}, got "
                         f"shape {P.shape} (unreadable or empty file?)")
    if not np.isfinite(P).all():
        raise ValueError(f"scan set: expected finite coordinates in {path}, got NaN/Inf")
    return P


def _native_spacing(P: np.ndarray, tree: cKDTree) -> float:
    """Median nearest-neighbour distance (metres) from at most 2000 query points."""
    if P.shape[0] < 2:
        return 0.0
    step = max(1, P.shape[0] // 2000)
    d, _ = tree.query(P[::step], k=2)
    return float(np.median(d[:, 1]))


def _robust_bounds(clouds, poses, trees, spacings, n_extreme: int = 50) -> np.ndarray:
    """``(2, 3)`` world bounds of the scans, ignoring isolated stray points.

    Real scans carry the odd stray return (the bunny's ``ear_back`` has one 10 mm below and
    60 mm beside everything else) that must not set the table height. Among each scan's
    ``n_extreme`` lowest and highest points per axis, a point with fewer than 3 neighbours
    within 5 sample spacings is ignored.
    """
    lo, hi = [], []
    for P, T, tree, s in zip(clouds, poses, trees, spacings, strict=True):
        W = transform_points(T, P)
        k = min(n_extreme, W.shape[0])
        cand = np.unique(np.concatenate(
            [np.argsort(W[:, a])[[*range(k), *range(-k, 0)]] for a in range(3)]))
        counts = tree.query_ball_point(P[cand], r=5.0 * max(s, 1e-6), return_length=True)
        ok = np.ones(W.shape[0], dtype=bool)
        ok[cand[np.asarray(counts) < 4]] = False  # the count includes the point itself
        W = W[ok] if ok.any() else W
        lo.append(W.min(axis=0))
        hi.append(W.max(axis=0))
    return np.stack([np.min(lo, axis=0), np.max(hi, axis=0)])


def _parse_conf(conf: Path) -> list[tuple[str, np.ndarray, dict]]:
    """``bmesh <file> tx ty tz qi qj qk qr`` lines -> (file, T_file_scan, extras).

    Verified Stanford convention (PROVENANCE.md): ``p_file = R.T @ p_scan + t`` with
    ``R = Rotation.from_quat([qi, qj, qk, qr])``; the "obvious" ``R @ p + t`` is wrong.
    """
    entries = []
    for lineno, line in enumerate(conf.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0] != "bmesh":
            continue  # "camera" lines describe a viewer, not a scan
        if len(parts) != 9:
            raise ValueError(f"{conf}:{lineno}: expected 'bmesh FILE tx ty tz qi qj qk qr', "
                             f"got {len(parts)} fields: {line.strip()!r}")
        try:
            t = np.array(parts[2:5], dtype=np.float64)
            q = np.array(parts[5:9], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{conf}:{lineno}: expected 7 numbers after the file name, got "
                             f"{parts[2:]}") from exc
        R = Rotation.from_quat(q).as_matrix()
        entries.append((parts[1], make_T(R.T, t), {}))
    if not entries:
        raise ValueError(f"{conf}: expected at least one 'bmesh' line, got none")
    return entries


def _parse_manifest(manifest: Path) -> tuple[str | None, list[tuple[str, np.ndarray, dict]]]:
    """``views.json``: ``{"name"?, "views": [{"file", "T_world_sensor" | "t"+"quat", ...}]}``."""
    try:
        doc = json.loads(manifest.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{manifest}: expected JSON, got a parse error: {exc}") from exc
    views = doc.get("views") if isinstance(doc, dict) else None
    if not isinstance(views, list) or not views:
        raise ValueError(f"{manifest}: expected an object with a non-empty 'views' list")
    entries = []
    for i, v in enumerate(views):
        where = f"{manifest}: views[{i}]"
        if not isinstance(v, dict) or not isinstance(v.get("file"), str):
            raise ValueError(f"{where}: expected an object with a 'file' string, got {v!r:.80}")
        if "T_world_sensor" in v:
            T = np.asarray(v["T_world_sensor"], dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"{where}: expected T_world_sensor 4x4, got shape {T.shape}")
        elif "t" in v and "quat" in v:
            t, q = np.asarray(v["t"], dtype=np.float64), np.asarray(v["quat"], dtype=np.float64)
            if t.shape != (3,) or q.shape != (4,):
                raise ValueError(f"{where}: expected t (3,) and quat (4,) [x, y, z, w], got "
                                 f"{t.shape} and {q.shape}")
            T = make_T(Rotation.from_quat(q).as_matrix(), t)
        else:
            raise ValueError(f"{where}: expected 'T_world_sensor' or 't' and 'quat'")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"{where}: expected a rigid pose, got a rotation block that is "
                             f"not orthonormal with det +1")
        extras = {k: v[k] for k in ("name", "azimuth_deg", "elevation_deg") if k in v}
        if ("azimuth_deg" in extras) != ("elevation_deg" in extras):
            raise ValueError(f"{where}: expected both azimuth_deg and elevation_deg, or neither")
        entries.append((v["file"], T, extras))
    name = doc.get("name")
    return (name if isinstance(name, str) else None), entries


def _load_scan_set(directory: Path, scale: float, up: str) -> ScanSetObject:
    manifest = directory / MANIFEST_NAME
    confs = sorted(directory.glob("*.conf"))
    if manifest.is_file():
        name, entries = _parse_manifest(manifest)
    elif len(confs) == 1:
        name, entries = None, _parse_conf(confs[0])
    else:
        raise ValueError(f"scan set {directory}: expected a {MANIFEST_NAME} or exactly one "
                         f".conf file, got {len(confs)} .conf file(s) and no {MANIFEST_NAME}")
    T_up = make_T(up_rotation(up))
    clouds, poses = [], []
    for file, T_file_scan, _ in entries:
        clouds.append(_read_points(directory / file) * scale)
        T = T_file_scan.copy()
        T[:3, 3] *= scale
        poses.append(T_up @ T)
    trees = [cKDTree(P) for P in clouds]
    spacings = [_native_spacing(P, tree) for P, tree in zip(clouds, trees, strict=True)]
    T_place = _table_placement(_robust_bounds(clouds, poses, trees, spacings))
    views = []
    for (file, _, extras), T, P, s in zip(entries, poses, clouds, spacings, strict=True):
        T_world_sensor = T_place @ T
        d = T_world_sensor[:3, 2]
        if "azimuth_deg" in extras:
            az, el = float(extras["azimuth_deg"]) % 360.0, float(extras["elevation_deg"])
            gap = np.degrees(np.arccos(np.clip(direction_from_azel(az, el, True) @ d, -1, 1)))
            if gap > 5.0:
                raise ValueError(f"scan set {directory}: view {file}: declared az/el ({az}, {el})"
                                 f" deg is {gap:.1f} deg from the pose's z axis (the viewing "
                                 f"direction); expected within 5 deg")
        else:
            a, e = azel_from_direction(d, degrees=True)
            az, el = float(a), float(e)
        views.append(ScanView(str(extras.get("name", Path(file).stem)), str(directory / file),
                              P, T_world_sensor, az, el, s))
    return ScanSetObject(name or directory.name, tuple(views), str(directory),
                         T_place @ T_up, scale)
