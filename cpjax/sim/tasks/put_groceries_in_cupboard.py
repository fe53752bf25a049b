"""put_groceries_in_cupboard: "put the {item} in the cupboard" (RLBench; 9 variations).

A cupboard stands on the table with its open front facing the robot (-x): a bottom shelf
(its floor), a middle shelf and a roof. The nine groceries of RLBench stand on the table in
front of it, all of them in every episode, as in RLBench; variation v names the one to put
away, in RLBench's order (rlbench/tasks/put_groceries_in_cupboard.py: GROCERY_NAMES =
['crackers', 'chocolate jello', 'strawberry jello', 'soup', 'tuna', 'spam', 'coffee',
'mustard', 'sugar']).

Groceries are boxes (packets, the mustard bottle) and cans (an octagonal prism for the cameras,
a square box for collisions, as MJX has no cylinder-box collisions and its ray caster no
cylinders). Contact classes: groceries meet the hand and the static class but not each other
(`contype="1" conaffinity="6"`: nine objects would otherwise add 36 pairs; they start apart
and only the carried one moves); the cupboard's floor is in the static class (`contype="4"
conaffinity="0"`); its walls, shelf and roof are visual. Each grocery's origin is its grasp
point, GRIP below its top.

The expert grasps the named grocery top-down at its top, lifts it over the others, lowers it
in front of the cupboard to just above the floor's height, slides it in onto the bottom shelf
(RLBench: "move the {item} to the bottom shelf"), lets go and backs out.

Placement: the cupboard's centre is uniform over REGION (its yaw stays fixed: an Episode only
moves fixed bodies, it does not turn them; RLBench turns the task by +-1 rad); the groceries
take the 9 cells of a 3 x 3 grid over ITEMS_REGION in a random order (cells 0.09 m apart in x
and 0.26 m in y; RLBench samples them at least 0.1 m apart), jittered, turned by up to
+-ITEM_YAW.

Success (as RLBench's DetectedCondition(item, ProximitySensor('success')) and NothingGrasped):
the named grocery's centre lies in the cupboard's bottom compartment and the gripper holds
nothing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import scene
from cpjax.sim.tasks import base

# (name, shape, half length along x, half width along y (the fingers close across it),
# height, rgba); cans have radius = half length = half width.
GROCERIES = (
    ("crackers", "box", 0.045, 0.025, 0.16, (0.85, 0.2, 0.15)),
    ("chocolate jello", "box", 0.04, 0.03, 0.045, (0.4, 0.22, 0.1)),
    ("strawberry jello", "box", 0.04, 0.03, 0.045, (0.95, 0.45, 0.55)),
    ("soup", "can", 0.033, 0.033, 0.1, (0.8, 0.12, 0.1)),
    ("tuna", "can", 0.035, 0.035, 0.035, (0.2, 0.35, 0.7)),
    ("spam", "box", 0.04, 0.028, 0.05, (0.15, 0.2, 0.55)),
    ("coffee", "can", 0.035, 0.035, 0.12, (0.25, 0.15, 0.1)),
    ("mustard", "box", 0.03, 0.02, 0.14, (0.95, 0.8, 0.1)),
    ("sugar", "box", 0.04, 0.025, 0.1, (0.95, 0.95, 0.92)),
)
NAMES = tuple(g[0] for g in GROCERIES)
BODIES = tuple(n.replace(" ", "_") for n in NAMES)
HEIGHTS = np.array([g[4] for g in GROCERIES], np.float32)
GRIP = 0.015  # grasp point below a grocery's top
ITEM_CONTACT = 'contype="1" conaffinity="6"'  # hand (2) and static (4), not each other
CUP_HX, CUP_HY, CUP_H = 0.12, 0.2, 0.55  # cupboard outer half depth, half width, height
WALL = 0.01
FLOOR_Z = 0.04  # bottom shelf top above the table
MID_Z = 0.40  # middle shelf's underside
REGION = ((0.48, 0.51), (-0.1, 0.1))  # cupboard centre (x, y)
# A 3 x 3 grid: rows 0.09 apart in x, columns 0.26 apart in y. The hand is 0.2 wide across
# its fingers (along y at the grasp yaw) and 0.05 along x, so a short grocery's neighbours
# stay clear of it; packets are at most 0.09 long, so neighbours along x barely touch at
# worst (and they do not collide with each other). The first
# row stays 0.34 m ahead of the robot's base: closer, the arm lags its fast swing down to the
# pre-grasp pose and knocks the grocery over (seen at x = 0).
ITEMS_REGION = ((0.04, 0.22), (-0.26, 0.26))
ITEMS_GRID = (3, 3)
ITEM_JITTER = 0.005
ITEM_YAW = math.radians(8.0)
CARRY_Z = 0.33  # grasp point height while carried over the others (crackers stand 0.16)
FRONT = 0.06  # the grocery is lowered with its centre this far in front of the cupboard
DEPTH = 0.06  # and slid in to this far behind the front
DROP = 0.01  # let go this far above the shelf


class Info(NamedTuple):
    cupboard: jax.Array  # (3,) cupboard centre on the table top
    grasp: jax.Array  # (9, 3) grasp points at reset
    yaw: jax.Array  # (9,)


def _grocery_xml(i: int) -> str:
    _name, shape, hx, hy, h, rgb = GROCERIES[i]
    body = BODIES[i]
    zc = -h / 2 + GRIP  # centre below the grasp point
    rgba = " ".join(f"{c:g}" for c in (*rgb, 1.0))
    out = [f'<body name="{body}" pos="0 {0.12 * i - 0.5} {scene.TABLE_Z + h - GRIP}"><freejoint/>']
    if shape == "box":
        out.append(f'<geom name="{body}_g" type="box" pos="0 0 {zc:.4f}" size="{hx} {hy} {h / 2}" mass="0.1" '
                   f'rgba="{rgba}" {ITEM_CONTACT} friction="1 0.01 0.001"/>')
        out.append(f'<geom name="{body}_label" type="box" pos="0 0 {zc:.4f}" size="{hx * 0.6:.4f} {hy + 0.001:.4f} '
                   f'{h * 0.2:.4f}" rgba="0.95 0.95 0.9 1" mass="0.001" {scene.NO_CONTACT}/>')
    else:
        # A regular octagon (two squares, one turned 45 degrees) of circumradius r shows the
        # can; a hidden square box of half side r collides.
        a = hx * math.cos(math.pi / 8)
        out.append(f'<geom name="{body}_g" type="box" pos="0 0 {zc:.4f}" size="{hx} {hy} {h / 2}" mass="0.1" '
                   f'group="3" {ITEM_CONTACT} friction="1 0.01 0.001"/>')
        for k, ang in enumerate((0.0, math.pi / 4)):
            out.append(f'<geom name="{body}_v{k}" type="box" pos="0 0 {zc:.4f}" size="{a:.4f} {a:.4f} {h / 2}" '
                       f'axisangle="0 0 1 {ang:.5f}" rgba="{rgba}" mass="0.001" {scene.NO_CONTACT}/>')
        out.append(f'<geom name="{body}_label" type="box" pos="0 0 {zc:.4f}" size="{a + 0.001:.4f} {a + 0.001:.4f} '
                   f'{h * 0.25:.4f}" rgba="0.95 0.95 0.9 1" mass="0.001" {scene.NO_CONTACT}/>')
    out.append("</body>")
    return "".join(out)


def cupboard_xml() -> str:
    """The cupboard's MJCF body (origin: centre of its footprint on the table top)."""
    wood, inner = "0.85 0.82 0.75 1", "0.75 0.72 0.66 1"
    hz = CUP_H / 2
    out = [f'<body name="cupboard" pos="0.45 0 {scene.TABLE_Z}">',
           (f'<geom name="cupboard_floor" type="box" pos="0 0 {FLOOR_Z / 2}" '
           f'size="{CUP_HX - WALL} {CUP_HY - WALL} {FLOOR_Z / 2}" rgba="{inner}" {scene.STATIC_CONTACT}/>'),
           (f'<geom name="cupboard_back" type="box" pos="{CUP_HX - WALL / 2} 0 {hz}" size="{WALL / 2} {CUP_HY} {hz}" '
           f'rgba="{wood}" {scene.NO_CONTACT}/>'),
           (f'<geom name="cupboard_roof" type="box" pos="0 0 {CUP_H - WALL / 2}" size="{CUP_HX} {CUP_HY} {WALL / 2}" '
           f'rgba="{wood}" {scene.NO_CONTACT}/>'),
           (f'<geom name="cupboard_shelf" type="box" pos="0 0 {MID_Z + WALL / 2}" '
           f'size="{CUP_HX - WALL} {CUP_HY - WALL} {WALL / 2}" rgba="{inner}" {scene.NO_CONTACT}/>')]
    for k, s in enumerate((-1, 1)):
        out.append(f'<geom name="cupboard_side{k}" type="box" pos="0 {s * (CUP_HY - WALL / 2)} {hz}" '
                   f'size="{CUP_HX} {WALL / 2} {hz}" rgba="{wood}" {scene.NO_CONTACT}/>')
    out.append("</body>")
    return "\n".join(out)


class PutGroceriesInCupboard(base.Task):
    name = "put_groceries_in_cupboard"
    n_variations = len(GROCERIES)
    max_keyframes = 5
    graspable = BODIES
    # 36 box-box pairs (groceries with the hand, fingers and the cupboard floor), at most 9 with
    # overlapping bounding spheres at once along 18 expert episodes (benchmarks/contact_pairs.py):
    # collide the 16 closest, 100 contact slots instead of 180.
    max_geom_pairs = 16
    template = "put the {item} in the cupboard"

    def objects_xml(self) -> str:
        return cupboard_xml() + "\n" + "\n".join(_grocery_xml(i) for i in range(len(GROCERIES)))

    def instruction(self, variation: int) -> str:
        return self.template.format(item=NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_cup, k_cells, k_yaw = jax.random.split(key, 3)
        (x0, x1), (y0, y1) = REGION
        xy = jax.random.uniform(k_cup, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        cupboard = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        n = len(GROCERIES)
        cells = base.slots(k_cells, n, grid=ITEMS_GRID, region=ITEMS_REGION, jitter=ITEM_JITTER)
        grasp = jnp.concatenate([cells, (scene.TABLE_Z + jnp.asarray(HEIGHTS) - GRIP)[:, None]], -1)
        yaw = jax.random.uniform(k_yaw, (n,), minval=-ITEM_YAW, maxval=ITEM_YAW)
        qpos = jnp.asarray(world.home_qpos)
        for i in range(n):
            qpos = base.free_qpos(world, qpos, BODIES[i], grasp[i], yaw[i])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("cupboard")].set(cupboard)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, Info(cupboard, grasp, yaw))

    def expert(self, world, d, ep):
        """Grasp the named grocery top-down, lift it over the others, lower it in front of the
        cupboard (via the executor's pre-pose above), slide it in, let go, back out."""
        info = ep.info
        v = ep.variation
        p = info.grasp[v]
        q_grasp, q_place = base.top_down_quat(base.grasp_yaw(info.yaw[v])), base.top_down_quat(0.0)
        z = scene.TABLE_Z + FLOOR_Z + jnp.asarray(HEIGHTS)[v] - GRIP + DROP
        front_x = info.cupboard[0] - CUP_HX
        before = jnp.array([front_x - FRONT, info.cupboard[1], z])
        inside = jnp.array([front_x + DEPTH, info.cupboard[1], z])
        kfs = [base.keypose(p, q_grasp, 0.0, 0.0),  # close: welded
               base.keypose(p.at[2].set(scene.TABLE_Z + CARRY_Z), q_grasp, 0.0, 1.0),
               base.keypose(before, q_place, 0.0, 0.0),
               base.keypose(inside, q_place, 1.0, 1.0),  # slide in, open: released
               base.keypose(before, q_place, 1.0, 1.0)]
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def in_cupboard(self, world, d, ep) -> jax.Array:
        """(9,) bool: each grocery's centre lies in the cupboard's bottom compartment."""
        ids = jnp.array([world.geom(f"{b}_g") for b in BODIES])
        local = d.geom_xpos[ids] - ep.info.cupboard  # the cupboard keeps its yaw
        return ((jnp.abs(local[:, 0]) < CUP_HX - WALL) & (jnp.abs(local[:, 1]) < CUP_HY - WALL)
                & (local[:, 2] > FLOOR_Z) & (local[:, 2] < MID_Z))

    def success(self, world, d, ep):
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return self.in_cupboard(world, d, ep)[ep.variation] & nothing_grasped
