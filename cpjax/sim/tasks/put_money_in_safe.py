"""put_money_in_safe: "put the money away in the safe on the {option} shelf" (RLBench; 3 variations).

A safe stands on the table with its open front facing the robot (-x) and its door swung open
on its right-hand hinge (RLBench's task code has no door step, its waypoints only carry the
money in, so the door stands open). Inside are three shelves, bottom to top; a stack of bank
notes (the money, a thin box) lies on the table to the safe's left. Variation v names the
shelf, in RLBench's order (rlbench/tasks/put_money_in_safe.py: index_dic = {0: 'bottom',
1: 'middle', 2: 'top'}, NUM_SHELVES_IN_SAFE = 3).

Contact classes: the money is an object; the shelves (the safe's floor is the bottom one) are
in the static class (`contype="4" conaffinity="0"`: they meet objects only); walls, roof and
door are visual.

The expert holds the money flat throughout: it grasps it with the hand pitched GRASP_PITCH
below the horizontal, approach along the money's long axis (fingers across its short side),
lifts it, turns it about the vertical to face the safe, stops in front of the named shelf and
slides it in horizontally, lets go and backs out.

Placement: the safe's centre is uniform over REGION (its yaw stays fixed: an Episode only
moves fixed bodies, it does not turn them; RLBench turns the whole task by 0-90 degrees); the
money lies MONEY_DY to the safe's left at x in MONEY_X, its long axis at a yaw within
+-MONEY_YAW (where the pitched grasp is within the arm's reach; RLBench draws 0-90 degrees).

Success (as RLBench's DetectedCondition(money, success_detector<shelf>) and NothingGrasped):
the money's centre lies in the named shelf's compartment (inside the walls, between that shelf
and the one above) and the gripper holds nothing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.sim import scene
from cpjax.sim.tasks import base

OPTIONS = ("bottom", "middle", "top")
SAFE_HX, SAFE_HY = 0.12, 0.15  # outer half depth and half width (m)
WALL = 0.01  # wall, roof and shelf thickness
SHELF_TOP = (0.02, 0.155, 0.29)  # shelf top faces above the table, bottom to top
SAFE_H = 0.42  # outer height
DOOR_OPEN = math.radians(120.0)  # how far the door stands open
DOOR_T = 0.015
MONEY_HALF = (0.06, 0.025, 0.01)  # bank-note stack half sizes: long, short, thickness
REGION = ((0.40, 0.46), (-0.15, 0.0))  # safe centre (x, y)
MONEY_X = (0.18, 0.28)  # money centre x
MONEY_DY = (0.25, 0.28)  # money centre's distance to the left of the safe's centre line
MONEY_YAW = math.radians(40.0)
GRASP_PITCH = math.radians(50.0)  # the hand points this far below the horizontal
LIFT = 0.1
DEPTH = 0.07  # the money's centre ends this far inside the safe's front
FRONT = 0.07  # the insertion starts with the money's centre this far in front of it
DROP = 0.005  # the money is let go this far above the shelf


class Info(NamedTuple):
    safe: jax.Array  # (3,) safe centre on the table top
    money: jax.Array  # (3,) money centre at reset
    money_yaw: jax.Array  # () its long axis' yaw


def pitched_quat(yaw: jax.Array) -> jax.Array:
    """Hand quaternion (4,): approach (hand z) pitched GRASP_PITCH below the horizontal,
    heading `yaw` (rad about the world z), fingers closing horizontally across the heading.

    Ry(pi/2 + p) takes the hand z (0, 0, 1) to (cos p, 0, -sin p) and keeps the hand y on the
    world y; Rz(yaw) then turns the heading.
    """
    pitch = geo.axis_angle_to_quat(jnp.array([0.0, 1.0, 0.0]), math.pi / 2 + GRASP_PITCH)
    return geo.quat_mul(geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), yaw), pitch)


def safe_xml() -> str:
    """The safe's MJCF body (origin: centre of its footprint on the table top)."""
    steel, inner = "0.32 0.34 0.37 1", "0.45 0.47 0.5 1"
    hz = SAFE_H / 2
    out = [f'<body name="safe" pos="0.43 -0.08 {scene.TABLE_Z}">',
           (f'<geom name="safe_back" type="box" pos="{SAFE_HX - WALL / 2} 0 {hz}" size="{WALL / 2} {SAFE_HY} {hz}" '
           f'rgba="{steel}" {scene.NO_CONTACT}/>'),
           (f'<geom name="safe_roof" type="box" pos="0 0 {SAFE_H - WALL / 2}" size="{SAFE_HX} {SAFE_HY} {WALL / 2}" '
           f'rgba="{steel}" {scene.NO_CONTACT}/>')]
    for k, s in enumerate((-1, 1)):
        out.append(f'<geom name="safe_side{k}" type="box" pos="0 {s * (SAFE_HY - WALL / 2)} {hz}" '
                   f'size="{SAFE_HX} {WALL / 2} {hz}" rgba="{steel}" {scene.NO_CONTACT}/>')
    for i, top in enumerate(SHELF_TOP):
        # The bottom shelf is the safe's floor, a plinth from the table up.
        half = top / 2 if i == 0 else WALL / 2
        out.append(f'<geom name="safe_shelf{i}" type="box" pos="0 0 {top - half}" '
                   f'size="{SAFE_HX - WALL} {SAFE_HY - WALL} {half}" rgba="{inner}" {scene.STATIC_CONTACT}/>')
    # The door hangs on the front right edge, swung open by DOOR_OPEN (closed it would run
    # along +y; the hinge turns that to (-sin a, cos a)), a dial on its outer face.
    hinge = (-SAFE_HX, -SAFE_HY)
    d = (-math.sin(DOOR_OPEN), math.cos(DOOR_OPEN))
    c = (hinge[0] + SAFE_HY * d[0], hinge[1] + SAFE_HY * d[1])
    out.append(f'<geom name="safe_door" type="box" pos="{c[0]:.4f} {c[1]:.4f} {hz}" size="{DOOR_T / 2} {SAFE_HY} {hz}" '
               f'axisangle="0 0 1 {DOOR_OPEN:.4f}" rgba="{steel}" {scene.NO_CONTACT}/>')
    n = (math.cos(DOOR_OPEN), math.sin(DOOR_OPEN))  # the door's outer face normal (closed: -x)
    dial = (c[0] - n[0] * DOOR_T, c[1] - n[1] * DOOR_T)  # proud of the outer face
    out.append(f'<geom name="safe_dial" type="sphere" pos="{dial[0]:.4f} {dial[1]:.4f} {hz}" size="0.012" '
               f'rgba="0.75 0.75 0.78 1" {scene.NO_CONTACT}/>')
    out.append("</body>")
    return "\n".join(out)


class PutMoneyInSafe(base.Task):
    name = "put_money_in_safe"
    n_variations = len(OPTIONS)
    max_keyframes = 5
    graspable = ("money",)
    template = "put the money away in the safe on the {option} shelf"

    def objects_xml(self) -> str:
        hx, hy, hz = MONEY_HALF
        money = (f'<body name="money" pos="0.2 0.2 {scene.TABLE_Z + hz}"><freejoint/>'
                 f'<geom name="money_g" type="box" size="{hx} {hy} {hz}" mass="0.05" rgba="0.45 0.65 0.42 1" '
                 f'{scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
                 f'<geom name="money_band" type="box" size="{0.012} {hy + 0.001} {hz + 0.001}" rgba="0.9 0.88 0.8 1" '
                 f'mass="0.001" {scene.NO_CONTACT}/></body>')
        return safe_xml() + "\n" + money

    def instruction(self, variation: int) -> str:
        return self.template.format(option=OPTIONS[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_safe, k_x, k_dy, k_yaw = jax.random.split(key, 4)
        (x0, x1), (y0, y1) = REGION
        xy = jax.random.uniform(k_safe, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        safe = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        money = jnp.array([jax.random.uniform(k_x, (), minval=MONEY_X[0], maxval=MONEY_X[1]),
                           xy[1] + jax.random.uniform(k_dy, (), minval=MONEY_DY[0], maxval=MONEY_DY[1]),
                           scene.TABLE_Z + MONEY_HALF[2]])
        yaw = jax.random.uniform(k_yaw, (), minval=-MONEY_YAW, maxval=MONEY_YAW)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "money", money, yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("safe")].set(safe)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, Info(safe, money, yaw))

    def expert(self, world, d, ep):
        """Pitched grasp along the money's long axis, lift, stop in front of the shelf
        (the executor's pre-pose lies back and up, outside the safe), slide in, let go, back out."""
        info = ep.info
        z = scene.TABLE_Z + jnp.asarray(SHELF_TOP)[ep.variation] + MONEY_HALF[2] + DROP
        front_x = info.safe[0] - SAFE_HX
        inside = jnp.array([front_x + DEPTH, info.safe[1], z])
        before = jnp.array([front_x - FRONT, info.safe[1], z])
        q_grasp, q_safe = pitched_quat(info.money_yaw), pitched_quat(0.0)
        kfs = [base.keypose(info.money, q_grasp, 0.0, 0.0),  # close: welded
               base.keypose(info.money + jnp.array([0.0, 0.0, LIFT]), q_grasp, 0.0, 1.0),
               base.keypose(before, q_safe, 0.0, 0.0),
               base.keypose(inside, q_safe, 1.0, 1.0),  # slide in, open: released
               base.keypose(before, q_safe, 1.0, 1.0)]
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def money_in_shelves(self, world, d, ep) -> jax.Array:
        """(3,) bool: the money's centre lies in each shelf's compartment, bottom to top."""
        local = d.xpos[world.body("money")] - ep.info.safe  # the safe keeps its yaw
        tops = jnp.asarray(SHELF_TOP)
        ceilings = jnp.append(tops[1:] - WALL, SAFE_H - WALL)
        inside = (jnp.abs(local[0]) < SAFE_HX - WALL) & (jnp.abs(local[1]) < SAFE_HY - WALL)
        return inside & (local[2] > tops) & (local[2] < ceilings)

    def success(self, world, d, ep):
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return self.money_in_shelves(world, d, ep)[ep.variation] & nothing_grasped
