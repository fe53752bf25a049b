"""stack_cups: "stack the other cups on top of the {colour} cup" (RLBench; 20 variations).

Three cups stand upright on the table. Variation v colours cup 0 (the target, RLBench's
`cup2`) PALETTE[v]; the two others take colours drawn at random from the other 19 (they may
share one, as in rlbench/tasks/stack_cups.py). The target stays where it is; the two others
are stacked into it, one inside the other.

A cup is an open, tapered container: a square base plate and four walls leaning outwards
(bottom half width BOTTOM_HALF, rim half width TOP_HALF, height CUP_H), so cups nest. Physics
is a proxy of nesting rather than wall-on-wall contact: the walls are visual only, and each
cup has two collision geoms in a contact class of its own (bit 8, "nesting"): its base plate
(touches the table and other cups' bases and nesting pads) and an invisible nesting pad
NEST_DZ above its bottom (touched only by other cups' bases). A cup dropped into another thus
rests NEST_DZ higher, where its tapered walls clear the lower cup's walls (NEST_DZ is the
smallest lift at which the wall surfaces of two equal cups part, 4 mm walls at this taper).
The hand never touches the cups: the weld grasp holds them.

The cup's body origin is the grasp point: the middle of the rim of its -x wall (the wall that
faces the robot), 5 mm below the rim, where the expert grasps top-down with the fingers
closing across the wall.

Placement: RLBench samples the three cups in its boundary with no rotation; here they take
three distinct cells of a 3 x 5 grid over REGION (base.slots), yaw 0. REGION is the shared
workspace less its 5 cm nearest the robot, where the top-down grasp of a near rim (4 cm nearer
still, 8 cm up) is out of the arm's reach.

Success (RLBench: DetectedCondition(cup1, success) and DetectedCondition(cup3, success), the
proximity sensor inside the target cup, and NothingGrasped): both other cups' bottom centres
lie within SUCCESS_XY of the target's axis and between SUCCESS_Z_MIN and CUP_H above the
target's bottom (inside it, at any nesting depth), and nothing is held.

COLOSSEUM's size factor scales the three cups alike, each about its grasp point
(`cpjax.sim.perturb`); `resize` stands them back on their bottoms, and the expert and success
read the scale (the grasp point's offset, the nesting lift, the cup's height).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_CUPS = 3
BOTTOM_HALF, TOP_HALF, CUP_H = 0.025, 0.04, 0.08  # m
WALL_T = 0.004  # wall thickness
BASE_HZ = 0.003  # base plate half height
NEST_DZ = 0.025  # a nested cup sits this much higher than the one it is in
PAD_HALF = 0.02  # nesting pad half width (catches a base placed within 2 cm)
GRASP_DOWN = 0.005  # the grasp point lies this far below the rim
# Carried cups' grasp point this high above the table (bottom 0.205 up): the executor's
# fastest moves (across the table) dip up to 10 cm below their line as they stop, and the
# carried cup must still clear the stack's nesting pads.
LIFT_Z = 0.28
DROP = 0.004  # release a cup this far above where it rests
SUCCESS_XY = 0.02
REGION = ((0.05, 0.36), base.WORKSPACE[1])  # cup bottom centres (x, y), m
SUCCESS_Z_MIN = 0.01
# Nesting contact class: bases (contype 8) meet the table (4), bases and pads (8); pads
# (contype 8, conaffinity 0) meet only bases. Neither meets the hand (hand contype 2,
# conaffinity 1), so only the weld moves a cup.
BASE_CONTACT = 'contype="8" conaffinity="12"'
PAD_CONTACT = 'contype="8" conaffinity="0"'
TILT = math.atan2(TOP_HALF - BOTTOM_HALF, CUP_H)  # wall lean from the vertical (rad)
# The grasp point (body origin) relative to the cup's bottom centre.
GRASP_FROM_BOTTOM = np.array([-(TOP_HALF - WALL_T / 2), 0.0, CUP_H - GRASP_DOWN], np.float32)


class Info(NamedTuple):
    bottom: jax.Array  # (3, 3) initial bottom centres; row 0 is the target cup


def _cup_xml(i: int) -> str:
    """One cup body; geom positions relative to the grasp point (the body origin)."""
    ox, oy, oz = (-GRASP_FROM_BOTTOM).tolist()  # the bottom centre in the body frame
    mid_half = (TOP_HALF + BOTTOM_HALF) / 2
    wall_len = math.hypot(CUP_H, TOP_HALF - BOTTOM_HALF)
    g = []
    g.append(f'<geom name="cup{i}_base" type="box" pos="{ox} {oy} {oz + BASE_HZ}" '
             f'size="{BOTTOM_HALF} {BOTTOM_HALF} {BASE_HZ}" mass="0.04" rgba="1 0 0 1" {BASE_CONTACT} '
             f'friction="0.8 0.01 0.001"/>')
    # Walls: centred half way up, leaning outwards by TILT (euler about y for the x walls,
    # about x for the y walls; a box's z axis runs up the wall).
    for name, (sx, sy), euler in (("xm", (-1, 0), (0, -TILT, 0)), ("xp", (1, 0), (0, TILT, 0)),
                                  ("ym", (0, -1), (TILT, 0, 0)), ("yp", (0, 1), (-TILT, 0, 0))):
        half_t = (WALL_T / 2, mid_half) if sx else (mid_half, WALL_T / 2)
        g.append(f'<geom name="cup{i}_wall_{name}" type="box" '
                 f'pos="{ox + sx * mid_half} {oy + sy * mid_half} {oz + CUP_H / 2}" '
                 f'euler="{euler[0]} {euler[1]} {euler[2]}" size="{half_t[0]} {half_t[1]} {wall_len / 2}" '
                 f'mass="0.015" rgba="1 0 0 1" {scene.NO_CONTACT}/>')
    g.append(f'<geom name="cup{i}_pad" type="box" pos="{ox} {oy} {oz + NEST_DZ - 0.002}" '
             f'size="{PAD_HALF} {PAD_HALF} 0.002" mass="0.001" group="3" {PAD_CONTACT}/>')
    return (f'<body name="cup{i}" pos="{0.1 * i} 0 {scene.TABLE_Z + CUP_H}"><freejoint/>' + "".join(g) + "</body>")


class StackCups(base.Task):
    name = "stack_cups"
    n_variations = len(base.PALETTE)
    max_keyframes = 5 * (N_CUPS - 1)
    graspable = tuple(f"cup{i}" for i in range(N_CUPS))
    template = "stack the other cups on top of the {colour} cup"

    def objects_xml(self) -> str:
        return "\n".join(_cup_xml(i) for i in range(N_CUPS))

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=base.COLOUR_NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_col = jax.random.split(key)
        xy = base.slots(k_pos, N_CUPS, grid=(3, 5), region=REGION)
        bottom = jnp.concatenate([xy, jnp.full((N_CUPS, 1), scene.TABLE_Z)], -1)
        qpos = jnp.asarray(world.home_qpos)
        for i in range(N_CUPS):
            qpos = base.free_qpos(world, qpos, f"cup{i}", bottom[i] + GRASP_FROM_BOTTOM)
        # The two other cups: each any colour but the target's (independently, as RLBench).
        others = (variation + 1 + jax.random.randint(k_col, (N_CUPS - 1,), 0, len(base.PALETTE) - 1)) % len(base.PALETTE)
        colour = jnp.concatenate([variation[None], others])
        cols = jnp.asarray(base.COLOUR_RGBA)[colour]
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        for i in range(N_CUPS):
            for part in ("base", "wall_xm", "wall_xp", "wall_ym", "wall_yp"):
                rgba = rgba.at[world.geom(f"cup{i}_{part}")].set(cols[i])
        body_pos = jnp.asarray(world.mj_model.body_pos)
        return qpos, base.Episode(variation, body_pos, rgba, Info(bottom=bottom))

    def expert(self, world, d, ep):
        """Per other cup: grasp its near rim top-down, lift, carry it over the target at the
        lift height, lower it into the stack (from above, through the executor's pre-pose),
        release, retreat up."""
        bottom = ep.info.bottom
        c = base.scale_of(world, ep, "cup0_base")
        q = base.top_down_quat(math.pi / 2)  # fingers close along the world x, across the wall
        grasp = jnp.asarray(GRASP_FROM_BOTTOM) * c
        kfs = []
        for k in range(1, N_CUPS):
            p = bottom[k] + grasp
            place = bottom[0] + grasp + jnp.array([0.0, 0.0, base.grown(k * NEST_DZ + DROP, (c, k * NEST_DZ))])
            kfs += [
                base.keypose(p, q, 0.0, 0.0),  # grasp from above, close
                base.keypose(jnp.array([p[0], p[1], scene.TABLE_Z + LIFT_Z]), q, 0.0, 1.0),  # lift
                base.keypose(jnp.array([place[0], place[1], scene.TABLE_Z + LIFT_Z]), q, 0.0, 1.0),  # carry
                base.keypose(place, q, 1.0, 0.0),  # lower into the stack, open
                base.keypose(jnp.array([place[0], place[1], scene.TABLE_Z + LIFT_Z]), q, 1.0, 1.0),  # retreat
            ]
        n = jnp.int32(self.max_keyframes)
        return base.pad_keyframes(kfs, n, self.max_keyframes), n

    def bottoms(self, world, d, ep) -> jax.Array:
        """(3, 3) the cups' bottom centres now (the grasp-point offset, at the cups' scale,
        turned with the cup)."""
        ids = np.array([world.body(f"cup{i}") for i in range(N_CUPS)])
        grasp = jnp.asarray(GRASP_FROM_BOTTOM) * base.scale_of(world, ep, "cup0_base")
        return d.xpos[ids] - jnp.einsum("nij,j->ni", d.xmat[ids], grasp)

    def resize(self, world, qpos, ep):
        """The cups back on their bottoms at their scale (`base.Task.resize`)."""
        grasp = jnp.asarray(GRASP_FROM_BOTTOM) * base.scale_of(world, ep, "cup0_base")
        for i in range(N_CUPS):
            qpos = base.free_qpos(world, qpos, f"cup{i}", ep.info.bottom[i] + grasp)
        return qpos, ep

    def success(self, world, d, ep):
        b = self.bottoms(world, d, ep)
        rel = b[1:] - b[0]
        cup_h = CUP_H * base.scale_of(world, ep, "cup0_base")
        inside = (jnp.linalg.norm(rel[:, :2], axis=-1) < SUCCESS_XY) & (rel[:, 2] > SUCCESS_Z_MIN) & (rel[:, 2] < cup_h)
        nothing_held = ~jnp.any(d.eq_active[np.asarray(world.weld_ids)])
        return jnp.all(inside) & nothing_held
