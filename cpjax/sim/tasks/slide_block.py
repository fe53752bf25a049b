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

from cpjax.sim import scene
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
        """Two face-on pushes (an L-shaped path along the block's own axes).

        A flat pusher centred on a block face pushes it straight without turning it, while
        a push at an arbitrary angle hits a corner first and lets the block veer off; so the
        offset to the goal is split along the block's face normals and pushed in two legs:
        lower the closed gripper behind the block, push, lift, go behind it again, push.
        """
        info = ep.info
        yaw = info.yaw
        e1 = jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
        e2 = jnp.array([-jnp.sin(yaw), jnp.cos(yaw)])
        delta = info.goal[:2] - info.block[:2]
        a, b = jnp.dot(delta, e1), jnp.dot(delta, e2)
        z = scene.TABLE_Z + 0.02
        up = jnp.array([0.0, 0.0, 0.1])

        def leg(centre, axis, length):
            u = axis * jnp.where(length < 0, -1.0, 1.0)
            ang = jnp.arctan2(u[1], u[0])
            # The hand's x axis points along the push: the closed fingers' 3.6 cm face the
            # block. The gripper is symmetric under a half turn: keep |yaw| <= 90 degrees.
            ang = jnp.where(ang > math.pi / 2, ang - math.pi, jnp.where(ang < -math.pi / 2, ang + math.pi, ang))
            q = base.top_down_quat(ang)
            start = centre - u * (HALF + FINGER_HALF_X + 0.02)
            end = centre + axis * length - u * (HALF + FINGER_HALF_X)
            s3, e3 = jnp.append(start, z), jnp.append(end, z)
            return q, s3, e3

        def l_path(ax1, l1, ax2, l2):
            q1, s1, f1 = leg(info.block[:2], ax1, l1)
            q2, s2, f2 = leg(info.block[:2] + ax1 * l1, ax2, l2)
            kfs = [base.keypose(s1 + up, q1, 0.0, 1.0), base.keypose(s1, q1, 0.0, 1.0),
                   base.keypose(f1, q1, 0.0, 1.0), base.keypose(f1 + up, q1, 0.0, 1.0),
                   base.keypose(s2 + up, q2, 0.0, 1.0), base.keypose(s2, q2, 0.0, 1.0),
                   base.keypose(f2, q2, 0.0, 1.0)]
            return jnp.stack(kfs), info.block[:2] + ax1 * l1

        # Of the two L-paths (along e1 first, or e2 first) take the one whose corner is nearer
        # the middle of the workspace: the other may leave the arm's reach.
        k_a, corner_a = l_path(e1, a, e2, b)
        k_b, corner_b = l_path(e2, b, e1, a)
        mid = jnp.array([np.mean(base.WORKSPACE[0]), np.mean(base.WORKSPACE[1])])
        first_a = jnp.linalg.norm(corner_a - mid) <= jnp.linalg.norm(corner_b - mid)
        kfs = jnp.where(first_a, k_a, k_b)
        return kfs, jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        block = d.xpos[world.body("block")]
        return jnp.linalg.norm(block[:2] - ep.info.goal[:2]) < SUCCESS_RADIUS
