"""sweep_to_dustpan_of_size: "sweep dirt to the {size} dustpan" (RLBench; 2 variations: tall, short).

Five pieces of dirt (RLBench's DIRT_NUM = 5; small boxes here) lie in a pile on the table; a
broom lies near the robot; two dustpans stand side by side beyond the pile, their mouths
facing the robot: a tall one (a long upright handle) and a short one (a stub handle), alike
otherwise. Variation v names the dustpan, in RLBench's order (rlbench/tasks/
sweep_to_dustpan_of_size.py: self._dustpan_sizes = ['tall', 'short']).

The broom is a handle (capsule) with a crosswise head (box) at its end; its body origin, the
grasp point, lies GRIP_TO_HEAD behind the head on the handle. Contact classes of this task:
the broom's head (contype 16) meets the dirt (conaffinity 16 | 4) and the table; the handle
meets only the table; the dirt meets the table and the head, not itself (the pieces slide
through one another, a proxy for dirt that piles up), nor the hand. The dustpans are visual
(their floors are flush with the table). The dirt's free joints are damped so the pieces stop
with the head (see reach_and_drag on pushing through soft contacts); the broom's inertia is
large so that the grasp weld holds it firmly (same reason).

The expert grasps the broom's handle top-down, lifts it, turns it along the sweep direction
(from the pile's centre to the named dustpan's centre), lowers the head behind the pile,
sweeps in SWEEP_SEGMENTS keyframes until the head's face is just past the dustpan's centre,
and lifts the broom clear.

Placement: the pile's centre is uniform over PILE_REGION, each piece within PILE_HALF of it
with a random yaw; the dustpans' midpoint is uniform over PAN_REGION, which dustpan is on the
left is drawn at random (their yaw is fixed: an Episode moves fixed bodies, it does not turn
them); the broom's grasp point is uniform over BROOM_REGION, the broom lying across the table
(its head towards the middle) within BROOM_TILT of the world y.

Success (RLBench: DetectedCondition(dirt_i, success_{size}) for all five pieces, the named
dustpan's proximity sensor): every piece's centre lies inside the named dustpan's floor
(PAN_DEPTH deep, 2 PAN_HALF_W wide) and below PAN_WALL_H.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import control, ik, robot, scene
from cpjax.sim.tasks import base

OPTIONS = ("tall", "short")
N_DIRT = 5
DIRT_HALF = 0.008  # dirt piece half size (m)
DIRT_MASS = 0.05
DIRT_DAMPING = 1.5  # N s/m: c / m = 30 / s, as reach_and_drag's cube
PILE_HALF = 0.025  # pieces lie within this of the pile centre (x and y)
HANDLE_R = 0.012  # broom handle radius (= head half height: both rest on the table)
HEAD_HX, HEAD_HY = 0.01, 0.07  # head half thickness (along the handle), half width
GRIP_TO_HEAD = 0.1  # grasp point to the head's centre
HANDLE_BACK = 0.15  # the handle runs this far behind the grasp point
BROOM_MASS, BROOM_INERTIA = 0.3, 0.03  # kg, kg m^2 (see reach_and_drag's stick)
PAN_DEPTH, PAN_HALF_W, PAN_WALL_H = 0.1, 0.075, 0.04  # dustpan floor depth, half width, wall height
PAN_GAP = 0.1  # each dustpan's centre lies this far left or right of their midpoint
TALL_H, SHORT_H = 0.3, 0.08  # handle heights
PILE_REGION = ((0.26, 0.29), (-0.05, 0.05))
PAN_REGION = ((0.43, 0.45), (-0.02, 0.02))
BROOM_REGION = ((0.1, 0.14), (-0.12, 0.12))
BROOM_TILT = math.radians(8.0)
SWEEP_Z = HANDLE_R + 0.005  # the held handle's axis above the table (head 5 mm clear)
BEHIND = PILE_HALF * math.sqrt(2.0) + DIRT_HALF * math.sqrt(2.0) + 0.02  # head face behind the pile centre
PAST = -0.015  # the sweep ends with the head's face this far past the dustpan's centre (dirt lies on it)
SWEEP_SEGMENTS = 2
LIFT = 0.2
WRIST_NEUTRAL_YAW = math.pi / 4  # see turn_tap
HEAD_CONTACT = 'contype="16" conaffinity="4"'  # meets the table (4) and the dirt
HANDLE_CONTACT = 'contype="0" conaffinity="4"'  # meets the table only
DIRT_CONTACT = 'contype="0" conaffinity="20"'  # meets the table (4) and the head (16)


class Info(NamedTuple):
    dirt: jax.Array  # (5, 3) piece centres at reset
    pile: jax.Array  # (2,) pile centre
    pans: jax.Array  # (2, 3) floor centres of the tall and the short dustpan
    broom: jax.Array  # (3,) broom grasp point at reset
    broom_yaw: jax.Array  # () direction from the grasp point to the head


def _wrap(a):
    return jnp.mod(a + math.pi, 2 * math.pi) - math.pi


def _pan_xml(size: str, handle_h: float) -> str:
    grey, dark = "0.3 0.45 0.7 1", "0.2 0.3 0.5 1"
    hx, hy, t = PAN_DEPTH / 2, PAN_HALF_W, 0.003
    return (
        f'<body name="pan_{size}" pos="0.44 0 {scene.TABLE_Z}">'
        f'<geom name="pan_{size}_floor" type="box" pos="0 0 0.0008" size="{hx} {hy} 0.0008" rgba="{grey}" {scene.NO_CONTACT}/>'
        f'<geom name="pan_{size}_back" type="box" pos="{hx + t} 0 {PAN_WALL_H / 2}" size="{t} {hy + 2 * t} {PAN_WALL_H / 2}" '
        f'rgba="{grey}" {scene.NO_CONTACT}/>'
        f'<geom name="pan_{size}_left" type="box" pos="0 {hy + t} {PAN_WALL_H / 4}" size="{hx} {t} {PAN_WALL_H / 4}" '
        f'rgba="{grey}" {scene.NO_CONTACT}/>'
        f'<geom name="pan_{size}_right" type="box" pos="0 {-hy - t} {PAN_WALL_H / 4}" size="{hx} {t} {PAN_WALL_H / 4}" '
        f'rgba="{grey}" {scene.NO_CONTACT}/>'
        f'<geom name="pan_{size}_handle" type="capsule" fromto="{hx + 2 * t} 0 {PAN_WALL_H} {hx + 2 * t} 0 {handle_h}" '
        f'size="0.01" rgba="{dark}" {scene.NO_CONTACT}/>'
        "</body>")


class SweepToDustpanOfSize(base.Task):
    name = "sweep_to_dustpan_of_size"
    n_variations = len(OPTIONS)
    max_keyframes = 5 + SWEEP_SEGMENTS
    graspable = ("broom",)
    template = "sweep dirt to the {size} dustpan"

    def objects_xml(self) -> str:
        head_x = GRIP_TO_HEAD
        broom = (
            f'<body name="broom" pos="0.05 0 {scene.TABLE_Z + HANDLE_R}"><freejoint/>'
            f'<inertial pos="0 0 0" mass="{BROOM_MASS}" diaginertia="{BROOM_INERTIA} {BROOM_INERTIA} {BROOM_INERTIA}"/>'
            f'<geom name="broom_handle" type="capsule" fromto="{-HANDLE_BACK} 0 0 {head_x - HEAD_HX} 0 0" size="{HANDLE_R}" '
            f'rgba="0.65 0.45 0.25 1" {HANDLE_CONTACT}/>'
            f'<geom name="broom_head" type="box" pos="{head_x} 0 0" size="{HEAD_HX} {HEAD_HY} {HANDLE_R}" '
            f'rgba="0.85 0.7 0.2 1" {HEAD_CONTACT} friction="1 0.01 0.001"/></body>')
        dirt = "\n".join(
            f'<body name="dirt{i}" pos="0.25 {0.03 * i} {scene.TABLE_Z + DIRT_HALF}">'
            f'<joint type="free" damping="{DIRT_DAMPING}"/>'
            f'<geom name="dirt{i}_g" type="box" size="{DIRT_HALF} {DIRT_HALF} {DIRT_HALF}" mass="{DIRT_MASS}" '
            f'rgba="0.35 0.25 0.15 1" {DIRT_CONTACT} friction="1 0.01 0.001"/></body>' for i in range(N_DIRT))
        return "\n".join([broom, dirt, _pan_xml("tall", TALL_H), _pan_xml("short", SHORT_H)])

    def instruction(self, variation: int) -> str:
        return self.template.format(size=OPTIONS[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pile, k_dirt, k_dyaw, k_pan, k_side, k_broom, k_tilt = jax.random.split(key, 7)

        def uniform(k, region, shape=()):
            (x0, x1), (y0, y1) = region
            return jax.random.uniform(k, shape + (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))

        pile = uniform(k_pile, PILE_REGION)
        dxy = pile + jax.random.uniform(k_dirt, (N_DIRT, 2), minval=-PILE_HALF, maxval=PILE_HALF)
        dirt = jnp.concatenate([dxy, jnp.full((N_DIRT, 1), scene.TABLE_Z + DIRT_HALF)], -1)
        dyaw = jax.random.uniform(k_dyaw, (N_DIRT,), minval=-math.pi, maxval=math.pi)
        mid = uniform(k_pan, PAN_REGION)
        tall_left = jax.random.bernoulli(k_side)
        side = jnp.where(tall_left, 1.0, -1.0) * jnp.array([1.0, -1.0])  # tall, short
        pans = jnp.stack([jnp.array([mid[0], mid[1] + PAN_GAP * s, scene.TABLE_Z]) for s in (side[0], side[1])])
        bxy = uniform(k_broom, BROOM_REGION)
        toward = jnp.where(bxy[1] > 0, -math.pi / 2, math.pi / 2)  # the head towards the middle
        broom_yaw = toward + jax.random.uniform(k_tilt, (), minval=-BROOM_TILT, maxval=BROOM_TILT)
        broom = jnp.array([bxy[0], bxy[1], scene.TABLE_Z + HANDLE_R])
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "broom", broom, broom_yaw)
        for i in range(N_DIRT):
            qpos = base.free_qpos(world, qpos, f"dirt{i}", dirt[i], dyaw[i])
        body_pos = jnp.asarray(world.mj_model.body_pos)
        body_pos = body_pos.at[world.body("pan_tall")].set(pans[0]).at[world.body("pan_short")].set(pans[1])
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        info = Info(dirt=dirt, pile=pile, pans=pans, broom=broom, broom_yaw=broom_yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Grasp, lift, carry over the start turning the broom along the sweep, lower the head
        behind the pile, sweep (SWEEP_SEGMENTS keyframes), lift. Of the two grasp yaws, the one
        whose grasp and sweep poses the executor's IK reaches and that keeps the wrist nearer
        its neutral yaw is used."""
        info = ep.info
        goal = info.pans[ep.variation, :2]
        delta = goal - info.pile
        u = delta / jnp.maximum(jnp.linalg.norm(delta), 1e-6)
        face = GRIP_TO_HEAD - HEAD_HX  # grasp point to the head's pushing face
        start = info.pile - BEHIND * u - face * u
        end = goal + PAST * u - face * u
        ang = jnp.arctan2(u[1], u[0])
        z = scene.TABLE_Z + SWEEP_Z
        rb = robot.robot_of(world.mjx_model)

        def unreachable(p, h):
            good = ik.ik_best(rb, p, base.top_down_quat(h), jnp.asarray(robot.Q_HOME), control.ControlConfig())[3]
            return jnp.where(good, 0.0, 10.0)

        best = None
        for flip in (0.0, math.pi):
            h_g = WRIST_NEUTRAL_YAW + _wrap(info.broom_yaw + flip - WRIST_NEUTRAL_YAW)
            h_s = WRIST_NEUTRAL_YAW + _wrap(ang + flip - WRIST_NEUTRAL_YAW)
            cost = (jnp.maximum(jnp.abs(h_g - WRIST_NEUTRAL_YAW), jnp.abs(h_s - WRIST_NEUTRAL_YAW))
                    + unreachable(info.broom, h_g) + unreachable(jnp.append(start, z), h_s)
                    + unreachable(jnp.append(end, z), h_s))
            if best is None:
                best = (cost, h_g, h_s)
            else:
                take = cost < best[0]
                best = tuple(jnp.where(take, c, b) for c, b in zip((cost, h_g, h_s), best))
        _, h_g, h_s = best
        q_g, q_s = base.top_down_quat(h_g), base.top_down_quat(h_s)
        at = lambda p, dz=0.0: jnp.array([p[0], p[1], z + dz])  # noqa: E731
        kfs = [
            base.keypose(info.broom, q_g, 0.0, 0.0),  # grasp the handle from above, close
            base.keypose(at(info.broom, LIFT), q_g, 0.0, 1.0),  # lift
            base.keypose(at(start, LIFT), q_s, 0.0, 1.0),  # carry, turning it along the sweep
            base.keypose(at(start), q_s, 0.0, 1.0),  # lower the head behind the pile
        ]
        kfs += [base.keypose(at(start + (end - start) * (j + 1) / SWEEP_SEGMENTS), q_s, 0.0, 1.0)  # sweep
                for j in range(SWEEP_SEGMENTS)]
        kfs.append(base.keypose(at(end, LIFT), q_s, 0.0, 1.0))  # lift the broom clear
        n = jnp.int32(self.max_keyframes)
        return base.pad_keyframes(kfs, n, self.max_keyframes), n

    def success(self, world, d, ep):
        ids = np.array([world.body(f"dirt{i}") for i in range(N_DIRT)])
        p = d.xpos[ids]
        pan = ep.info.pans[ep.variation]
        inside = ((jnp.abs(p[:, 0] - pan[0]) < PAN_DEPTH / 2) & (jnp.abs(p[:, 1] - pan[1]) < PAN_HALF_W)
                  & (p[:, 2] < scene.TABLE_Z + PAN_WALL_H))
        return jnp.all(inside)
