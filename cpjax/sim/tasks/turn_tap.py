"""turn_tap: "turn {option} tap" (RLBench; 2 variations: left, right).

A tap stands on the table: a base plate with a spout and two handles, each a lever bar on a
hinge joint about the vertical axis (with damping), left (+y, the robot's left) and right
(-y). Variation v names the handle, in RLBench's order (rlbench/tasks/turn_tap.py: OPTIONS =
['left', 'right']). The expert grasps the named lever top-down at its hinge axis and turns the
hand about that axis, so the welded lever turns with it and nothing pulls on the hinge.

Placement: the tap's centre is uniform over REGION (metres, world x forward, y left), and each
lever starts at a random angle in [-START_ANGLE, START_ANGLE] (the tap base keeps its yaw: an
Episode only moves fixed bodies, it does not turn them).

Success (as RLBench's JointCondition(joint, 1.57): the hinge turned by more than 1.57 rad
from its start, either way): the named lever turned by more than SUCCESS_ANGLE = 1.57 rad. The
expert turns it by TURN = 1.8 rad in two keyframes of 0.9 rad; a sweep of 1.8 rad keeps the
wrist (joint 7, +-2.9 rad) inside its range for every start angle once the grasp yaw is
folded (the lever is symmetric under a half turn, so two grasp yaws hold it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

OPTIONS = ("left", "right")
HANDLE_Y = (0.09, -0.09)  # lever hinge axes in the tap frame (left, right)
PLATE_H = 0.03  # base plate height (m)
LEVER_Z = 0.10  # lever axis height above the table
LEVER_HALF, LEVER_R = 0.04, 0.009  # lever bar: half length, radius
TURN = 1.8  # how far the expert turns the lever (rad)
N_TURN = 2  # keyframes it takes
SUCCESS_ANGLE = 1.57  # RLBench's JointCondition threshold (rad)
START_ANGLE = 0.5  # levers start within +-this (rad)
HINGE_DAMPING = 0.2  # N m s/rad
REGION = ((0.05, 0.3), (-0.15, 0.15))  # tap centre (x, y)
# Top-down yaw at which the wrist (joint 7) sits mid-range, as measured with the executor's
# IK over the workspace: joint 7 ~ 0.785 - yaw.
WRIST_NEUTRAL_YAW = math.pi / 4


class Info(NamedTuple):
    tap: jax.Array  # (3,) tap centre on the table top
    lever: jax.Array  # (3,) the named lever's axis point at lever height
    start: jax.Array  # (2,) lever angles at reset (left, right)


def grasp_yaws(start_angle: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(first, last) top-down hand yaws of the turn for a lever at `start_angle` (rad).

    The fingers close across the bar when the hand's x lies along it: yaw = angle (mod pi).
    Of these, take the one whose sweep is centred nearest the wrist's neutral yaw.
    """
    mid = start_angle + TURN / 2
    mid = jnp.mod(mid - WRIST_NEUTRAL_YAW + math.pi / 2, math.pi) - math.pi / 2 + WRIST_NEUTRAL_YAW
    return mid - TURN / 2, mid + TURN / 2


class TurnTap(base.Task):
    name = "turn_tap"
    n_variations = len(OPTIONS)
    max_keyframes = 2 + N_TURN
    graspable = ("tap_left", "tap_right")
    template = "turn {option} tap"

    def objects_xml(self) -> str:
        metal = "0.72 0.72 0.75 1"
        out = [f'<body name="tap" pos="0.2 0 {scene.TABLE_Z}">',
               f'<geom name="tap_plate" type="box" pos="0 0 {PLATE_H / 2}" size="0.04 0.13 {PLATE_H / 2}" '
               f'rgba="0.3 0.3 0.33 1" {scene.NO_CONTACT}/>',
               f'<geom name="tap_riser" type="capsule" fromto="0 0 {PLATE_H} 0 0 0.16" size="0.014" '
               f'rgba="{metal}" {scene.NO_CONTACT}/>',
               f'<geom name="tap_spout" type="capsule" fromto="0 0 0.16 -0.09 0 0.14" size="0.012" '
               f'rgba="{metal}" {scene.NO_CONTACT}/>']
        for side, y in zip(OPTIONS, HANDLE_Y):
            # The spindle stops 1.7 cm below the lever axis: closed fingertips reach 6 mm
            # below the tool centre point and must not pass through it.
            out.append(f'<geom name="tap_{side}_spindle" type="capsule" fromto="0 {y} {PLATE_H} 0 {y} {LEVER_Z - 0.017}" '
                       f'size="0.01" rgba="{metal}" {scene.NO_CONTACT}/>')
            tip = "0.85 0.1 0.1 1" if side == "left" else "0.1 0.2 0.85 1"  # hot and cold
            # The lever's origin is its hinge axis: the grasp check and the weld look at a
            # graspable body's origin, which must lie between the fingers.
            out.append(
                f'<body name="tap_{side}" pos="0 {y} {LEVER_Z}">'
                f'<joint name="tap_{side}_hinge" type="hinge" axis="0 0 1" damping="{HINGE_DAMPING}" armature="0.002"/>'
                f'<geom name="tap_{side}_lever" type="capsule" fromto="{-LEVER_HALF} 0 0 {LEVER_HALF} 0 0" '
                f'size="{LEVER_R}" rgba="{metal}" mass="0.05" {scene.HAND_ONLY_CONTACT}/>'
                # A coloured knob on one end shows which way the lever points.
                f'<geom name="tap_{side}_knob" type="sphere" pos="{LEVER_HALF} 0 0" size="0.014" '
                f'rgba="{tip}" mass="0.01" {scene.NO_CONTACT}/></body>')
        out.append("</body>")
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(option=OPTIONS[self.check_variation(variation)])

    def _hinge_adr(self, world) -> jax.Array:
        return jnp.array([world.joint_qadr(f"tap_{s}_hinge") for s in OPTIONS])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_ang = jax.random.split(key)
        (x0, x1), (y0, y1) = REGION
        xy = jax.random.uniform(k_pos, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        tap = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        start = jax.random.uniform(k_ang, (len(OPTIONS),), minval=-START_ANGLE, maxval=START_ANGLE)
        qpos = jnp.asarray(world.home_qpos).at[self._hinge_adr(world)].set(start)
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("tap")].set(tap)
        lever = tap + jnp.array([0.0, 0.0, LEVER_Z]) + jnp.array([0.0, 1.0, 0.0]) * jnp.asarray(HANDLE_Y)[variation]
        info = Info(tap=tap, lever=lever, start=start)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Grasp the lever top-down at its axis (via the executor's pre-pose above it), turn
        the hand about the axis in N_TURN equal steps, release."""
        first, last = grasp_yaws(ep.info.start[ep.variation])
        p = ep.info.lever
        kfs = [base.keypose(p, base.top_down_quat(first), 0.0, 0.0)]
        for k in range(1, N_TURN + 1):
            kfs.append(base.keypose(p, base.top_down_quat(first + (last - first) * k / N_TURN), 0.0, 1.0))
        kfs.append(base.keypose(p, base.top_down_quat(last), 1.0, 1.0))
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def turned(self, world, d, ep) -> jax.Array:
        """(2,) how far each lever turned from its start (rad, signed), left then right."""
        return d.qpos[self._hinge_adr(world)] - ep.info.start

    def success(self, world, d, ep):
        return jnp.abs(self.turned(world, d, ep)[ep.variation]) > SUCCESS_ANGLE
