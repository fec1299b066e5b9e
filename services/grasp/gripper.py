"""A parallel-jaw gripper as boxes: pads, fingers and palm, in the grasp frame.

Grasp frame ``T_world_gripper`` (4, 4), the frame every box below is given in:

* origin: the midpoint of the two contacts ``(p1 + p2) / 2``;
* ``x``: the closing axis, unit ``p2 - p1`` (finger 2 at ``+x``, finger 1 at ``-x``);
* ``z``: the approach, the direction the gripper moves in to reach the grasp (it points from
  the palm towards the fingertips, i.e. into the object);
* ``y = z x x``.

Finger ``s`` (``s = +1`` at ``p2``, ``-1`` at ``p1``) in this frame, with ``w`` the grasp
width (the distance between the contacts), ``o`` the pre-grasp opening, ``c`` the contact
position along the pad (the pad centre's ``z``; the contact itself is at ``z = 0``) and ``L``
the pad length:

==============  ==========================  ============  ===========================
box             ``s * x``                   ``y``         ``z`` (``b = c + L/2 - F``)
==============  ==========================  ============  ===========================
pad, closed     ``[w/2, w/2 + t_pad]``      ``+-W_pad/2`` ``[c - L/2, c + L/2]``
pad, open       ``[o/2, o/2 + t_pad]``      ``+-W_pad/2`` ``[c - L/2, c + L/2]``
finger, closed  ``[w/2 + t_pad, ... + t_f]``  ``+-W_f/2``   ``[b, c + L/2]``
finger, open    ``[o/2 + t_pad, ... + t_f]``  ``+-W_f/2``   ``[b, c + L/2]``
palm            ``+-P_x/2`` (both fingers)  ``+-P_y/2``   ``[b - P_z, b]``
==============  ==========================  ============  ===========================

The pad face touches the contact at the closed pose; the finger behind the pad is recessed by
the pad thickness (so a flat face the pad rests on does not touch the finger above the pad);
``F`` (finger length) runs from the palm face to the fingertip ``z = c + L/2``.

The motion that executes a grasp: the open gripper moves along ``+z`` from ``approach_m``
behind the grasp pose to it, then closes. Because every box moves along its own ``z`` axis,
the volume swept on the approach is the open-pose box lengthened by ``approach_m`` towards
``-z``; closing sweeps each pad and finger from ``o/2`` to ``w/2`` in ``x``. See
:func:`swept_boxes`.

Defaults (:data:`ROBOTIQ_2F_140`) and the second preset (:data:`STUDY_PADS`): docs/grasping.md,
section "Gripper model". Lengths in metres.
"""

from __future__ import annotations

import numpy as np

from common.geometry import contact_axes
from common.params import (  # noqa: F401  (the gripper model lives in the one tree)
    GRIPPERS,
    ROBOTIQ_2F_140,
    STUDY_PADS,
    GripperParams,
    gripper_preset,
)

__all__ = ["GripperParams", "ROBOTIQ_2F_140", "STUDY_PADS", "GRIPPERS", "gripper_preset",
           "BOX_NAMES", "PAD_OPEN", "PAD_APPROACH", "PAD_CLOSING", "FINGER_APPROACH",
           "FINGER_CLOSING", "PALM_APPROACH", "swept_boxes", "pose_boxes", "grasp_frames",
           "down_reference"]


#: Names of the boxes :func:`swept_boxes` returns, in order.
BOX_NAMES = ("pad_open", "pad_approach", "pad_closing", "finger_approach", "finger_closing",
             "palm_approach")
PAD_OPEN, PAD_APPROACH, PAD_CLOSING, FINGER_APPROACH, FINGER_CLOSING, PALM_APPROACH = range(6)


def swept_boxes(gripper: GripperParams, width, opening, offset, approach_m: float
                ) -> np.ndarray:
    """Boxes, grasp frame, covering the gripper over its whole motion, for finger ``+x``.

    Parameters
    ----------
    gripper : GripperParams
    width, opening, offset : (g,) float64 or float
        Grasp width ``w``, pre-grasp opening ``o`` and contact position along the pad ``c``
        (the pad centre's ``z``), metres; broadcast together.
    approach_m : float
        Length of the straight approach behind the grasp pose, metres.

    Returns
    -------
    (g, 6, 2, 3) float64
        ``[..., b, 0, :]`` = lower and ``[..., b, 1, :]`` = upper corner of box ``b``
        (:data:`BOX_NAMES`) in the grasp frame; pads and fingers are given for the ``+x``
        finger (``x >= 0``; mirror ``x`` for the other), the palm is one box (``x`` from 0:
        mirror it too). Rows:

        * ``pad_open``: the open pad at the grasp pose (before closing);
        * ``pad_approach``: the open pad swept back along ``-z`` by ``approach_m``;
        * ``pad_closing``: the pad swept from ``o/2`` to ``w/2`` (it includes the closed pad);
        * ``finger_approach``, ``finger_closing``: likewise for the finger behind the pad;
        * ``palm_approach``: the palm swept back by ``approach_m`` (closing does not move it).
    """
    g = gripper
    w, o, c = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in
                                    (width, opening, offset)))
    shape = w.shape
    tip = c + 0.5 * g.pad_length_m
    pad_lo = c - 0.5 * g.pad_length_m
    base = tip - g.finger_length_m
    box = np.empty(shape + (6, 2, 3))
    hp, hf = 0.5 * g.pad_width_m, 0.5 * g.finger_width_m
    tp, tf = g.pad_thickness_m, g.finger_thickness_m
    rows = [
        (0.5 * o, 0.5 * o + tp, hp, pad_lo, tip),
        (0.5 * o, 0.5 * o + tp, hp, pad_lo - approach_m, tip),
        (0.5 * w, 0.5 * o + tp, hp, pad_lo, tip),
        (0.5 * o + tp, 0.5 * o + tp + tf, hf, base - approach_m, tip),
        (0.5 * w + tp, 0.5 * o + tp + tf, hf, base, tip),
        (np.zeros(shape), np.full(shape, 0.5 * g.palm_x_m), 0.5 * g.palm_y_m,
         base - g.palm_z_m - approach_m, base),
    ]
    for b, (x0, x1, hy, z0, z1) in enumerate(rows):
        box[..., b, 0, 0], box[..., b, 1, 0] = x0, x1
        box[..., b, 0, 1], box[..., b, 1, 1] = -hy, hy
        box[..., b, 0, 2], box[..., b, 1, 2] = z0, z1
    return box


def pose_boxes(gripper: GripperParams, T_world_gripper, width: float, opening: float | None,
               offset: float) -> list[dict]:
    """The gripper's solid boxes at one pose, world frame (for drawing and checks).

    Parameters
    ----------
    T_world_gripper : (4, 4) float64
        Grasp frame (module docstring).
    width : float
        Grasp width, metres.
    opening : float or None
        Distance between the pad faces; ``None`` = closed on the grasp (``opening = width``).
    offset : float
        Contact position along the pad (pad centre ``z``), metres.

    Returns
    -------
    list of dict
        Five boxes (two pads, two fingers, the palm): ``name``, ``centre (3,)``,
        ``half_size (3,)`` (along the grasp frame's x, y, z), ``R (3, 3)`` (columns: the box
        axes in the world = the grasp frame's).
    """
    T = np.asarray(T_world_gripper, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_world_gripper: expected a finite (4, 4) pose, got shape {T.shape}")
    o = float(width if opening is None else opening)
    g = gripper
    tip = offset + 0.5 * g.pad_length_m
    base = tip - g.finger_length_m
    local = []
    for s, side in ((-1.0, "1"), (1.0, "2")):
        local.append((f"pad{side}", s * (0.5 * o + 0.5 * g.pad_thickness_m), 0.0, offset,
                      (0.5 * g.pad_thickness_m, 0.5 * g.pad_width_m, 0.5 * g.pad_length_m)))
        local.append((f"finger{side}",
                      s * (0.5 * o + g.pad_thickness_m + 0.5 * g.finger_thickness_m), 0.0,
                      0.5 * (base + tip),
                      (0.5 * g.finger_thickness_m, 0.5 * g.finger_width_m,
                       0.5 * g.finger_length_m)))
    local.append(("palm", 0.0, 0.0, base - 0.5 * g.palm_z_m,
                  (0.5 * g.palm_x_m, 0.5 * g.palm_y_m, 0.5 * g.palm_z_m)))
    R, t = T[:3, :3], T[:3, 3]
    return [{"name": name, "centre": t + R @ np.array([x, y, z]),
             "half_size": np.array(half), "R": R.copy()}
            for name, x, y, z, half in local]


def down_reference(closing: np.ndarray) -> np.ndarray:
    """``(g, 3)`` unit vectors perpendicular to each closing axis, closest to straight down.

    World ``-z`` minus its closing component; where the closing axis is vertical (within
    1e-6), world ``-x`` minus its closing component (as ``common.grasp_pose.gripper_pose``).
    """
    a = np.atleast_2d(np.asarray(closing, dtype=np.float64))
    ref = np.zeros_like(a)
    ref[:, 2] = -1.0
    e0 = ref - (a @ np.array([0.0, 0.0, -1.0]))[:, None] * a
    n = np.linalg.norm(e0, axis=1)
    vertical = n <= 1e-6
    if vertical.any():
        side = np.array([-1.0, 0.0, 0.0])
        e0[vertical] = side - (a[vertical] @ side)[:, None] * a[vertical]
        n[vertical] = np.linalg.norm(e0[vertical], axis=1)
    return e0 / n[:, None]


def grasp_frames(p1, p2, angles) -> np.ndarray:
    """Grasp frames for contact pairs and approach angles about the closing axis.

    Parameters
    ----------
    p1, p2 : (g, 3) float64
        Contacts, metres (distinct).
    angles : (k,) float64
        Approach angles, radians, about the closing axis: 0 is :func:`down_reference`,
        positive turns towards ``closing x reference``.

    Returns
    -------
    (g, k, 4, 4) float64
        ``T_world_gripper``: x = unit ``p2 - p1``, z = ``cos(phi) e0 + sin(phi) (x x e0)``,
        y = z x x, origin = ``(p1 + p2) / 2``.
    """
    p1 = np.atleast_2d(np.asarray(p1, dtype=np.float64))
    p2 = np.atleast_2d(np.asarray(p2, dtype=np.float64))
    x, _ = contact_axes(p1, p2, "grasp_frames")
    e0 = down_reference(x)
    e1 = np.cross(x, e0)
    phi = np.asarray(angles, dtype=np.float64)
    z = (np.cos(phi)[None, :, None] * e0[:, None, :] + np.sin(phi)[None, :, None] * e1[:, None])
    xb = np.broadcast_to(x[:, None, :], z.shape)
    y = np.cross(z, xb)
    T = np.zeros(z.shape[:2] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = xb, y, z
    T[..., :3, 3] = (0.5 * (p1 + p2))[:, None, :]
    T[..., 3, 3] = 1.0
    return T
