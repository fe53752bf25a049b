"""slide_block_to_color_target: "slide the block to {colour} target" (RLBench; 4 variations).

As in RLBench, the block and the four flat targets (green, blue, pink, yellow: RLBench's four)
form one rigid layout, and only the layout is placed at random (a table position and a yaw);
variation v is the target colour to slide the block onto. RLBench's demos follow waypoints
fixed in that layout: straight pushes to two of the targets (green and pink there), L-shaped
ones to the other two. Here, in the layout's frame (x' along one of the block's face
normals, y' along the other, D = SPACING):

    green (D, 0) and pink (0, D): one straight push along x' or y';
    blue (D, -D): along x' onto green's place, then along -y';
    yellow (-D, D): along y' onto pink's place, then along -x'.

So every keypose sits at the block or at a target. The block is pushed, never grasped: face-on
with the closed gripper. Success: the block's centre lies within SUCCESS_RADIUS of the target's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import ik, robot, scene
from cpjax.sim.tasks import base

TARGETS = (("green", (0.0, 0.6, 0.1)), ("blue", (0.05, 0.2, 0.9)), ("pink", (1.0, 0.55, 0.75)),
           ("yellow", (0.95, 0.9, 0.1)))
HALF = 0.025  # block half size
TARGET_HALF = 0.05
SPACING = 0.12  # D: block-to-target offset along a layout axis (targets 2 cm apart edge to edge)
# Each target's pushes, in TARGETS' order: (first axis, its length in units of D; second axis,
# its length; 0: a straight push). Axis 0 is x', 1 is y'. The target sits where they end.
LEGS = ((0, 1.0, 1, 0.0), (0, 1.0, 1, -1.0), (1, 1.0, 0, 0.0), (1, 1.0, 0, -1.0))
LAYOUT = np.array([np.eye(2)[a1] * l1 + np.eye(2)[a2] * l2 for a1, l1, a2, l2 in LEGS], np.float32) * SPACING
SUCCESS_RADIUS = 0.04
# Viscous damping (N s/m, N m s/rad) on the block's free joint: the block stops within about a
# centimetre of where the pusher leaves it (quasi-static pushing, as in RLBench's demos) instead
# of sliding on for decimetres after the executor's fast pushes.
BLOCK_DAMPING = 15.0
# Where the layout's origin (the block) is placed, and its yaw range: every push of every
# variation stays where the executor's top-down hand reaches the table (checked over the
# whole range by tests/sim/test_tasks.py::test_slide_block_layout_is_reachable).
REGION = ((0.12, 0.3), (-0.2, 0.2))
YAW_RANGE = math.pi  # any yaw: RLBench's Task.base_rotation_bounds default, (0, 0, +-3.14), which this task keeps
FINGER_HALF_X = 0.009  # closed fingers' half thickness along the push
TARGET_RGBA = np.array([(*c, 1.0) for _, c in TARGETS], np.float32)


class Info(NamedTuple):
    block: jax.Array  # (3,) initial block centre: the layout's origin
    targets: jax.Array  # (4, 3) target centres on the table
    goal: jax.Array  # (3,) the instructed target
    yaw: jax.Array  # () the layout's (and the block's) yaw


def layout_axes(yaw: jax.Array) -> jax.Array:
    """(2, 2) rows x' and y': the world table directions of a layout turned by `yaw`."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, s], [-s, c]])


def layout_targets(origin: jax.Array, yaw: jax.Array) -> jax.Array:
    """(4, 2) world table positions of the targets of a layout at `origin` (2,) turned by `yaw`."""
    return origin + jnp.asarray(LAYOUT) @ layout_axes(yaw)


def push_path(origin: jax.Array, yaw: jax.Array, variation: jax.Array):
    """The expert's keyposes (7, 9) and their count (3 for a straight push, 7 for an L) for the
    block at `origin` (2,) of a layout turned by `yaw`, to target `variation`.

    Each leg: hover behind the block, lower the closed gripper, push face-on (the hand's x axis
    along the push puts the closed fingers' flat 3.6 cm side on the face: a flat pusher
    centred on a face moves the block straight without turning it). An L lifts between legs.
    """
    axes = layout_axes(yaw)
    legs = jnp.asarray(np.array(LEGS, np.float32))[variation]
    ax1, ax2 = axes[legs[0].astype(jnp.int32)], axes[legs[2].astype(jnp.int32)]
    l1, l2 = legs[1] * SPACING, legs[3] * SPACING
    z = scene.TABLE_Z + 0.02
    up = jnp.array([0.0, 0.0, 0.045])  # fingertips clear the block top by 9 mm

    def leg(centre, axis, length):
        u = axis * jnp.where(length < 0, -1.0, 1.0)
        # The gripper is symmetric under a half turn: keep |yaw| <= 90 degrees.
        hand_yaw = jnp.mod(jnp.arctan2(u[1], u[0]) + math.pi / 2, math.pi) - math.pi / 2
        start = centre - u * (HALF + FINGER_HALF_X + 0.02)
        end = centre + axis * length - u * (HALF + FINGER_HALF_X)
        return base.top_down_quat(hand_yaw), jnp.append(start, z), jnp.append(end, z)

    q1, s1, f1 = leg(origin, ax1, l1)
    q2, s2, f2 = leg(origin + ax1 * l1, ax2, l2)
    kfs = [base.keypose(s1 + up, q1, 0.0, 1.0), base.keypose(s1, q1, 0.0, 1.0),
           base.keypose(f1, q1, 0.0, 1.0), base.keypose(f1 + up, q1, 0.0, 1.0),
           base.keypose(s2 + up, q2, 0.0, 1.0), base.keypose(s2, q2, 0.0, 1.0),
           base.keypose(f2, q2, 0.0, 1.0)]
    n = jnp.where(legs[3] == 0.0, 3, 7).astype(jnp.int32)
    return base.pad_keyframes(kfs, n, len(kfs)), n


def path_reachable(world, origin: jax.Array, yaw: jax.Array, variation: jax.Array) -> jax.Array:
    """bool: the executor's IK reaches every keypose of `push_path` (`ik.reaches`)."""
    return ik.reaches(robot.robot_of(world.mjx_model), push_path(origin, yaw, variation)[0])


class SlideBlockToColorTarget(base.Task):
    name = "slide_block_to_color_target"
    n_variations = len(TARGETS)
    max_keyframes = 7
    template = "slide the block to {colour} target"
    yaw_symmetry = 2  # the closed gripper pushes alike under a half turn; the expert folds to [-90, 90)

    def objects_xml(self) -> str:
        block = (f'<body name="block" pos="0 0 {scene.TABLE_Z + HALF}"><joint type="free" damping="{BLOCK_DAMPING}"/>'
                 f'<geom name="block_g" type="box" size="{HALF} {HALF} {HALF}" mass="0.1" rgba="0.8 0.1 0.1 1" '
                 f'{scene.OBJECT_CONTACT} friction="0.6 0.01 0.001"/></body>')
        targets = "\n".join(
            f'<body name="target{i}" pos="0 {0.12 * i} {scene.TABLE_Z}"><geom name="target{i}_g" type="box" '
            f'size="{TARGET_HALF} {TARGET_HALF} 0.001" rgba="{" ".join(map(str, TARGET_RGBA[i]))}" '
            f'{scene.NO_CONTACT}/></body>' for i in range(len(TARGETS)))
        return block + "\n" + targets

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=TARGETS[self.check_variation(variation)][0])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_yaw = jax.random.split(key)
        (x0, x1), (y0, y1) = REGION
        origin = jax.random.uniform(k_pos, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        yaw = jax.random.uniform(k_yaw, (), minval=-YAW_RANGE, maxval=YAW_RANGE)
        block = jnp.append(origin, scene.TABLE_Z + HALF)
        # The targets' centres turn with the layout; their squares keep the world's axes (an
        # episode moves fixed bodies but does not turn them).
        targets = jnp.concatenate([layout_targets(origin, yaw), jnp.full((len(TARGETS), 1), scene.TABLE_Z)], -1)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "block", block, yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos)
        for i in range(len(TARGETS)):
            body_pos = body_pos.at[world.body(f"target{i}")].set(targets[i])
        info = Info(block=block, targets=targets, goal=targets[variation], yaw=yaw)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """RLBench's fixed waypoints of the layout (`push_path`)."""
        return push_path(ep.info.block[:2], ep.info.yaw, ep.variation)

    def success(self, world, d, ep):
        block = d.xpos[world.body("block")]
        return jnp.linalg.norm(block[:2] - ep.info.goal[:2]) < SUCCESS_RADIUS
