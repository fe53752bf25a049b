"""slide_block_to_color_target: "slide the block to {colour} target" (RLBench; 4 variations).

A block and four flat targets (green, blue, pink, yellow: RLBench's four) lie at random places
on the table; variation v is the target colour to slide the block onto. The block is pushed,
never grasped: the expert pushes it face-on with the closed gripper, in two legs. Success: the block's centre lies within SUCCESS_RADIUS of the target's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import control, scene
from cpjax.sim.tasks import base

TARGETS = (("green", (0.0, 0.6, 0.1)), ("blue", (0.05, 0.2, 0.9)), ("pink", (1.0, 0.55, 0.75)),
           ("yellow", (0.95, 0.9, 0.1)))
HALF = 0.025  # block half size
TARGET_HALF = 0.05
SUCCESS_RADIUS = 0.04
# Viscous damping (N s/m, N m s/rad) on the block's free joint: the block stops within about a
# centimetre of where the pusher leaves it (quasi-static pushing, as in RLBench's demos) instead
# of sliding on for decimetres after the executor's fast pushes.
BLOCK_DAMPING = 15.0
REGION = ((0.1, 0.36), (-0.26, 0.26))
FINGER_HALF_X = 0.009  # closed fingers' half thickness along the push
TARGET_RGBA = np.array([(*c, 1.0) for _, c in TARGETS], np.float32)


class Info(NamedTuple):
    block: jax.Array  # (3,) initial block centre
    targets: jax.Array  # (4, 3) target centres on the table
    goal: jax.Array  # (3,) the instructed target
    yaw: jax.Array  # () initial block yaw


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
        # The pusher works behind the block, up to 7 cm beyond it: keep everything 10 cm further
        # from the robot than the shared workspace, where a top-down hand cannot reach the table.
        xy = base.slots(k_pos, 1 + len(TARGETS), grid=(3, 5), region=REGION)
        block = jnp.array([xy[0, 0], xy[0, 1], scene.TABLE_Z + HALF])
        targets = jnp.concatenate([xy[1:], jnp.full((len(TARGETS), 1), scene.TABLE_Z)], -1)
        yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "block", block, yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos)
        for i in range(len(TARGETS)):
            body_pos = body_pos.at[world.body(f"target{i}")].set(targets[i])
        info = Info(block=block, targets=targets, goal=targets[variation], yaw=yaw)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Face-on pushes along the block's own axes: an L-shaped path in two legs.

        A flat pusher centred on a block face moves the block straight without turning it;
        pushing obliquely lets the block slip sideways along the fingers (seen: 4 cm off at
        40 degrees). So the offset to the goal is split along the block's two face normals and
        pushed leg by leg: hover behind the block, lower the closed gripper, push, lift. Of the
        two L-paths, the expert takes the one with the longer first leg, a choice made in the
        block's own frame, so a scene moved by the training augmentation (a yaw and a shift)
        keeps its label; unless only the other L-path is in reach (`control.reaches`: the
        executor's IK, keypose after keypose; near the base a top-down hand cannot reach the
        table), and if neither is, the one whose corner lies farther from the robot.
        """
        info = ep.info
        e1 = jnp.array([jnp.cos(info.yaw), jnp.sin(info.yaw)])
        e2 = jnp.array([-jnp.sin(info.yaw), jnp.cos(info.yaw)])
        delta = info.goal[:2] - info.block[:2]
        a, b = jnp.dot(delta, e1), jnp.dot(delta, e2)
        z = scene.TABLE_Z + 0.02
        up = jnp.array([0.0, 0.0, 0.045])  # fingertips clear the block top by 9 mm

        def leg(centre, axis, length):
            u = axis * jnp.where(length < 0, -1.0, 1.0)
            # The hand's x axis along the push puts the closed fingers' flat 3.6 cm side on the
            # face; the gripper is symmetric under a half turn: keep |yaw| <= 90 degrees.
            yaw = jnp.mod(jnp.arctan2(u[1], u[0]) + math.pi / 2, math.pi) - math.pi / 2
            start = centre - u * (HALF + FINGER_HALF_X + 0.02)
            end = centre + axis * length - u * (HALF + FINGER_HALF_X)
            return base.top_down_quat(yaw), jnp.append(start, z), jnp.append(end, z)

        def l_path(ax1, l1, ax2, l2):
            q1, s1, f1 = leg(info.block[:2], ax1, l1)
            q2, s2, f2 = leg(info.block[:2] + ax1 * l1, ax2, l2)
            kfs = [base.keypose(s1 + up, q1, 0.0, 1.0), base.keypose(s1, q1, 0.0, 1.0),
                   base.keypose(f1, q1, 0.0, 1.0), base.keypose(f1 + up, q1, 0.0, 1.0),
                   base.keypose(s2 + up, q2, 0.0, 1.0), base.keypose(s2, q2, 0.0, 1.0),
                   base.keypose(f2, q2, 0.0, 1.0)]
            return jnp.stack(kfs), info.block[:2] + ax1 * l1

        k_a, corner_a = l_path(e1, a, e2, b)
        k_b, corner_b = l_path(e2, b, e1, a)
        rb = control.robot_of(world.mjx_model)
        reach_a, reach_b = jax.vmap(lambda k: control.reaches(rb, k))(jnp.stack([k_a, k_b]))  # one IK program
        longer_a = jnp.abs(a) >= jnp.abs(b)  # block-frame lengths: unchanged by moving the scene
        farther_a = corner_a[0] >= corner_b[0]
        first_a = jnp.where(reach_a == reach_b, jnp.where(reach_a, longer_a, farther_a), reach_a)
        return jnp.where(first_a, k_a, k_b), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        block = d.xpos[world.body("block")]
        return jnp.linalg.norm(block[:2] - ep.info.goal[:2]) < SUCCESS_RADIUS
