"""Lift-and-hold physics check of a two-finger grasp in MuJoCo.

Scene (world frame, metres, z up; the object in the project's resting pose on the table
``z = 0``):

* the table: a plane at ``z = 0``;
* the object: one free body; its collision geometry is the CoACD convex decomposition of the
  true mesh (:mod:`services.physics.decompose`, cached); its mass, centre of mass and inertia
  come from the true mesh at a uniform density (:func:`mass_properties`; the centre of mass is
  the project's :func:`services.scanner.objects.centre_of_mass`);
* the gripper (:class:`PadGripper`): a hand moved by stiff position servos along world x, y, z
  (orientation fixed: x = closing ``(p2 - p1) / |p2 - p1|``, z = approach, y = z x x), and two
  box pads on geared slide joints (an equality constraint keeps them symmetric about the hand
  centre, like a parallel-jaw gripper's linkage); one motor on the sum of the two joints
  squeezes each pad with ``force_n``.

Sequence (:class:`PhysicsParams`): settle with the pads open (the grasp's planned
``opening_m``, else ``width + open_clearance_m``) ``approach_m`` back along the approach; move
in along the approach; close at ``force_n``; lift ``lift_m`` (smooth-step profile) over
``lift_s``; hold ``hold_s``. **Held** = the centre of mass rose more than ``success_lift_m``
and both pads still touch the object.

Contacts use an elliptic friction cone with ``condim`` 4 (sliding friction ``mu`` and
torsional friction ``mu * torsion_radius_m`` about the contact normal: a soft finger pad, which
resists the object swinging about the grasp axis). Fixed step (``timestep_s``), fixed solver
settings, one thread: a rerun gives bit-identical figures.

Geometric checks at the start pose (exact mesh, not the decomposition):
``table_collision`` (a pad below ``z = 0`` at the start, open or closed pose; pads move in
straight lines, so these endpoints bound the whole path), ``pad_overlap`` (an open pad
intersects the object before closing), ``approach_overlap`` (the volume an open pad sweeps
along the approach intersects the object).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from common.params import PhysicsParams
from services.physics.decompose import ConvexParts, decompose

__all__ = ["PadGripper", "GraspSpec", "PhysicsObject", "PhysicsOutcome",
           "PhysicsScene", "mass_properties", "default_approach", "check_grasp",
           "MUJOCO_VERSION"]

#: The engine version the figures in docs/physics.md were measured with (pinned in pyproject).
MUJOCO_VERSION = "4.0.0"


@dataclass(frozen=True)
class PadGripper:
    """Two box pads of a parallel-jaw gripper (the issue's throwaway check: 8 x 10 x 20 mm).

    Attributes
    ----------
    pad_thickness_m : float
        Along the closing axis.
    pad_width_m : float
        Across (gripper y = approach x closing).
    pad_length_m : float
        Along the approach; the contact sits at the middle of the pad's inner face.
    open_clearance_m : float
        The pads open to ``width + open_clearance_m`` (half of it on each side).
    force_n : float
        Squeezing force of each pad, newtons.
    finger_mass_kg : float
        Mass of each pad (gravity-compensated, like a real gripper's drive).
    """

    pad_thickness_m: float = 0.008
    pad_width_m: float = 0.010
    pad_length_m: float = 0.020
    open_clearance_m: float = 0.010
    force_n: float = 15.0
    finger_mass_kg: float = 0.05

    @classmethod
    def from_gripper(cls, gripper) -> PadGripper:
        """The pads and grip force of a :class:`common.params.GripperParams` (the gripper the
        executable search plans for, whose ``grip_force_n`` its weight rule assumes), with
        this class's clearance."""
        return cls(pad_thickness_m=gripper.pad_thickness_m, pad_width_m=gripper.pad_width_m,
                   pad_length_m=gripper.pad_length_m, force_n=float(gripper.grip_force_n))

    def __post_init__(self):
        for name in ("pad_thickness_m", "pad_width_m", "pad_length_m", "force_n",
                     "finger_mass_kg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"PadGripper.{name}: expected a finite value > 0, got {v!r}")
        if not (math.isfinite(self.open_clearance_m) and self.open_clearance_m >= 0):
            raise ValueError(f"PadGripper.open_clearance_m: expected >= 0, "
                             f"got {self.open_clearance_m!r}")




@dataclass(frozen=True, eq=False)
class GraspSpec:
    """A grasp to execute (metres, world frame).

    Attributes
    ----------
    p1, p2 : (3,) float64
        Contacts; the pads' inner faces are centred on them when closed.
    approach : (3,) float64
        Unit direction the gripper moves in to reach the grasp (made perpendicular to the
        closing axis here).
    n1, n2 : (3,) float64 or None
        Outward surface normals at the contacts (carried through, not used by the engine).
    pad_offset_m : float
        Where the pads' centres sit along the approach from the contacts (the executable
        search's ``Grasp.pad_offset_m``; 0: the contacts at the middle of the pads).
    opening_m : float or None
        Distance between the pad faces before closing, as planned (the executable search's
        ``Grasp.opening_m``: the opening it checked clear); ``None``: ``width +
        PadGripper.open_clearance_m``.
    """

    p1: np.ndarray
    p2: np.ndarray
    approach: np.ndarray
    n1: np.ndarray | None = None
    n2: np.ndarray | None = None
    pad_offset_m: float = 0.0
    opening_m: float | None = None

    def __post_init__(self):
        for name in ("p1", "p2", "approach"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"grasp {name}: expected 3 finite numbers (metres), "
                                 f"got {np.asarray(getattr(self, name)).tolist()!r}")
            object.__setattr__(self, name, v)
        axis = self.p2 - self.p1
        w = float(np.linalg.norm(axis))
        if w < 1e-6:
            raise ValueError(f"grasp: expected two distinct contacts (>= 1 um apart), got "
                             f"p1 = {self.p1.tolist()}, p2 = {self.p2.tolist()}")
        closing = axis / w
        a = self.approach - float(self.approach @ closing) * closing
        if np.linalg.norm(a) < 1e-6:
            raise ValueError(f"grasp approach: expected a direction not parallel to the closing "
                             f"axis {closing.tolist()}, got {self.approach.tolist()}")
        object.__setattr__(self, "approach", a / np.linalg.norm(a))
        if not np.isfinite(self.pad_offset_m):
            raise ValueError(f"grasp pad_offset_m: expected a finite length (metres), got "
                             f"{self.pad_offset_m!r}")
        if self.opening_m is not None and not (np.isfinite(self.opening_m)
                                               and self.opening_m >= w - 1e-9):
            raise ValueError(f"grasp opening_m: expected None or a finite opening of at least "
                             f"the width {w:.6f} m, got {self.opening_m!r}")

    def open_half_m(self, gripper: PadGripper) -> float:
        """Half the distance between the pad faces when open (metres)."""
        if self.opening_m is not None:
            return 0.5 * float(self.opening_m)
        return 0.5 * (self.width + gripper.open_clearance_m)

    @property
    def width(self) -> float:
        """``|p2 - p1|``, metres."""
        return float(np.linalg.norm(self.p2 - self.p1))

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` world-from-gripper rotation: columns closing, approach x closing, approach."""
        x = (self.p2 - self.p1) / self.width
        z = self.approach
        return np.column_stack([x, np.cross(z, x), z])

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` where the hand goes: the midpoint of the contacts, moved by
        ``pad_offset_m`` along the approach (the pads' centre line)."""
        return 0.5 * (self.p1 + self.p2) + float(self.pad_offset_m) * self.approach


def default_approach(p1, p2) -> np.ndarray:
    """The approach of a grasp that carries none: the unit vector perpendicular to the closing
    axis closest to straight down, else world -x (the rule of
    :func:`common.grasp_pose.gripper_pose`)."""
    p1, p2 = np.asarray(p1, dtype=np.float64), np.asarray(p2, dtype=np.float64)
    closing = (p2 - p1) / max(float(np.linalg.norm(p2 - p1)), 1e-300)
    for preferred in ([0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]):
        a = np.asarray(preferred) - float(np.dot(preferred, closing)) * closing
        if np.linalg.norm(a) > 1e-6:
            return a / np.linalg.norm(a)
    raise ValueError(f"grasp: expected a closing axis, got p1 = p2 = {p1.tolist()}")


def mass_properties(V, F, density_kg_m3: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and inertia of a solid mesh at uniform density.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices, metres.
    F : (m, 3) int
        Triangles, wound outwards.
    density_kg_m3 : float

    Returns
    -------
    mass : float
        Kilograms.
    com : (3,) float64
        Centre of mass, metres (equals :func:`services.scanner.objects.centre_of_mass`).
    inertia : (3, 3) float64
        Inertia tensor about ``com``, kg m^2.

    Notes
    -----
    Signed tetrahedra from the origin; a mesh that is not a closed solid (the same test as
    ``centre_of_mass``: |volume| outside [0.5, 1.001] x its hull's) is replaced by its hull.
    """
    from scipy.spatial import ConvexHull

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    hull = ConvexHull(V)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    if not 0.5 * hull.volume <= abs(det.sum() / 6.0) <= 1.001 * hull.volume:
        # Hull triangles, wound outwards (about the hull's interior point).
        inner = V[hull.vertices].mean(axis=0)
        S = hull.simplices.copy()
        n = np.cross(V[S[:, 1]] - V[S[:, 0]], V[S[:, 2]] - V[S[:, 0]])
        flip = np.einsum("ij,ij->i", n, V[S[:, 0]] - inner) < 0
        S[flip] = S[flip][:, ::-1]
        a, b, c = V[S[:, 0]], V[S[:, 1]], V[S[:, 2]]
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
    vol = det.sum() / 6.0
    if vol < 0:  # wound inwards
        det, vol = -det, -vol
    com = ((a + b + c) * det[:, None]).sum(axis=0) / 24.0 / vol
    s = a + b + c
    # Second moment of each tetrahedron (0, a, b, c): det/120 (a a^T + b b^T + c c^T + s s^T).
    C = (np.einsum("i,ij,ik->jk", det, a, a) + np.einsum("i,ij,ik->jk", det, b, b)
         + np.einsum("i,ij,ik->jk", det, c, c) + np.einsum("i,ij,ik->jk", det, s, s)) / 120.0
    C = C - vol * np.outer(com, com)
    mass = density_kg_m3 * vol
    inertia = density_kg_m3 * (np.trace(C) * np.eye(3) - C)
    return float(mass), com, inertia


@dataclass(frozen=True, eq=False)
class PhysicsObject:
    """The object as the engine sees it.

    Attributes
    ----------
    name : str
    vertices : (n, 3) float64
        True mesh, world frame (resting pose), metres.
    triangles : (m, 3) int
    mass : float
        Kilograms.
    com : (3,) float64
        Centre of mass, world, metres.
    inertia : (3, 3) float64
        About ``com``, kg m^2.
    parts : ConvexParts
        Collision geometry.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    parts: ConvexParts

    @classmethod
    def from_mesh(cls, mesh, params: PhysicsParams = PhysicsParams(),
                  use_cache: bool = True) -> PhysicsObject:
        """From a :class:`services.scanner.objects.MeshObject` (or anything with ``name``,
        ``vertices``, ``triangles`` in the resting pose)."""
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.triangles, dtype=np.int64)
        mass, com, inertia = mass_properties(V, F, params.density_kg_m3)
        parts = decompose(V, F, params.decomposition, use_cache=use_cache)
        return cls(str(mesh.name), V, F, mass, com, inertia, parts)


@dataclass(frozen=True)
class PhysicsOutcome:
    """Result of one check. Geometric fields are decided before the simulation.

    Attributes
    ----------
    held : bool
        Centre of mass up by more than ``success_lift_m`` and both pads touching at the end.
    com_lift_m : float
        Rise of the centre of mass from the settled start to the end, metres.
    pads_touching : tuple of bool
        Pad 1 (at p1), pad 2 touch the object at the end.
    closed_touching : tuple of bool
        The same just before the lift.
    swing_deg : float
        Rotation of the object (relative to the hand) from the end of closing to the end.
    slip_m : float
        Displacement of the centre of mass relative to the hand over the same time.
    table_collision : bool
        A pad below the table at the start, open or closed pose.
    pad_overlap : bool
        An open pad intersects the object (before closing).
    approach_overlap : bool
        The volume an open pad sweeps along the approach intersects the object.
    min_pad_z_m : float
        Lowest pad point over the start, open and closed poses, metres.
    width_m : float
        Contact distance ``|p2 - p1|``.
    mu : float
    steps : int
        Simulation steps.
    wall_s : float
        Wall time of the simulation (not part of the deterministic figures).
    """

    held: bool
    com_lift_m: float
    pads_touching: tuple
    closed_touching: tuple
    swing_deg: float
    slip_m: float
    table_collision: bool
    pad_overlap: bool
    approach_overlap: bool
    min_pad_z_m: float
    width_m: float
    mu: float
    steps: int
    wall_s: float

    def as_dict(self) -> dict:
        """JSON-ready (plain types)."""
        return {"held": self.held, "com_lift_m": self.com_lift_m,
                "pads_touching": list(self.pads_touching),
                "closed_touching": list(self.closed_touching), "swing_deg": self.swing_deg,
                "slip_m": self.slip_m, "table_collision": self.table_collision,
                "pad_overlap": self.pad_overlap, "approach_overlap": self.approach_overlap,
                "min_pad_z_m": self.min_pad_z_m, "width_m": self.width_m, "mu": self.mu,
                "steps": self.steps, "wall_s": self.wall_s}

    def figures(self) -> tuple:
        """The deterministic figures (everything but the wall time)."""
        d = self.as_dict()
        d.pop("wall_s")
        return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items())


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def _mjcf(obj: PhysicsObject, gripper: PadGripper, params: PhysicsParams) -> str:
    mu = params.mu
    fr = f"{mu!r} {mu * params.torsion_radius_m!r} 0.0001"
    assets = "\n".join(f'    <mesh name="part{k}" vertex="{_fmt(p)}" inertia="convex"/>'
                       for k, p in enumerate(obj.parts.parts))
    geoms = "\n".join(f'      <geom name="obj{k}" type="mesh" mesh="part{k}" contype="1" '
                      f'conaffinity="3" group="1"/>' for k in range(len(obj.parts.parts)))
    I = obj.inertia
    full = _fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])
    t, w, L = gripper.pad_thickness_m / 2, gripper.pad_width_m / 2, gripper.pad_length_m / 2
    fm = gripper.finger_mass_kg
    fi = _fmt([fm * (w * w + L * L) / 3, fm * (t * t + L * L) / 3, fm * (t * t + w * w) / 3])
    return f"""<mujoco model="nbv-physics">
  <compiler angle="radian" inertiafromgeom="false" boundmass="1e-6" boundinertia="1e-12"/>
  <option timestep="{params.timestep_s!r}" integrator="implicitfast" cone="elliptic"
          impratio="10" solver="Newton" iterations="100" tolerance="1e-10" gravity="0 0 -9.81"/>
  <default>
    <geom condim="{params.condim}" friction="{fr}" solref="{params.contact_timeconst_s!r} 1"
          solimp="0.95 0.99 0.001" priority="0"/>
  </default>
  <asset>
{assets}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="2 2 0.01" contype="1" conaffinity="3"/>
    <body name="object">
      <freejoint name="object"/>
      <inertial pos="{_fmt(obj.com)}" mass="{obj.mass!r}" fullinertia="{full}"/>
{geoms}
    </body>
    <body name="base" gravcomp="1">
      <joint name="bx" type="slide" axis="1 0 0"/>
      <joint name="by" type="slide" axis="0 1 0"/>
      <joint name="bz" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1e-3 1e-3 1e-3"/>
      <body name="hand" gravcomp="1">
        <inertial pos="0 0 0" mass="1e-3" diaginertia="1e-8 1e-8 1e-8"/>
        <body name="finger1" gravcomp="1">
          <joint name="j1" type="slide" axis="1 0 0" damping="{params.finger_damping!r}"
                 limited="true" range="-0.3 0.002"/>
          <inertial pos="{-t!r} 0 0" mass="{fm!r}" diaginertia="{fi}"/>
          <geom name="pad1" type="box" pos="{-t!r} 0 0" size="{t!r} {w!r} {L!r}"
                contype="2" conaffinity="0"/>
        </body>
        <body name="finger2" gravcomp="1">
          <joint name="j2" type="slide" axis="-1 0 0" damping="{params.finger_damping!r}"
                 limited="true" range="-0.3 0.002"/>
          <inertial pos="{t!r} 0 0" mass="{fm!r}" diaginertia="{fi}"/>
          <geom name="pad2" type="box" pos="{t!r} 0 0" size="{t!r} {w!r} {L!r}"
                contype="2" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="j1" joint2="j2" solref="0.004 1"/>
  </equality>
  <tendon>
    <fixed name="grip"><joint joint="j1" coef="1"/><joint joint="j2" coef="1"/></fixed>
  </tendon>
  <actuator>
    <motor name="grip" tendon="grip"/>
    <position name="sx" joint="bx" kp="{params.servo_kp!r}" kv="{params.servo_kv!r}"/>
    <position name="sy" joint="by" kp="{params.servo_kp!r}" kv="{params.servo_kv!r}"/>
    <position name="sz" joint="bz" kp="{params.servo_kp!r}" kv="{params.servo_kv!r}"/>
  </actuator>
</mujoco>
"""


#: Ray directions of the inside test (:meth:`PhysicsScene._inside`): the axes and three
#: diagonals, an odd number so the vote has a majority.
_PARITY_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                               [0, 0, -1], [1, 1, 1], [-1, -1, 1], [1, -1, -1]],
                              dtype=np.float64)
_PARITY_DIRECTIONS /= np.linalg.norm(_PARITY_DIRECTIONS, axis=1, keepdims=True)


def _box_corners(centre, R, half) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return centre + (signs * half) @ R.T


class PhysicsScene:
    """One compiled MuJoCo model of an object and a gripper; :meth:`run` checks a grasp.

    Parameters
    ----------
    obj : PhysicsObject
    gripper : PadGripper
    params : PhysicsParams
    """

    def __init__(self, obj: PhysicsObject, gripper: PadGripper = PadGripper(),
                 params: PhysicsParams = PhysicsParams()):
        import mujoco

        self.obj, self.gripper, self.params = obj, gripper, params
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(_mjcf(obj, gripper, params))
        m = self.model
        name2id = mujoco.mj_name2id
        self._obj_body = name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._hand_body = name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._pads = [name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"pad{k}") for k in (1, 2)]
        self._obj_geoms = {name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{k}")
                           for k in range(len(obj.parts.parts))}
        self._jnt = {n: name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("j1", "j2", "bx")}
        self._qadr = {n: int(m.jnt_qposadr[j]) for n, j in self._jnt.items()}
        self._ray = None

    # -- geometric checks on the exact mesh --------------------------------------------------
    def _raycaster(self):
        if self._ray is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.obj.vertices.astype(np.float32)),
                                o3d.core.Tensor(self.obj.triangles.astype(np.uint32)))
            self._ray = scene
        return self._ray

    def _box_hits_object(self, centre, R, half, tol: float = 2e-4) -> bool:
        """Does the box (centre (3,), rotation (3,3), half sizes (3,)) intersect the mesh?"""
        import open3d as o3d

        # Object vertices inside the box, or box sample points inside the object.
        local = (self.obj.vertices - centre) @ R
        if (np.abs(local) < half - tol).all(axis=1).any():
            return True
        n = np.maximum(2, np.ceil(2 * half / 0.002).astype(int) + 1)
        g = np.stack(np.meshgrid(*[np.linspace(-h, h, k) for h, k in zip(half, n, strict=True)],
                                 indexing="ij"), axis=-1).reshape(-1, 3)
        pts = centre + g @ R.T
        sd = self._raycaster().compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
        deep = sd > tol  # points on the surface (within tol) do not count as overlap
        return bool(self._inside(pts[deep]).any()) if deep.any() else False

    def _inside(self, pts: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: is each point ``(n, 3)`` inside the mesh?

        Ray parity, voted over :data:`_PARITY_DIRECTIONS`: a real mesh is rarely closed (the
        bunny's reconstruction has open holes under it), and one ray through a hole flips
        one direction's answer, not the majority's. (open3d's ``compute_signed_distance``
        casts one ray, and called points beside the bunny inside.)
        """
        import open3d as o3d

        d = _PARITY_DIRECTIONS
        rays = np.concatenate([np.repeat(pts, len(d), axis=0), np.tile(d, (len(pts), 1))],
                              axis=1).astype(np.float32)
        hits = self._raycaster().count_intersections(o3d.core.Tensor(rays)).numpy()
        odd = (hits.reshape(len(pts), len(d)) % 2) == 1
        return odd.sum(axis=1) > len(d) // 2

    def start_checks(self, grasp: GraspSpec) -> dict:
        """``table_collision``, ``pad_overlap``, ``approach_overlap``, ``min_pad_z_m``."""
        g = self.gripper
        R = grasp.rotation
        x, z = R[:, 0], R[:, 2]
        half = np.array([g.pad_thickness_m, g.pad_width_m, g.pad_length_m]) / 2
        open_off = grasp.open_half_m(g) - grasp.width / 2
        zs, overlap, sweep = [], False, False
        shift = float(grasp.pad_offset_m) * z
        for p, sign in ((grasp.p1, -1.0), (grasp.p2, 1.0)):
            closed_c = p + shift + sign * half[0] * x
            open_c = closed_c + sign * open_off * x
            start_c = open_c - self.params.approach_m * z
            for c in (closed_c, open_c, start_c):
                zs.append(_box_corners(c, R, half)[:, 2].min())
            overlap |= self._box_hits_object(open_c, R, half)
            swept_half = half + np.array([0.0, 0.0, self.params.approach_m / 2])
            sweep |= self._box_hits_object(open_c - 0.5 * self.params.approach_m * z, R,
                                           swept_half)
        min_z = float(min(zs))
        return {"table_collision": bool(min_z < -1e-4), "pad_overlap": bool(overlap),
                "approach_overlap": bool(sweep), "min_pad_z_m": min_z}

    # -- simulation --------------------------------------------------------------------------
    def _touching(self, d) -> tuple:
        touch = [False, False]
        for c in d.contact[:d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            for k, pad in enumerate(self._pads):
                if (g1 == pad and g2 in self._obj_geoms) or (g2 == pad and g1 in self._obj_geoms):
                    touch[k] = True
        return tuple(touch)

    def run(self, grasp: GraspSpec) -> PhysicsOutcome:
        """Simulate approach, close, lift and hold; see the module docstring."""
        mj, m, p, g = self._mj, self.model, self.params, self.gripper
        checks = self.start_checks(grasp)
        R = grasp.rotation
        quat = np.zeros(4)
        mj.mju_mat2Quat(quat, R.reshape(-1))
        m.body_quat[self._hand_body] = quat
        q_open = -grasp.open_half_m(g)
        for n in ("j1", "j2"):
            m.jnt_range[self._jnt[n]] = (q_open - 1e-4, 0.002)
        d = mj.MjData(m)
        centre = grasp.centre
        start = centre - p.approach_m * grasp.approach
        qb = self._qadr["bx"]
        d.qpos[qb:qb + 3] = start
        d.qpos[self._qadr["j1"]] = q_open
        d.qpos[self._qadr["j2"]] = q_open
        d.ctrl[1:4] = start
        d.ctrl[0] = -1.0  # hold the pads open against their limit
        dt = p.timestep_s
        n_settle, n_app, n_close, n_lift, n_hold = (max(1, round(s / dt)) for s in (
            p.settle_s, p.approach_s, p.close_s, p.lift_s, p.hold_s))
        t0 = time.perf_counter()
        step = mj.mj_step

        def smooth(u):
            return u * u * (3.0 - 2.0 * u)

        for _ in range(n_settle):
            step(m, d)
        com0 = d.xipos[self._obj_body].copy()
        for k in range(n_app):
            d.ctrl[1:4] = start + smooth((k + 1) / n_app) * (centre - start)
            step(m, d)
        d.ctrl[0] = g.force_n
        for _ in range(n_close):
            step(m, d)
        closed_touch = self._touching(d)
        R_obj0 = d.xmat[self._obj_body].reshape(3, 3).copy()
        rel0 = d.xipos[self._obj_body] - d.xpos[self._hand_body]
        for k in range(n_lift):
            d.ctrl[3] = centre[2] + p.lift_m * smooth((k + 1) / n_lift)
            step(m, d)
        for _ in range(n_hold):
            step(m, d)
        wall = time.perf_counter() - t0
        mj.mj_forward(m, d)
        touch = self._touching(d)
        lift = float(d.xipos[self._obj_body][2] - com0[2])
        R_obj1 = d.xmat[self._obj_body].reshape(3, 3)
        cos = (np.trace(R_obj1 @ R_obj0.T) - 1.0) / 2.0
        swing = math.degrees(math.acos(min(1.0, max(-1.0, cos))))
        slip = float(np.linalg.norm(d.xipos[self._obj_body] - d.xpos[self._hand_body] - rel0))
        held = bool(lift > p.success_lift_m and all(touch))
        return PhysicsOutcome(held, lift, touch, closed_touch, swing, slip,
                              checks["table_collision"], checks["pad_overlap"],
                              checks["approach_overlap"], checks["min_pad_z_m"], grasp.width,
                              p.mu, n_settle + n_app + n_close + n_lift + n_hold, wall)


def check_grasp(mesh, grasp: GraspSpec, gripper: PadGripper = PadGripper(),
                params: PhysicsParams = PhysicsParams()) -> PhysicsOutcome:
    """One-shot check: decompose (cached), build the scene, run ``grasp``."""
    return PhysicsScene(PhysicsObject.from_mesh(mesh, params), gripper, params).run(grasp)
