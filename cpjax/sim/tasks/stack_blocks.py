"""stack_blocks: "stack {n} {colour} blocks" on the green platform (RLBench; 60 variations).

Variation v: n = 2 + v // 20 blocks to stack (2, 3 or 4), colour = PALETTE[v % 20].
Scene: 4 blocks of the target colour, 4 distractor blocks of one other colour (as RLBench's),
and a flat green platform. All placements are random grid cells of the workspace with random
yaw. Success (as RLBench's proximity check over the platform): at least n target-colour blocks
rest over the platform, which is only possible stacked.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_TARGET, N_DISTRACT = 4, 4
HALF = 0.025  # block half size (5 cm cubes, as RLBench's)
PLATFORM_HALF = 0.045
LIFT = 0.12  # how high above the table blocks are carried


class Info(NamedTuple):
    n: jax.Array  # int32, blocks to stack
    platform: jax.Array  # (3,) platform centre on the table top
    block_pos: jax.Array  # (8, 3) initial block centres
    block_yaw: jax.Array  # (8,)


class StackBlocks(base.Task):
    name = "stack_blocks"
    n_variations = 60
    max_keyframes = 4 * N_TARGET
    graspable = tuple(f"block{i}" for i in range(N_TARGET + N_DISTRACT))
    template = "stack {n} {colour} blocks"
    yaw_symmetry = 4  # square blocks: grasp yaws folded to [-45, 45) (base.grasp_yaw); place yaw 0
    # 52 box-box pairs (blocks with blocks, hand and fingers), at most 7 of them with overlapping
    # bounding spheres at once along 24 expert episodes (benchmarks/contact_pairs.py): collide
    # the 14 closest, 88 contact slots instead of 240.
    max_geom_pairs = 14

    def objects_xml(self) -> str:
        blocks = "\n".join(
            f'<body name="block{i}" pos="0 {0.1 * i} {scene.TABLE_Z + HALF}"><freejoint/>'
            f'<geom name="block{i}_g" type="box" size="{HALF} {HALF} {HALF}" mass="0.05" '
            f'rgba="1 0 0 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>'
            for i in range(N_TARGET + N_DISTRACT)
        )
        platform = (
            f'<body name="platform" pos="0.3 0 {scene.TABLE_Z}"><geom name="platform_g" type="box" '
            f'size="{PLATFORM_HALF} {PLATFORM_HALF} 0.002" rgba="0.1 0.7 0.2 1" {scene.NO_CONTACT}/></body>'
        )
        return blocks + "\n" + platform

    def instruction(self, variation: int) -> str:
        v = self.check_variation(variation)
        return self.template.format(n=2 + v // 20, colour=base.COLOUR_NAMES[v % 20])

    def sample(self, world, key, variation):
        k_pos, k_yaw, k_col = jax.random.split(key, 3)
        variation = jnp.asarray(variation, jnp.int32)
        n, colour = 2 + variation // 20, variation % 20
        xy = base.slots(k_pos, N_TARGET + N_DISTRACT + 1)
        yaw = jax.random.uniform(k_yaw, (N_TARGET + N_DISTRACT,), minval=-math.pi, maxval=math.pi)
        z = scene.TABLE_Z + HALF
        block_pos = jnp.concatenate([xy[:-1], jnp.full((xy.shape[0] - 1, 1), z)], -1)
        platform = jnp.array([xy[-1, 0], xy[-1, 1], scene.TABLE_Z])
        qpos = jnp.asarray(world.home_qpos)
        for i in range(N_TARGET + N_DISTRACT):
            qpos = base.free_qpos(world, qpos, f"block{i}", block_pos[i], yaw[i])
        # Distractors take one colour other than the target's.
        other = (colour + 1 + jax.random.randint(k_col, (), 0, 19)) % 20
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        cols = jnp.asarray(base.COLOUR_RGBA)
        for i in range(N_TARGET + N_DISTRACT):
            rgba = rgba.at[world.geom(f"block{i}_g")].set(cols[colour] if i < N_TARGET else cols[other])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("platform")].set(platform)
        info = Info(n=n, platform=platform, block_pos=block_pos, block_yaw=yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Per block: grasp (from above), lift, place on the stack (from above), retreat."""
        info = ep.info
        kfs = []
        for i in range(N_TARGET):
            p = info.block_pos[i]
            q = base.top_down_quat(base.grasp_yaw(info.block_yaw[i]))
            stack_z = scene.TABLE_Z + HALF * (2 * i + 1) + 0.008
            place = jnp.array([info.platform[0], info.platform[1], stack_z])
            q_place = base.top_down_quat(0.0)
            kfs += [
                base.keypose(p, q, 0.0, 0.0),  # grasp: approach from above, close
                base.keypose(p + jnp.array([0.0, 0.0, LIFT]), q, 0.0, 1.0),  # lift
                base.keypose(place, q_place, 1.0, 0.0),  # place from above, open
                base.keypose(place + jnp.array([0.0, 0.0, 0.1]), q_place, 1.0, 1.0),  # retreat
            ]
        return base.pad_keyframes(kfs, 4 * info.n, self.max_keyframes), 4 * info.n

    def interchangeable(self, keyframe, n_keyframes):
        """A grasp (keyframe 4 j) may take any target block not yet stacked; the expert takes
        them in index order, and their places are random. Only the blocks this demo stacks
        are its keyframes: with n < 4 the other 4 - n target blocks would do too."""
        if keyframe % 4:
            return (keyframe,)
        return tuple(range(keyframe, n_keyframes, 4))

    def success(self, world, d, ep):
        ids = jnp.array([world.body(f"block{i}") for i in range(N_TARGET)])
        pos = d.xpos[ids]
        over = jnp.all(jnp.abs(pos[:, :2] - ep.info.platform[:2]) < PLATFORM_HALF, -1)
        return jnp.sum(over) >= ep.info.n
