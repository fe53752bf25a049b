"""close_jar: "close the {colour} jar" (RLBench; 20 variations, one a colour).

Two jars stand on the table, one of the variation's colour (PALETTE[v]) and one of another
colour drawn at random; a grey lid lies on the table. As in RLBench (rlbench/tasks/close_jar.py:
the target is jars[index % 2], the distractor takes a colour other than colors[index]), which
of the two jars is the target alternates with the variation. The expert grasps the lid from
above, lifts it, lowers it onto the target jar, gives it a screwing turn of TURN rad clockwise
(seen from above) with the wrist, releases it and backs off.

Scene: each jar is a fixed body (visual cylinders) with one static collision box at its mouth
(the table's contact class: it meets objects only), which the lid rests on; the lid is a free
body with a box collision geom (object class, group 3) under a visual cylinder and a grip
bar on top, which the fingers close on. Jars and lid
take three distinct grid cells of the shared workspace (base.slots, >= 0.12 m apart); the lid
gets a random yaw, the jars keep theirs (an Episode moves fixed bodies, it does not turn them).

Success (as RLBench's DetectedCondition(lid, success) with the sensor 5 cm above the target
jar's origin, plus NothingGrasped): the lid's centre lies within SUCCESS_XY of the target jar's
axis and within SUCCESS_Z of its resting height on the jar's mouth, and the gripper holds
nothing. Simplified: the lid has no thread; the turn is a wrist rotation keyframe with the lid
welded to the hand, and a lid put down without the turn also counts, as a lid that is merely
placed on the jar does in RLBench's proximity check.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_JARS = 2
JAR_R, JAR_H = 0.035, 0.08  # jar radius and height (m)
NECK_R, NECK_H = 0.03, 0.012  # the threaded neck on top of the jar
MOUTH_HALF = 0.026  # the mouth's collision box half width (fits inside the neck)
LID_R, LID_HALF = 0.036, 0.008  # lid radius and half height
LID_BOX = 0.03  # lid collision box half width
# The grip bar on the lid's top, what the fingers close on: half length, half width, half
# height. Narrow (1.6 cm), because the open fingers swing in by up to 1.6 cm each while the
# arm moves fast, and a 6 cm lid rim caught them on the way down (seen: lid pushed 1.6 cm).
BAR = (0.02, 0.008, 0.008)
GRIP_Z = LID_HALF + BAR[2]  # the tool centre point sits at the bar's centre, this far above the lid's
JAR_TOP = JAR_H + NECK_H  # mouth height above the table
LIFT = 0.12  # how high the lid is carried above the table
DROP = 0.004  # the lid is released this far above its resting height
TURN = 1.2  # screwing turn (rad), clockwise seen from above: the hand's yaw decreases
SUCCESS_XY, SUCCESS_Z = 0.02, 0.015
# Top-down yaw at which the wrist (joint 7) sits mid-range (see turn_tap): joint 7 ~ 0.785 - yaw.
WRIST_NEUTRAL_YAW = math.pi / 4


class Info(NamedTuple):
    jars: jax.Array  # (2, 3) jar centres on the table top
    target: jax.Array  # int32, which jar is the instructed one (variation % 2)
    lid: jax.Array  # (3,) lid centre at reset
    lid_yaw: jax.Array  # ()


def screw_yaws(lid_yaw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(first, last) top-down hand yaws: a grasp across the lid's grip bar (the hand's x along
    the bar) whose clockwise sweep of TURN is centred as near the wrist's neutral yaw as the
    bar's half-turn symmetry allows."""
    mid = lid_yaw - TURN / 2
    mid = jnp.mod(mid - WRIST_NEUTRAL_YAW + math.pi / 2, math.pi) - math.pi / 2 + WRIST_NEUTRAL_YAW
    return mid + TURN / 2, mid - TURN / 2


class CloseJar(base.Task):
    name = "close_jar"
    n_variations = len(base.PALETTE)
    max_keyframes = 6
    graspable = ("lid",)
    template = "close the {colour} jar"

    def objects_xml(self) -> str:
        out = []
        for i in range(N_JARS):
            out.append(
                f'<body name="jar{i}" pos="0 {0.15 * i} {scene.TABLE_Z}">'
                f'<geom name="jar{i}_g" type="cylinder" pos="0 0 {JAR_H / 2}" size="{JAR_R} {JAR_H / 2}" '
                f'rgba="1 0 0 1" {scene.NO_CONTACT}/>'
                f'<geom name="jar{i}_neck" type="cylinder" pos="0 0 {JAR_H + NECK_H / 2}" size="{NECK_R} {NECK_H / 2}" '
                f'rgba="0.85 0.85 0.88 1" {scene.NO_CONTACT}/>'
                f'<geom name="jar{i}_mouth" type="box" pos="0 0 {JAR_TOP - 0.005}" '
                f'size="{MOUTH_HALF} {MOUTH_HALF} 0.005" group="3" {scene.STATIC_CONTACT}/></body>')
        out.append(
            f'<body name="lid" pos="0 -0.15 {scene.TABLE_Z + LID_HALF}"><freejoint/>'
            f'<geom name="lid_box" type="box" size="{LID_BOX} {LID_BOX} {LID_HALF}" mass="0.05" group="3" '
            f'{scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
            f'<geom name="lid_g" type="cylinder" size="{LID_R} {LID_HALF}" rgba="0.55 0.55 0.58 1" '
            f'mass="0.01" {scene.NO_CONTACT}/>'
            f'<geom name="lid_bar" type="box" pos="0 0 {GRIP_Z}" size="{BAR[0]} {BAR[1]} {BAR[2]}" '
            f'rgba="0.35 0.35 0.38 1" mass="0.01" {scene.OBJECT_CONTACT}/></body>')
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=base.COLOUR_NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_yaw, k_col = jax.random.split(key, 3)
        xy = base.slots(k_pos, N_JARS + 1)
        jars = jnp.concatenate([xy[:N_JARS], jnp.full((N_JARS, 1), scene.TABLE_Z)], -1)
        lid = jnp.array([xy[N_JARS, 0], xy[N_JARS, 1], scene.TABLE_Z + LID_HALF])
        lid_yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "lid", lid, lid_yaw)
        target = variation % N_JARS
        other = (variation + 1 + jax.random.randint(k_col, (), 0, len(base.PALETTE) - 1)) % len(base.PALETTE)
        cols = jnp.asarray(base.COLOUR_RGBA)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        body_pos = jnp.asarray(world.mj_model.body_pos)
        for i in range(N_JARS):
            rgba = rgba.at[world.geom(f"jar{i}_g")].set(jnp.where(target == i, cols[variation], cols[other]))
            body_pos = body_pos.at[world.body(f"jar{i}")].set(jars[i])
        info = Info(jars=jars, target=target, lid=lid, lid_yaw=lid_yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Grasp the lid from above, lift, lower it onto the target jar, turn, release, back off."""
        info = ep.info
        first, last = screw_yaws(info.lid_yaw)
        q0, q1 = base.top_down_quat(first), base.top_down_quat(last)
        jar = info.jars[info.target]
        grip = info.lid + jnp.array([0.0, 0.0, GRIP_Z])
        on_jar = jar + jnp.array([0.0, 0.0, JAR_TOP + LID_HALF + GRIP_Z + DROP])
        up = jnp.array([0.0, 0.0, LIFT])
        kfs = [base.keypose(grip, q0, 0.0, 0.0),  # grasp the bar: approach from above, close
               base.keypose(grip + up, q0, 0.0, 1.0),  # lift
               base.keypose(on_jar, q0, 0.0, 0.0),  # onto the jar, from above
               base.keypose(on_jar, q1, 0.0, 1.0),  # the screwing turn
               base.keypose(on_jar, q1, 1.0, 1.0),  # release
               base.keypose(on_jar + jnp.array([0.0, 0.0, 0.08]), q1, 1.0, 1.0)]  # back off
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        lid = d.xpos[world.body("lid")]
        jar = ep.info.jars[ep.info.target]
        rest_z = jar[2] + JAR_TOP + LID_HALF
        on = (jnp.linalg.norm(lid[:2] - jar[:2]) < SUCCESS_XY) & (jnp.abs(lid[2] - rest_z) < SUCCESS_Z)
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return on & nothing_grasped
