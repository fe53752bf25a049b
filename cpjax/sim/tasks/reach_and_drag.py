"""reach_and_drag: "use the stick to drag the cube onto the {colour} target" (RLBench; 20 variations).

A stick lies on the table beside a cube and four flat square targets. Variation v colours
the instructed target PALETTE[v] and the three distractor targets PALETTE[(v + 5) % 20],
PALETTE[(v + 6) % 20], PALETTE[(v + 7) % 20] (rlbench/tasks/reach_and_drag.py with its three
distractors, as in the PerAct release of RLBench). Sizes follow RLBench's: a cube of 8 cm and
a stick 32 cm long (a capsule), here 1.6 cm thick rather than 1.3 cm, which keeps the soft
contact from letting it tunnel through the cube.

The stick (graspable; its body origin, the grasp point, lies GRIP_FROM_END from one end) and
the cube are free bodies in the object contact class, so the stick, welded to the hand once
grasped, pushes the cube through contact. The cube is heavy and its free joint damped, so it
stops with the stick (see the constants below). The targets are visual only.

The expert grasps the stick top-down, lifts it, and drags the cube face-on in two legs along
the cube's own axes (an L, as slide_block's pushes): per leg it carries the stick over the
leg's start, turned crosswise to the push, lowers it just behind the cube and drags; at the
end it lifts the stick clear. The order of the legs, the side of the cube the hand stays on,
where along the stick the cube is met and which of the two grasp yaws holds the stick are
chosen per episode among candidates, by the executor's own IK at the drag poses, a reach box
and the wrist's range.

Placement: the cube and the four targets take five distinct cells of a 2 x 4 grid over
REGION (base.slots); the cube has a random yaw; the stick lies across the near part of the
table, its grasp point uniform over STICK_REGION, its direction within STICK_TILT of the
world y (either way), so that it never reaches the cube's cells.

Success (RLBench: DetectedCondition(cube, success0), the proximity sensor over the target):
the cube's centre lies over the instructed target (within SUCCESS_HALF of its centre along
x and y, targets being axis-aligned squares).

COLOSSEUM's size factors scale the stick about its grasp point and the cube about its centre
(`cpjax.sim.perturb`); `resize` sets them back on the table and the expert reads both scales
(the drag height, how far behind the cube it comes down, where along the stick it meets it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import control, ik, robot, scene
from cpjax.sim.tasks import base

N_TARGETS = 4
DISTRACTOR_SHIFTS = (5, 6, 7)  # RLBench's distractor colours: palette index v + shift (mod 20)
HALF = 0.04  # cube half size (RLBench's 8 cm cube)
STICK_R, STICK_LEN = 0.008, 0.32  # stick radius and length
GRIP_FROM_END = 0.04  # grasp point from the stick's near end
TARGET_HALF = 0.05
SUCCESS_HALF = 0.05
# Pushing through soft contacts. A contact's solref time constant (tau = 10 ms, the least the
# 5 ms step allows) makes it a spring: pushing a body with force F takes a penetration of
# about (F / m) tau^2, which must stay well under the stick's radius, or the stick tunnels
# through the cube (seen with a light, damped cube). And the cube must stop with the stick:
# with the scene's few solver iterations friction alone let it coast on by up to 7 cm and
# then be struck by the next push. So the cube is heavy and its free joint strongly damped
# (F / m = a + mu g + (c / m) v stays under about 50 m/s^2, 5 mm of penetration; and it
# decelerates faster than the stick, so it never leaves it), and each leg of the drag is
# split into DRAG_SEGMENTS keyframes (the executor's peak speed over L in T = 0.3 s is
# 1.9 L / T).
CUBE_MASS = 1.0  # kg
CUBE_DAMPING = 30.0  # N s/m, N m s/rad
DRAG_SEGMENTS = 2
# The stick's inertia is large for its size: the grasp weld's stiffness scales with the held
# body's mass and inertia (MuJoCo's solref sets an acceleration, not a force), and a 50 g
# stick turned by 45 degrees in the hand under the cube's push (0.3 kg: still 20 degrees).
# With these the weld holds it within a fraction of a degree and a few millimetres.
STICK_MASS = 0.3  # kg
STICK_INERTIA = 0.03  # kg m^2 about each axis through the grasp point
REGION = ((0.2, 0.34), (-0.22, 0.22))  # cube and target cells (x, y)
STICK_REGION = ((0.02, 0.07), (-0.2, 0.2))  # stick grasp point (x, y)
REACH = ((0.1, 0.42), (-0.3, 0.3))  # where the top-down hand works at table height (x, y; nearer the
# base the arm sweeps sideways as it moves up and down there)
CONTACT_S = (0.1, 0.15, 0.2)  # candidate cube contact points along the stick, from the grasp
STICK_Z = STICK_R + 0.004  # the held stick's axis above the table while dragging
LIFT = 0.2  # carry height of the stick; moves dip below their line as they stop (see stack_cups)
STICK_TILT = math.radians(8.0)  # the stick lies within this of the world y, clear of the cube
BEHIND = HALF + STICK_R + 0.03  # the stick comes down this far behind the cube's centre (3 cm clear)
WRIST_NEUTRAL_YAW = math.pi / 4  # see turn_tap


class Info(NamedTuple):
    cube: jax.Array  # (3,) cube centre at reset
    cube_yaw: jax.Array  # ()
    targets: jax.Array  # (4, 3) target centres; row 0 is the instructed one
    stick: jax.Array  # (3,) stick grasp point at reset
    stick_yaw: jax.Array  # () direction from the grasp point to the far end (rad)


def _wrap(a):
    return jnp.mod(a + math.pi, 2 * math.pi) - math.pi


def _out_of(p: jax.Array, box) -> jax.Array:
    """How far (m) the point p (2,) lies outside the axis-aligned box ((x0, x1), (y0, y1))."""
    (x0, x1), (y0, y1) = box
    return jnp.maximum(x0 - p[0], 0) + jnp.maximum(p[0] - x1, 0) + jnp.maximum(y0 - p[1], 0) + jnp.maximum(p[1] - y1, 0)


class ReachAndDrag(base.Task):
    name = "reach_and_drag"
    n_variations = len(base.PALETTE)
    max_keyframes = 6 + 2 * (1 + DRAG_SEGMENTS)
    graspable = ("stick",)
    template = "use the stick to drag the cube onto the {colour} target"

    def objects_xml(self) -> str:
        far = STICK_LEN - GRIP_FROM_END - STICK_R  # capsule segment ends, from the grasp point
        near = -(GRIP_FROM_END - STICK_R)
        stick = (f'<body name="stick" pos="0 0 {scene.TABLE_Z + STICK_R}"><freejoint/>'
                 f'<inertial pos="0 0 0" mass="{STICK_MASS}" diaginertia="{STICK_INERTIA} {STICK_INERTIA} {STICK_INERTIA}"/>'
                 f'<geom name="stick_g" type="capsule" fromto="{near} 0 0 {far} 0 0" size="{STICK_R}" '
                 f'rgba="0.55 0.4 0.25 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>')
        cube = (f'<body name="cube" pos="0.3 0 {scene.TABLE_Z + HALF}"><joint type="free" damping="{CUBE_DAMPING}"/>'
                f'<geom name="cube_g" type="box" size="{HALF} {HALF} {HALF}" mass="{CUBE_MASS}" rgba="0.85 0.85 0.9 1" '
                f'{scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>')
        targets = "\n".join(
            f'<body name="target{i}" pos="0 {0.12 * i} {scene.TABLE_Z}"><geom name="target{i}_g" type="box" '
            f'size="{TARGET_HALF} {TARGET_HALF} 0.001" rgba="1 0 0 1" {scene.NO_CONTACT}/></body>'
            for i in range(N_TARGETS))
        return "\n".join([stick, cube, targets])

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=base.COLOUR_NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_yaw, k_stick, k_dir, _ = jax.random.split(key, 5)
        xy = base.slots(k_pos, 1 + N_TARGETS, grid=(2, 4), region=REGION)
        cube = jnp.array([xy[0, 0], xy[0, 1], scene.TABLE_Z + HALF])
        targets = jnp.concatenate([xy[1:], jnp.full((N_TARGETS, 1), scene.TABLE_Z)], -1)
        cube_yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        (x0, x1), (y0, y1) = STICK_REGION
        sxy = jax.random.uniform(k_stick, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        # The stick points across the table, towards the side with more room.
        toward = jnp.where(sxy[1] > 0, -math.pi / 2, math.pi / 2)
        stick_yaw = toward + jax.random.uniform(k_dir, (), minval=-STICK_TILT, maxval=STICK_TILT)
        stick = jnp.array([sxy[0], sxy[1], scene.TABLE_Z + STICK_R])
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "cube", cube, cube_yaw)
        qpos = base.free_qpos(world, qpos, "stick", stick, stick_yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        cols = jnp.asarray(base.COLOUR_RGBA)
        colour = jnp.array([0, *DISTRACTOR_SHIFTS]) + variation
        for i in range(N_TARGETS):
            body_pos = body_pos.at[world.body(f"target{i}")].set(targets[i])
            rgba = rgba.at[world.geom(f"target{i}_g")].set(cols[colour[i] % len(base.PALETTE)])
        info = Info(cube=cube, cube_yaw=cube_yaw, targets=targets, stick=stick, stick_yaw=stick_yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Grasp the stick, then drag the cube face-on in two legs (an L along the cube's own
        axes, as slide_block's pushes: a stick swept crosswise into a cube's edge lets the
        cube slip along it), each leg: carry the stick over its start, lower it behind the
        cube, drag; lift it clear at the end.

        Candidates (scored for the hand's reach at table height and the wrist's range): the
        order of the two legs, the side of the cube the hand stays on in each leg, where
        along the stick the cube is met in each leg, and which grasp yaw holds the stick.
        """
        info = ep.info
        s_stick, s_cube = base.scale_of(world, ep, "stick_g"), base.scale_of(world, ep, "cube_g")
        behind = base.grown(BEHIND, (s_cube, HALF), (s_stick, STICK_R))
        meet = base.grown(HALF + STICK_R, (s_cube, HALF), (s_stick, STICK_R))  # cube centre to stick axis at contact
        c0 = info.cube[:2]
        yaw = info.cube_yaw
        e = jnp.array([[jnp.cos(yaw), jnp.sin(yaw)], [-jnp.sin(yaw), jnp.cos(yaw)]])  # [2, 2] face normals
        proj = e @ (info.targets[0, :2] - c0)  # offsets along them
        sgrid = jnp.asarray(CONTACT_S) * s_stick

        def leg(c, axis_i):
            """Every candidate of a leg pushing c along normal axis_i: [2 sides, 3 s] of
            (start (2,), end (2,), stick direction angle, reach penalty)."""
            length = proj[axis_i]
            u = e[axis_i] * jnp.where(length < 0, -1.0, 1.0)  # push direction
            perp = jnp.array([-u[1], u[0]])
            axes = jnp.stack([perp, -perp])  # [2, 2]
            cs = c - behind * u
            ce = c + e[axis_i] * length - meet * u
            start = cs[None, None] - sgrid[None, :, None] * axes[:, None]  # [2, 3, 2]
            end = ce[None, None] - sgrid[None, :, None] * axes[:, None]
            ang = jnp.broadcast_to(jnp.arctan2(axes[:, 1], axes[:, 0])[:, None], (2, 3))
            out_of_reach = jax.vmap(jax.vmap(lambda p: _out_of(p, REACH)))
            reach = out_of_reach(start) + out_of_reach(end)
            return start.reshape(6, 2), end.reshape(6, 2), ang.reshape(6), reach.reshape(6)

        def neutral(h):
            return WRIST_NEUTRAL_YAW + _wrap(h - WRIST_NEUTRAL_YAW)

        plans = []
        for first in (0, 1):
            s1, e1, a1, r1 = leg(c0, first)
            s2, e2, a2, r2 = leg(c0 + e[first] * proj[first], 1 - first)
            for flip in (0.0, math.pi):
                h_g = neutral(info.stick_yaw + flip)
                h1 = neutral(a1 + flip)[:, None] * jnp.ones((1, 6))  # [6 leg 1, 6 leg 2]
                h2 = neutral(a2 + flip)[None, :] * jnp.ones((6, 1))
                wrist = jnp.maximum(jnp.maximum(jnp.abs(h_g - WRIST_NEUTRAL_YAW), jnp.abs(h1 - WRIST_NEUTRAL_YAW)),
                                    jnp.abs(h2 - WRIST_NEUTRAL_YAW))
                cost = (10.0 * (r1[:, None] + r2[None, :]) + jnp.where(wrist > 2.6, 10.0, 0.0)
                        + 0.1 * (jnp.abs(_wrap(h1 - h_g)) + jnp.abs(_wrap(h2 - h1))))
                plans.append((cost.reshape(-1), jnp.broadcast_to(h_g, (36,)), h1.reshape(-1), h2.reshape(-1),
                               jnp.repeat(s1, 6, 0), jnp.repeat(e1, 6, 0), jnp.tile(s2, (6, 1)), jnp.tile(e2, (6, 1))))
        plans = [jnp.concatenate(x) for x in zip(*plans)]
        # The reach box is a rough guide; check the drag's four poses with the executor's IK.
        rb = robot.robot_of(world.mjx_model)
        home = jnp.asarray(robot.Q_HOME)
        z = base.grown(scene.TABLE_Z + STICK_Z, (s_stick, STICK_R))

        def unreachable(p, h):
            good = ik.ik_best(rb, jnp.append(p, z), base.top_down_quat(h), home, control.ControlConfig())[3]
            return jnp.where(good, 0.0, 10.0)

        bad = jax.vmap(lambda a, b, c, d_, h1_, h2_: unreachable(a, h1_) + unreachable(b, h1_) + unreachable(c, h2_)
                       + unreachable(d_, h2_))(plans[4], plans[5], plans[6], plans[7], plans[2], plans[3])
        i = jnp.argmin(plans[0] + bad)
        _, h_g, h1, h2, s1, e1, s2, e2 = (x[i] for x in plans)
        at = lambda p, dz=0.0: jnp.array([p[0], p[1], z + dz])  # noqa: E731
        q_g, q1, q2 = base.top_down_quat(h_g), base.top_down_quat(h1), base.top_down_quat(h2)
        kfs = [
            base.keypose(info.stick, q_g, 0.0, 0.0),  # grasp from above, close
            base.keypose(at(info.stick, LIFT), q_g, 0.0, 1.0),  # lift
            base.keypose(at(s1, LIFT), q1, 0.0, 1.0),  # carry, turning the stick crosswise
            base.keypose(at(s1), q1, 0.0, 1.0),  # lower behind the cube
        ]
        kfs += [base.keypose(at(s1 + (e1 - s1) * (j + 1) / DRAG_SEGMENTS), q1, 0.0, 1.0)  # first leg
                for j in range(DRAG_SEGMENTS)]
        kfs += [
            base.keypose(at(e1, LIFT), q1, 0.0, 1.0),
            base.keypose(at(s2, LIFT), q2, 0.0, 1.0),
            base.keypose(at(s2), q2, 0.0, 1.0),
        ]
        kfs += [base.keypose(at(s2 + (e2 - s2) * (j + 1) / DRAG_SEGMENTS), q2, 0.0, 1.0)  # second leg
                for j in range(DRAG_SEGMENTS)]
        kfs.append(base.keypose(at(e2, LIFT), q2, 0.0, 1.0))  # lift the stick clear
        n = jnp.int32(self.max_keyframes)
        return base.pad_keyframes(kfs, n, self.max_keyframes), n

    def resize(self, world, qpos, ep):
        """The stick and the cube back on the table at their scales (`base.Task.resize`)."""
        info = ep.info
        stick = info.stick.at[2].set(base.grown(scene.TABLE_Z + STICK_R, (base.scale_of(world, ep, "stick_g"), STICK_R)))
        cube = info.cube.at[2].set(base.grown(scene.TABLE_Z + HALF, (base.scale_of(world, ep, "cube_g"), HALF)))
        qpos = base.free_z(world, base.free_z(world, qpos, "stick", stick[2]), "cube", cube[2])
        return qpos, ep._replace(info=info._replace(stick=stick, cube=cube))

    def success(self, world, d, ep):
        cube = d.xpos[world.body("cube")]
        return jnp.all(jnp.abs(cube[:2] - ep.info.targets[0, :2]) < SUCCESS_HALF)
