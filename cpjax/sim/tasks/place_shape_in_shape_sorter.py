"""place_shape_in_shape_sorter: "put the {shape} in the shape sorter" (RLBench; 5 variations).

Five shapes lie on the table in front of a shape sorter, a box with one hole a shape in its top.
Variation v names the shape, in RLBench's order (rlbench/tasks/place_shape_in_shape_sorter.py:
SHAPE_NAMES = ['cube', 'cylinder', 'triangular prism', 'star', 'moon']). The expert grasps the
named shape from above, lifts it, lowers it into its own hole until it sits a centimetre below
the sorter's top and releases it, so it drops inside.

Scene: the sorter is a fixed body, a visual box with dark outlines of the five holes on its top
and one static collision box inside as its floor (the table's contact class: it meets objects
only); its top and walls are visual, so a shape lowered into a hole passes into the box. Each
shape is a free body whose look is built from primitives (cube: a box; cylinder: a cylinder;
triangular prism: three stepped boxes; star: three crossed bars; moon: four capsules along an
arc) over one invisible collision box, the same 3.6 cm box for all five, which the fingers
close on. The shapes' collision class touches the hand and static fixtures but not the other
shapes, which never meet in a demonstration (MJX's box-box pairs are the cost). Placement: the
shapes take distinct cells of a 2 x 5 grid over SHAPE_REGION (base.slots; cells 0.12 m apart),
each with a random yaw; the sorter's centre is uniform over SORTER_REGION (metres, world x
forward, y left), and it keeps its yaw (an Episode moves fixed bodies, it does not turn them).

Success (as RLBench's DetectedCondition(shape, success) with the sensor inside the sorter): the
named shape's centre lies inside the sorter's box (below its top, within its footprint) and
within HOLE_TOL of its own hole's axis. Simplified: the holes do not constrain the shape's
outline or yaw (a shape passes its hole at any yaw); the hole's position does: only a shape
put in through its own hole lands within HOLE_TOL of it.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

SHAPES = ("cube", "cylinder", "triangular prism", "star", "moon")
HZ = 0.015  # shape half height (m)
COLLIDE_HALF = 0.018  # every shape's collision box half width
SHAPE_RGBA = ("0.9 0.2 0.2 1", "0.2 0.5 0.9 1", "0.95 0.8 0.1 1", "0.2 0.75 0.3 1", "0.7 0.3 0.8 1")
SORTER_HX, SORTER_HY, SORTER_H = 0.07, 0.11, 0.08  # sorter half depth, half width, height
FLOOR_H = 0.04  # the sorter's inner floor above the table
HOLES = ((-0.035, -0.07), (-0.035, 0.0), (-0.035, 0.07), (0.035, -0.035), (0.035, 0.035))  # sorter frame
INSERT = 0.01  # the shape's bottom goes this far below the sorter's top before release
HOLE_TOL = 0.02
SHAPE_REGION = ((0.13, 0.25), (-0.22, 0.22))  # the shapes' grid (x, y)
SORTER_REGION = ((0.38, 0.4), (-0.08, 0.08))  # sorter centre (x, y)
LIFT = SORTER_H + 0.05  # shapes are carried this high (centre above the table)
# Touches the hand (its contype 1 meets the hand's conaffinity 1) and static fixtures (its
# conaffinity 4 meets their contype 4), not other objects (contype 1 & conaffinity 4 = 0).
SHAPE_CONTACT = 'contype="1" conaffinity="4"'


def _geoms(shape: int, prefix: str, half_z: float, z: float, rgba: str, extra: str) -> list[str]:
    """MJCF geoms drawing shape `shape` (top view centred on the origin) at height z."""
    g = lambda name, body: f'<geom name="{prefix}_{name}" {body} rgba="{rgba}" {extra}/>'
    if shape == 0:  # cube
        return [g("g0", f'type="box" pos="0 0 {z}" size="{COLLIDE_HALF} {COLLIDE_HALF} {half_z}"')]
    if shape == 1:  # cylinder
        return [g("g0", f'type="cylinder" pos="0 0 {z}" size="0.019 {half_z}"')]
    if shape == 2:  # triangular prism: an equilateral triangle of side 4.4 cm, pointing +x, in steps
        step = 0.0127
        return [g(f"g{i}", f'type="box" pos="{(i - 1) * step} 0 {z}" size="{step / 2} {0.019 * (3 - i) / 3} {half_z}"')
                for i in range(3)]
    if shape == 3:  # star: three crossed bars, six points
        return [g(f"g{i}", f'type="box" pos="0 0 {z}" size="0.021 0.006 {half_z}" euler="0 0 {i * math.pi / 3:.6g}"')
                for i in range(3)]
    # moon: a crescent, four capsules along an arc of radius 1.5 cm opening towards +x
    arc = [math.radians(a) for a in (60, 120, 180, 240, 300)]
    pts = [(0.015 * math.cos(a) + 0.004, 0.015 * math.sin(a)) for a in arc]
    return [g(f"g{i}", f'type="capsule" fromto="{x0:.5f} {y0:.5f} {z} {x1:.5f} {y1:.5f} {z}" size="0.006"')
            for i, ((x0, y0), (x1, y1)) in enumerate(itertools.pairwise(pts))]


class Info(NamedTuple):
    sorter: jax.Array  # (3,) sorter centre on the table top
    shapes: jax.Array  # (5, 3) shape centres at reset
    yaw: jax.Array  # (5,)


class PlaceShapeInShapeSorter(base.Task):
    name = "place_shape_in_shape_sorter"
    n_variations = len(SHAPES)
    max_keyframes = 5
    graspable = tuple(s.replace(" ", "_") for s in SHAPES)
    template = "put the {shape} in the shape sorter"

    def objects_xml(self) -> str:
        out = [f'<body name="sorter" pos="0.34 0 {scene.TABLE_Z}">',
               (f'<geom name="sorter_box" type="box" pos="0 0 {SORTER_H / 2}" size="{SORTER_HX} {SORTER_HY} '
                f'{SORTER_H / 2}" rgba="0.8 0.85 0.95 1" {scene.NO_CONTACT}/>'),
               (f'<geom name="sorter_floor" type="box" pos="0 0 {FLOOR_H - 0.005}" size="{SORTER_HX} {SORTER_HY} '
                f'0.005" group="3" {scene.STATIC_CONTACT}/>')]
        for i, (hx, hy) in enumerate(HOLES):
            # The outline is drawn 1 mm proud of the top, at yaw 0.
            hole = _geoms(i, f"hole{i}", 0.001, SORTER_H + 0.001, "0.1 0.1 0.12 1", scene.NO_CONTACT)
            out.append(f'<body name="hole{i}" pos="{hx} {hy} 0">' + "".join(hole) + "</body>")
        out.append("</body>")
        for i, name in enumerate(self.graspable):
            out.append(f'<body name="{name}" pos="0.1 {0.1 * i - 0.2} {scene.TABLE_Z + HZ}"><freejoint/>'
                       f'<geom name="{name}_collide" type="box" size="{COLLIDE_HALF} {COLLIDE_HALF} {HZ}" mass="0.05" '
                       f'group="3" {SHAPE_CONTACT} friction="1 0.01 0.001"/>'
                       + "".join(_geoms(i, name, HZ, 0.0, SHAPE_RGBA[i], f'mass="0.001" {scene.NO_CONTACT}'))
                       + "</body>")
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(shape=SHAPES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_yaw, k_sorter = jax.random.split(key, 3)
        xy = base.slots(k_pos, len(SHAPES), grid=(2, 5), region=SHAPE_REGION)
        shapes = jnp.concatenate([xy, jnp.full((len(SHAPES), 1), scene.TABLE_Z + HZ)], -1)
        yaw = jax.random.uniform(k_yaw, (len(SHAPES),), minval=-math.pi, maxval=math.pi)
        (x0, x1), (y0, y1) = SORTER_REGION
        sxy = jax.random.uniform(k_sorter, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        sorter = jnp.array([sxy[0], sxy[1], scene.TABLE_Z])
        qpos = jnp.asarray(world.home_qpos)
        for i, name in enumerate(self.graspable):
            qpos = base.free_qpos(world, qpos, name, shapes[i], yaw[i])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("sorter")].set(sorter)
        info = Info(sorter=sorter, shapes=shapes, yaw=yaw)
        return qpos, base.Episode(variation, body_pos, jnp.asarray(world.mj_model.geom_rgba), info)

    def hole(self, sorter: jax.Array, variation: jax.Array) -> jax.Array:
        """(3,) the variation's hole centre on the sorter's top."""
        return sorter + jnp.concatenate([jnp.asarray(HOLES)[variation], jnp.array([SORTER_H])])

    def expert(self, world, d, ep):
        """Grasp the shape from above, lift it over the sorter, lower it into its hole, release."""
        info = ep.info
        v = ep.variation
        p = info.shapes[v]
        q = base.top_down_quat(base.grasp_yaw(info.yaw[v]))
        into = self.hole(info.sorter, v) + jnp.array([0.0, 0.0, HZ - INSERT])
        kfs = [base.keypose(p, q, 0.0, 0.0),  # grasp: approach from above, close
               base.keypose(jnp.array([p[0], p[1], scene.TABLE_Z + LIFT]), q, 0.0, 1.0),  # lift
               base.keypose(into, q, 0.0, 0.0),  # into the hole, from above
               base.keypose(into, q, 1.0, 1.0),  # release: it drops onto the inner floor
               base.keypose(into + jnp.array([0.0, 0.0, 0.08]), q, 1.0, 1.0)]  # back off
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        ids = jnp.array([world.body(n) for n in self.graspable])
        shape = d.xpos[ids][ep.variation]
        sorter = ep.info.sorter
        inside = (jnp.abs(shape[0] - sorter[0]) < SORTER_HX) & (jnp.abs(shape[1] - sorter[1]) < SORTER_HY) & (
            shape[2] < sorter[2] + SORTER_H)
        at_hole = jnp.linalg.norm(shape[:2] - self.hole(sorter, ep.variation)[:2]) < HOLE_TOL
        return inside & at_hole
