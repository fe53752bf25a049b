"""insert_onto_square_peg: "put the ring on the {colour} spoke" (RLBench; 20 variations).

Three square spokes stand in a row on a base; a square ring lies on the table in front of
them. Variation v is the target colour PALETTE[v]. As in RLBench
(rlbench/tasks/insert_onto_square_peg.py), the spoke that takes the target colour is drawn at
random among the three, and the other two take two distinct colours other than the target's.
The expert grasps one bar of the ring from above, lifts the ring above the spokes, turns it
square to them while carrying it over the target spoke, lowers it around the spoke onto the
base and releases it.

Scene: the base is a fixed body with one static collision box (the table's contact class:
it meets objects only), which the ring comes to rest on; the spokes are visual boxes on it (no
contacts: a ring put down off a spoke passes through it rather than catching on it, which
keeps MJX's box-box pairs to the ring's resting contacts). The ring is a free body of four box
bars of the object class. Placement: the base's centre is uniform over BASE_REGION and the
ring's over RING_REGION (metres, world x forward, y left; the ring nearer the robot), the ring
with a random yaw; the base keeps its yaw (an Episode moves fixed bodies, it does not turn
them).

Success (as RLBench's ConditionSet of four proximity sensors around the target spoke, all
detecting the ring): the ring's centre lies within SUCCESS_XY of the target spoke's axis and
below the spoke's top (the ring encloses the spoke).

COLOSSEUM's size factors scale the ring about its centre and the three spokes alike, each
about its foot on the base (`cpjax.sim.perturb`); `resize` lays the ring back on the table, and
the expert and success read both scales (the bar it grasps, the carry height over the spokes,
the spokes' top).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_SPOKES = 3
SPOKE_Y = (-0.12, 0.0, 0.12)  # spoke axes along the base (base frame y)
SPOKE_HALF, SPOKE_H = 0.01, 0.1  # spoke half width and height (m)
BASE_HX, BASE_HY, BASE_H = 0.035, 0.16, 0.01  # base plate half sizes, height
RING_BAR = 0.036  # ring bar centre line, from the ring's centre
RING_T = 0.005  # bar half thickness: the hole is 2 * (RING_BAR - RING_T) = 6.2 cm wide
RING_HZ = 0.01  # ring half height
CARRY_Z = BASE_H + SPOKE_H + 0.03 + RING_HZ  # ring centre above the table while carried
DROP = 0.005  # released this far above where it rests
SUCCESS_XY = 0.02
BASE_REGION = ((0.3, 0.36), (-0.08, 0.08))  # base centre (x, y)
RING_REGION = ((0.1, 0.16), (-0.18, 0.18))  # ring centre at reset (x, y)


class Info(NamedTuple):
    base: jax.Array  # (3,) base centre on the table top
    spokes: jax.Array  # (3, 3) spoke axes on the table top
    target: jax.Array  # int32, the spoke of the target colour
    ring: jax.Array  # (3,) ring centre at reset
    ring_yaw: jax.Array  # ()


def bar_offset(yaw: jax.Array, side: jax.Array, scale=1.0) -> jax.Array:
    """(3,) from the ring's centre to the centre of a bar along the hand's x with the hand at
    top-down `yaw`: of the two such bars, the one on the hand's `side` (+1 or -1); scale: the
    ring's (COLOSSEUM's size factor)."""
    return side * (RING_BAR * scale) * jnp.array([-jnp.sin(yaw), jnp.cos(yaw), 0.0])


class InsertOntoSquarePeg(base.Task):
    name = "insert_onto_square_peg"
    n_variations = len(base.PALETTE)
    max_keyframes = 6
    graspable = ("ring",)
    template = "put the ring on the {colour} spoke"

    def objects_xml(self) -> str:
        out = [f'<body name="peg_base" pos="0.27 0 {scene.TABLE_Z}">',
               (f'<geom name="peg_base_g" type="box" pos="0 0 {BASE_H / 2}" size="{BASE_HX} {BASE_HY} {BASE_H / 2}" '
                f'rgba="0.55 0.4 0.25 1" {scene.STATIC_CONTACT}/>')]
        for i, y in enumerate(SPOKE_Y):
            out.append(f'<geom name="spoke{i}" type="box" pos="0 {y} {BASE_H + SPOKE_H / 2}" '
                       f'size="{SPOKE_HALF} {SPOKE_HALF} {SPOKE_H / 2}" rgba="1 0 0 1" {scene.NO_CONTACT}/>')
        out.append("</body>")
        bars = [((0.0, RING_BAR), (RING_BAR + RING_T, RING_T)), ((0.0, -RING_BAR), (RING_BAR + RING_T, RING_T)),
                ((RING_BAR, 0.0), (RING_T, RING_BAR - RING_T)), ((-RING_BAR, 0.0), (RING_T, RING_BAR - RING_T))]
        out.append(f'<body name="ring" pos="0.05 0 {scene.TABLE_Z + RING_HZ}"><freejoint/>')
        for i, ((x, y), (hx, hy)) in enumerate(bars):
            out.append(f'<geom name="ring_bar{i}" type="box" pos="{x} {y} 0" size="{hx} {hy} {RING_HZ}" mass="0.02" '
                       f'rgba="0.85 0.65 0.13 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>')
        out.append("</body>")
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=base.COLOUR_NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_base, k_ring, k_yaw, k_tgt, k_col = jax.random.split(key, 5)

        def uniform(k, region):
            (x0, x1), (y0, y1) = region
            return jax.random.uniform(k, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))

        xy = uniform(k_base, BASE_REGION)
        base_pos = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        spokes = base_pos + jnp.array([[0.0, y, 0.0] for y in SPOKE_Y])
        rxy = uniform(k_ring, RING_REGION)
        ring = jnp.array([rxy[0], rxy[1], scene.TABLE_Z + RING_HZ])
        ring_yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "ring", ring, ring_yaw)
        target = jax.random.randint(k_tgt, (), 0, N_SPOKES)
        # Two distinct distractor colours, neither the target's.
        n_col = len(base.PALETTE)
        others = (variation + 1 + jax.random.permutation(k_col, n_col - 1)[:N_SPOKES - 1]) % n_col
        cols = jnp.asarray(base.COLOUR_RGBA)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        for i in range(N_SPOKES):
            j = jnp.clip(i - (i > target).astype(jnp.int32), 0, N_SPOKES - 2)  # ith distractor
            rgba = rgba.at[world.geom(f"spoke{i}")].set(jnp.where(i == target, cols[variation], cols[others[j]]))
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("peg_base")].set(base_pos)
        info = Info(base=base_pos, spokes=spokes, target=target, ring=ring, ring_yaw=ring_yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Grasp a bar from above with the hand's yaw in [-45, 45) degrees, lift over the spokes,
        carry the ring over the target spoke turned square to it, lower, release."""
        info = ep.info
        s_ring, s_spoke = base.scale_of(world, ep, "ring_bar0"), base.scale_of(world, ep, "spoke0")
        carry_z = base.grown(CARRY_Z, (s_spoke, SPOKE_H), (s_ring, RING_HZ))
        yaw = base.grasp_yaw(info.ring_yaw)
        q0, q1 = base.top_down_quat(yaw), base.top_down_quat(0.0)  # yaw 0: square to the spokes
        # Of the two bars along the hand's x, the farther from the robot: top-down poses at the
        # table within 0.4 m of the robot's base are the executor's IK's weak spot.
        side = jnp.where(jnp.sin(yaw) > 0, -1.0, 1.0)
        grasp = info.ring + bar_offset(yaw, side, s_ring)
        carry = jnp.array([0.0, 0.0, base.grown(CARRY_Z - RING_HZ, (s_spoke, SPOKE_H))])  # the ring's bottom 3 cm over the spokes
        spoke = info.spokes[info.target]
        rest = spoke + bar_offset(0.0, side, s_ring) + jnp.array([0.0, 0.0, base.grown(BASE_H + RING_HZ + DROP, (s_ring, RING_HZ))])
        over = spoke + bar_offset(0.0, side, s_ring) + jnp.array([0.0, 0.0, carry_z])
        kfs = [base.keypose(grasp, q0, 0.0, 0.0),  # grasp a bar: approach from above, close
               base.keypose(grasp + carry, q0, 0.0, 1.0),  # lift above the spokes
               base.keypose(over, q1, 0.0, 1.0),  # over the target spoke, turned square to it
               base.keypose(rest, q1, 0.0, 1.0),  # down around the spoke
               base.keypose(rest, q1, 1.0, 1.0),  # release
               base.keypose(rest + jnp.array([0.0, 0.0, 0.1]), q1, 1.0, 1.0)]  # back off
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        ring = d.xpos[world.body("ring")]
        spoke = ep.info.spokes[ep.info.target]
        around = jnp.linalg.norm(ring[:2] - spoke[:2]) < SUCCESS_XY
        low = ring[2] < spoke[2] + BASE_H + base.grown(SPOKE_H, (base.scale_of(world, ep, "spoke0"), SPOKE_H))
        return around & low

    def resize(self, world, qpos, ep):
        """The ring back on the table at its scale (`base.Task.resize`; the spokes grow from
        their feet on the base, which stays)."""
        z = base.grown(scene.TABLE_Z + RING_HZ, (base.scale_of(world, ep, "ring_bar0"), RING_HZ))
        info = ep.info._replace(ring=ep.info.ring.at[2].set(z))
        return base.free_z(world, qpos, "ring", z), ep._replace(info=info)
