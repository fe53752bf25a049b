"""The Franka Emika Panda arm and hand, built from primitives, and its pure-JAX kinematics.

Kinematic chain: the published modified Denavit-Hartenberg parameters of the Panda (Franka
Control Interface documentation, "Robot and interface specifications"): a, d, alpha per joint,
the flange 0.107 m past joint 7, the hand turned -45 degrees about the flange's z, and the
tool centre point 0.1034 m past the flange along the hand's z. Joint limits come from the same
page. Visual/collision shapes are capsules and boxes of roughly the Panda's size; only the hand
and fingers collide (the arm links are seen by the cameras but have no contacts, as RLBench's
planner keeps them clear of the scene).

In modified DH, T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i). Since Tz commutes with Rz
and Tx with Rx, each body sits at pos = (a, 0, 0) + Rx(alpha) (0, 0, d) with quat = Rx(alpha)
and a hinge about its own z: that is how the MJCF below and `fk` are written.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cpjax import geometry as geo

# (a, d, alpha) of joints 1..7, metres and radians (Franka FCI, modified DH).
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107  # joint 7 -> flange along z
HAND_YAW = -math.pi / 4  # the hand is mounted at -45 degrees about the flange z
TCP_D = 0.1034  # flange -> tool centre point (between the finger pads)

# Joint limits (rad), Franka FCI.
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], np.float32)
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], np.float32)
# A comfortable home posture (RLBench's initial Panda configuration, rounded).
Q_HOME = np.array([0.0, 0.175, 0.0, -0.873, 0.0, 1.222, 0.785], np.float32)

BASE_POS = (-0.3, 0.0, 0.752)  # RLBench's Panda base: behind the workspace, on the table top
FINGER_MAX = 0.04  # each finger slides 0..0.04 m (0.08 m full opening)
N_ARM = 7
# Proportional gains (N m / rad) of the joint position actuators (Franka's own impedance
# controller uses gains of this order). Derivative gains kv = kp / KV_DIV make the joints about
# critically damped for our link inertias plus armature (kv = kp / 10 was overdamped, with a
# 0.1 s time constant, and lagged the path by 1 cm).
KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
KV_DIV = 25.0
FINGER_KP = 200.0

# Per-link (mass kg, capsule radius m), approximate Panda values.
LINK_MASS = (3.0, 3.0, 2.5, 2.5, 3.0, 1.5, 0.5)
LINK_RADIUS = (0.06, 0.06, 0.055, 0.055, 0.05, 0.045, 0.04)


def _body_frame(a: float, d: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat) of a modified-DH body in its parent frame."""
    pos = np.array([a, -math.sin(alpha) * d, math.cos(alpha) * d])
    quat = np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def wrist_camera_xyaxes() -> tuple[np.ndarray, str]:
    """Wrist camera (position in the hand frame, MJCF xyaxes): beside the hand, looking
    along the fingers at a point 0.2 m ahead so that the grasp region is in view."""
    eye = np.array([0.06, 0.0, 0.0])
    cv = geo.look_at(eye, np.array([0.0, 0.0, 0.2]), up=(-1.0, 0.0, 0.0))
    x_axis, y_axis = cv[:3, 0], -cv[:3, 1]  # MuJoCo camera y is up = -OpenCV y
    return eye, _fmt(np.concatenate([x_axis, y_axis]))


def mjcf(base_pos=BASE_POS, rgba="0.92 0.92 0.92 1", dark="0.15 0.15 0.15 1") -> str:
    """MJCF worldbody fragment of the arm (bodies link0..link7, hand, two fingers).

    Contacts: links have contype=conaffinity=0; hand and fingers are in contact class 2
    (contype 2, conaffinity 1), so they touch objects (class 1) but never each other or the
    table (the table is conaffinity 2 only if a scene wants it; see scene.py).
    """
    parts = [f'<body name="link0" pos="{_fmt(base_pos)}">']
    parts.append(
        f'<geom name="link0_g" type="capsule" fromto="0 0 0.02 0 0 0.2" size="0.07" '
        f'rgba="{rgba}" contype="0" conaffinity="0" mass="4"/>'
    )
    depth = 1
    for i, (a, d, alpha) in enumerate(DH):
        pos, quat = _body_frame(a, d, alpha)
        nxt = _body_frame(*DH[i + 1])[0] if i + 1 < len(DH) else np.array([0.0, 0.0, FLANGE_D])
        r = LINK_RADIUS[i]
        parts.append(f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">')
        parts.append(
            f'<joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" '
            f'armature="0.1" damping="1"/>'
        )
        # A link is a capsule from its origin to the next joint, plus a joint housing sphere.
        if np.linalg.norm(nxt) > 1e-6:
            parts.append(
                f'<geom type="capsule" fromto="0 0 0 {_fmt(nxt)}" size="{r}" rgba="{rgba}" '
                f'contype="0" conaffinity="0" mass="{LINK_MASS[i]}"/>'
            )
        else:
            parts.append(
                f'<geom type="sphere" size="{r * 1.1}" rgba="{rgba}" contype="0" conaffinity="0" '
                f'mass="{LINK_MASS[i]}"/>'
            )
        depth += 1
    hand_quat = (math.cos(HAND_YAW / 2), 0.0, 0.0, math.sin(HAND_YAW / 2))
    cam_pos, cam_xyaxes = wrist_camera_xyaxes()
    parts.append(f'<body name="hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hand_quat)}" gravcomp="1">')
    parts.append(
        f'<geom name="hand_g" type="box" pos="0 0 0.03" size="0.025 0.1 0.028" rgba="{rgba}" '
        f'contype="2" conaffinity="1" mass="0.7"/>'
    )
    parts.append(f'<site name="tcp" pos="0 0 {TCP_D}" size="0.005" rgba="1 0 0 0"/>')
    parts.append(f'<camera name="wrist" pos="{_fmt(cam_pos)}" xyaxes="{cam_xyaxes}" fovy="60"/>')
    for side, sign in (("left", 1.0), ("right", -1.0)):
        parts.append(f'<body name="finger_{side}" pos="0 0 0.0584" gravcomp="1">')
        parts.append(
            f'<joint name="finger_{side}" type="slide" axis="0 {sign:g} 0" range="0 {FINGER_MAX}" '
            f'armature="0.01" damping="5"/>'
        )
        parts.append(
            f'<geom name="finger_{side}_g" type="box" pos="0 {0.009 * sign:g} 0.027" '
            f'size="0.009 0.009 0.024" rgba="{dark}" contype="2" conaffinity="1" mass="0.05" '
            f'friction="1.5 0.01 0.001"/>'
        )
        parts.append("</body>")
    parts.append("</body>")  # hand
    parts.append("</body>" * (depth))
    return "\n".join(parts)


def actuators_mjcf() -> str:
    """Position actuators: one per arm joint, one per finger (both fingers get the same ctrl)."""
    lines = []
    for i in range(N_ARM):
        lines.append(
            f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{KP[i]}" kv="{KP[i] / KV_DIV}" '
            f'ctrlrange="{Q_MIN[i]} {Q_MAX[i]}"/>'
        )
    for side in ("left", "right"):
        lines.append(
            f'<position name="act_finger_{side}" joint="finger_{side}" kp="{FINGER_KP}" '
            f'kv="{FINGER_KP / 10}" ctrlrange="0 {FINGER_MAX}" forcerange="-40 40"/>'
        )
    return "\n".join(lines)


class ArmFrames(NamedTuple):
    """World poses along the chain. pos: (8, 3) joint frames 1..7 and the TCP; rot (8, 3, 3)."""

    pos: jax.Array
    rot: jax.Array


def _rx(alpha: float) -> np.ndarray:
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)


def _rz(q: jax.Array) -> jax.Array:
    c, s = jnp.cos(q), jnp.sin(q)
    z, o = jnp.zeros_like(q), jnp.ones_like(q)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def fk_frames(q: jax.Array, base_pos: jax.Array) -> ArmFrames:
    """Forward kinematics of the arm for joint angles q (7,) with the base at base_pos (3,)."""
    pos, rot = jnp.asarray(base_pos, jnp.float32), jnp.eye(3, dtype=jnp.float32)
    out_p, out_r = [], []
    for i, (a, d, alpha) in enumerate(DH):
        p_local, _ = _body_frame(a, d, alpha)
        pos = pos + rot @ jnp.asarray(p_local, jnp.float32)
        rot = rot @ _rx(alpha) @ _rz(q[i])
        out_p.append(pos)
        out_r.append(rot)
    hand_rot = rot @ np.asarray(_rz_np(HAND_YAW), np.float32)
    tcp = pos + rot @ jnp.array([0.0, 0.0, FLANGE_D + TCP_D])
    out_p.append(tcp)
    out_r.append(hand_rot)
    return ArmFrames(jnp.stack(out_p), jnp.stack(out_r))


def _rz_np(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def fk(q: jax.Array, base_pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Tool-centre-point pose: (position (3,), rotation (3, 3)) in the world frame."""
    frames = fk_frames(q, base_pos)
    return frames.pos[-1], frames.rot[-1]


# --- the arm in a built world -------------------------------------------------------------


class Robot(NamedTuple):
    """Static indices of the arm in a world (see scene.World); NumPy, so usable under jit."""

    arm_qadr: np.ndarray
    arm_dofadr: np.ndarray
    finger_qadr: np.ndarray
    hand_body: int
    graspable: np.ndarray
    weld_ids: np.ndarray
    base_pos: np.ndarray
    # (G, K): each graspable body's collision geoms, padded with -1 (grasp.grasp_candidate's
    # fallback, for an object held by a part far from its origin)
    grasp_geoms: np.ndarray


def robot_of(m: mjx.Model) -> Robot:
    """The arm's static indices, looked up by name in a model built by scene.build_world.

    Graspable objects are the bodies with a weld named "grasp_<body>".
    """
    ids = lambda kind, names: [mjx.name2id(m, kind, n) for n in names]  # noqa: E731
    jnt = ids(mujoco.mjtObj.mjOBJ_JOINT, [f"joint{i + 1}" for i in range(N_ARM)])
    fng = ids(mujoco.mjtObj.mjOBJ_JOINT, ["finger_left", "finger_right"])
    welds = [i for i in range(m.neq) if (mjx.id2name(m, mujoco.mjtObj.mjOBJ_EQUALITY, i) or "").startswith("grasp_")]
    graspable = np.asarray(m.eq_obj2id)[welds].astype(np.int32)
    body, con = np.asarray(m.geom_bodyid), (np.asarray(m.geom_contype) != 0) | (np.asarray(m.geom_conaffinity) != 0)
    geoms = [np.flatnonzero((body == b) & con) for b in graspable]
    k = max([len(g) for g in geoms], default=0)
    grasp_geoms = np.full((len(graspable), k), -1, np.int32)
    for i, g in enumerate(geoms):
        grasp_geoms[i, :len(g)] = g
    return Robot(
        arm_qadr=np.asarray(m.jnt_qposadr)[jnt].astype(np.int32),
        arm_dofadr=np.asarray(m.jnt_dofadr)[jnt].astype(np.int32),
        finger_qadr=np.asarray(m.jnt_qposadr)[fng].astype(np.int32),
        hand_body=mjx.name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand"),
        graspable=graspable,
        weld_ids=np.asarray(welds, np.int32),
        base_pos=np.asarray(BASE_POS, np.float32),
        grasp_geoms=grasp_geoms,
    )


def tcp_pose(d: mjx.Data, rb: Robot) -> tuple[jax.Array, jax.Array]:
    """Tool centre point (position (3,), quaternion (4,)) from the arm joints in d."""
    p, r = fk(d.qpos[rb.arm_qadr], rb.base_pos)
    return p, geo.mat_to_quat(r)
