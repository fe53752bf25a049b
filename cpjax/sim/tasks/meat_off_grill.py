"""meat_off_grill: "take the {meat} off the grill" (RLBench; 2 variations: chicken, steak).

A grill stands on the table with a chicken leg and a steak on its grate. Variation v names the
meat, in RLBench's order (rlbench/tasks/meat_off_grill.py: MEAT = ['chicken', 'steak']). The
expert grasps the named meat from above (the hand's x along the meat's long axis), lifts it,
puts it down on the table at the spot beside the grill, releases it and backs off.

Scene: the grill is a fixed body (visual box and grate bars) with one static collision box as
its grate (the table's contact class: it meets objects only); the meats are free bodies of the
object class, the chicken a capsule (with a visual bone), the steak a box, both 4 cm across
where the fingers close (the open fingers swing in by up to 1.6 cm each while the arm moves
fast, so wider meat would catch them on the way down). Placement: the grill's centre is
uniform over REGION (metres, world x forward, y left); the chicken lies on the +y half of the
grate, the steak on the -y half, each jittered by up to JITTER and turned by up to MAX_YAW about
the grill's x axis. The grill keeps its yaw (an Episode moves fixed bodies, it does not turn
them).

Success (as RLBench's DetectedCondition(meat, success) with NothingGrasped): the named meat's
centre lies over the spot beside the grill, |dx|, |dy| < SPOT_HALF from SPOT (grill frame), and
below SPOT_TOP above the table (down on the table, not held over it), and the gripper holds
nothing. RLBench's success sensor also stands on the table beside the grill (its scene file is
binary, so the offset here is ours: 0.22 m to the grill's -y side, the robot's right); like
RLBench's sensor, the spot is not drawn.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

MEAT = ("chicken", "steak")
GRILL_HX, GRILL_HY = 0.11, 0.1  # grate half sizes (m)
GRILL_Z = 0.1  # grate height above the table
CHICKEN_R, CHICKEN_HALF = 0.02, 0.035  # capsule radius and half length (of its straight part)
STEAK = (0.045, 0.02, 0.01)  # steak box half sizes
MEAT_Y = (0.055, -0.055)  # chicken and steak on the grate (grill frame y)
MEAT_HALF_Z = (CHICKEN_R, STEAK[2])  # centre above the grate
JITTER = 0.01
MAX_YAW = 0.4  # rad
SPOT = (0.0, -0.22)  # the spot beside the grill (grill frame x, y)
SPOT_HALF = 0.06
SPOT_TOP = 0.05  # a meat on the table has its centre this low (m above the table)
REGION = ((0.08, 0.3), (0.0, 0.18))  # grill centre (x, y): the spot lands in y [-0.22, -0.04]
LIFT = 0.1  # lift above the grate
DROP = 0.005  # released this far above where it rests
# Top-down yaw at which the wrist (joint 7) sits mid-range (see turn_tap): joint 7 ~ 0.785 - yaw.
WRIST_NEUTRAL_YAW = math.pi / 4


class Info(NamedTuple):
    grill: jax.Array  # (3,) grill centre on the table top
    meat: jax.Array  # (2, 3) chicken and steak centres at reset
    meat_yaw: jax.Array  # (2,)
    spot: jax.Array  # (3,) the spot beside the grill, on the table top


def hand_yaw(meat_yaw: jax.Array) -> jax.Array:
    """Top-down hand yaw with the hand's x along the meat's long axis (half-turn symmetric),
    folded to the one nearer the wrist's neutral yaw."""
    return jnp.mod(meat_yaw - WRIST_NEUTRAL_YAW + math.pi / 2, math.pi) - math.pi / 2 + WRIST_NEUTRAL_YAW


class MeatOffGrill(base.Task):
    name = "meat_off_grill"
    n_variations = len(MEAT)
    max_keyframes = 5
    graspable = MEAT
    template = "take the {meat} off the grill"

    def objects_xml(self) -> str:
        metal = "0.7 0.7 0.72 1"
        out = [f'<body name="grill" pos="0.2 0.1 {scene.TABLE_Z}">',
               (f'<geom name="grill_box" type="box" pos="0 0 {(GRILL_Z - 0.012) / 2}" '
                f'size="{GRILL_HX} {GRILL_HY} {(GRILL_Z - 0.012) / 2}" rgba="0.15 0.15 0.16 1" {scene.NO_CONTACT}/>'),
               (f'<geom name="grill_grate" type="box" pos="0 0 {GRILL_Z - 0.005}" size="{GRILL_HX} {GRILL_HY} 0.005" '
                f'group="3" {scene.STATIC_CONTACT}/>')]
        for i, y in enumerate((-0.08, -0.04, 0.0, 0.04, 0.08)):
            out.append(f'<geom name="grill_bar{i}" type="capsule" fromto="{-GRILL_HX} {y} {GRILL_Z - 0.006} '
                       f'{GRILL_HX} {y} {GRILL_Z - 0.006}" size="0.005" rgba="{metal}" {scene.NO_CONTACT}/>')
        out.append("</body>")
        out.append(
            f'<body name="chicken" pos="0.2 0.15 {scene.TABLE_Z + GRILL_Z + CHICKEN_R}"><freejoint/>'
            f'<geom name="chicken_g" type="capsule" fromto="{-CHICKEN_HALF} 0 0 {CHICKEN_HALF} 0 0" size="{CHICKEN_R}" '
            f'mass="0.1" rgba="0.8 0.5 0.2 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
            f'<geom name="chicken_bone" type="capsule" fromto="{CHICKEN_HALF} 0 0 {CHICKEN_HALF + 0.03} 0 0" '
            f'size="0.007" '
            f'mass="0.005" rgba="0.95 0.92 0.85 1" {scene.NO_CONTACT}/></body>')
        out.append(
            f'<body name="steak" pos="0.2 0.05 {scene.TABLE_Z + GRILL_Z + STEAK[2]}"><freejoint/>'
            f'<geom name="steak_g" type="box" size="{STEAK[0]} {STEAK[1]} {STEAK[2]}" mass="0.1" '
            f'rgba="0.55 0.12 0.1 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>')
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(meat=MEAT[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_jit, k_yaw = jax.random.split(key, 3)
        (x0, x1), (y0, y1) = REGION
        xy = jax.random.uniform(k_pos, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        grill = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        jit = jax.random.uniform(k_jit, (2, 2), minval=-JITTER, maxval=JITTER)
        meat_yaw = jax.random.uniform(k_yaw, (2,), minval=-MAX_YAW, maxval=MAX_YAW)
        meat = jnp.stack([grill + jnp.array([jit[i, 0], MEAT_Y[i] + jit[i, 1], GRILL_Z + MEAT_HALF_Z[i]])
                          for i in range(len(MEAT))])
        qpos = jnp.asarray(world.home_qpos)
        for i, name in enumerate(MEAT):
            qpos = base.free_qpos(world, qpos, name, meat[i], meat_yaw[i])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("grill")].set(grill)
        spot = grill + jnp.array([SPOT[0], SPOT[1], 0.0])
        info = Info(grill=grill, meat=meat, meat_yaw=meat_yaw, spot=spot)
        return qpos, base.Episode(variation, body_pos, jnp.asarray(world.mj_model.geom_rgba), info)

    def expert(self, world, d, ep):
        """Grasp the named meat from above, lift, put it down on the spot, release, back off."""
        info = ep.info
        v = ep.variation
        p = info.meat[v]
        q = base.top_down_quat(hand_yaw(info.meat_yaw[v]))
        half_z = jnp.asarray(MEAT_HALF_Z)[v]
        place = info.spot + jnp.array([0.0, 0.0, 1.0]) * (half_z + DROP)
        kfs = [base.keypose(p, q, 0.0, 0.0),  # grasp: approach from above, close
               base.keypose(p + jnp.array([0.0, 0.0, LIFT]), q, 0.0, 1.0),  # lift off the grate
               base.keypose(place, q, 0.0, 0.0),  # down on the spot, from above
               base.keypose(place, q, 1.0, 1.0),  # release
               base.keypose(place + jnp.array([0.0, 0.0, 0.08]), q, 1.0, 1.0)]  # back off
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        ids = jnp.array([world.body(n) for n in MEAT])
        meat = d.xpos[ids][ep.variation]
        over = jnp.all(jnp.abs(meat[:2] - ep.info.spot[:2]) < SPOT_HALF)
        down = meat[2] < ep.info.spot[2] + SPOT_TOP
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return over & down & nothing_grasped
