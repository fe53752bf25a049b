"""light_bulb_in: "screw in the {colour} light bulb" (RLBench; 20 variations, one a colour).

Two bulb holders (stands) of distinct colours each hold a light bulb; a lamp stands beside
them with an empty socket. Variation v is the colour PALETTE[v] of the holder whose bulb goes
into the lamp. As in RLBench (rlbench/tasks/light_bulb_in.py: the target is holders[index % 2],
the other holder takes a colour other than colors[index]), which of the two holders is the
target alternates with the variation. The expert grasps the named bulb by its glass from
above, lifts it out of its holder, lowers it into the lamp's socket, gives it a screwing turn of
TURN rad clockwise (seen from above) with the wrist, releases it and backs off.

Scene: the holders and the lamp are fixed bodies (visual boxes, capsules and cylinders) with one
static collision box each (the table's contact class: it meets objects only), the holder's top
and the socket's floor, which the bulbs stand on; a bulb is a free body of the object class,
its glass a sphere (4 cm across, where the fingers close) and its screw base a box. The lamp
and the holders take three distinct grid cells of REGION (base.slots, >= 0.12 m apart); the
fixed bodies keep their yaw (an Episode moves fixed bodies, it does not turn them).

Success (as RLBench's DetectedCondition(bulb, success) with the sensor in the lamp's socket,
plus NothingGrasped): the target bulb's glass centre lies within SUCCESS_XY of the socket's axis
and within SUCCESS_Z of its seated height, and the gripper holds nothing. Simplified: the socket
has no thread; the turn is a wrist rotation keyframe with the bulb welded to the hand, and a
bulb merely set into the socket also counts, as it does in RLBench's proximity check.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_HOLDERS = 2
GLASS_R = 0.02  # bulb glass radius (m); the bulb's origin is the glass centre
SCREW_HALF = (0.01, 0.012)  # screw base collision box: half width, half height
SCREW_Z = -0.026  # screw base centre below the glass centre
BULB_BOTTOM = -SCREW_Z + SCREW_HALF[1]  # glass centre above what the bulb stands on (0.038)
HOLDER_HALF, HOLDER_H = 0.025, 0.04  # holder stand: half width, height
LAMP_H = 0.1  # socket floor above the table
SOCKET_R = 0.016  # the socket cup, around the seated screw base
LIFT = 0.1  # how far the bulb is lifted out of its holder
DROP = 0.004  # the bulb is released this far above its seated height
TURN = 1.2  # screwing turn (rad), clockwise seen from above: the hand's yaw decreases
SUCCESS_XY, SUCCESS_Z = 0.015, 0.015
REGION = ((0.05, 0.36), (-0.26, 0.26))  # lamp and holder centres (x, y)


class Info(NamedTuple):
    holders: jax.Array  # (2, 3) holder centres on the table top
    lamp: jax.Array  # (3,) lamp centre on the table top
    target: jax.Array  # int32, which holder's bulb is the instructed one (variation % 2)


class LightBulbIn(base.Task):
    name = "light_bulb_in"
    n_variations = len(base.PALETTE)
    max_keyframes = 6
    graspable = tuple(f"bulb{i}" for i in range(N_HOLDERS))
    template = "screw in the {colour} light bulb"

    def objects_xml(self) -> str:
        brass, dark = "0.78 0.68 0.35 1", "0.4 0.42 0.48 1"
        out = [f'<body name="lamp" pos="0.2 -0.2 {scene.TABLE_Z}">',
               (f'<geom name="lamp_base" type="box" pos="0 0 0.006" size="0.05 0.05 0.006" rgba="{dark}" '
                f'{scene.NO_CONTACT}/>'),
               (f'<geom name="lamp_post" type="capsule" fromto="0 0 0.012 0 0 {LAMP_H - 0.02}" size="0.01" '
                f'rgba="{dark}" {scene.NO_CONTACT}/>'),
               (f'<geom name="lamp_socket" type="cylinder" pos="0 0 {LAMP_H - 0.006}" size="{SOCKET_R} 0.018" '
                f'rgba="0.85 0.85 0.87 1" {scene.NO_CONTACT}/>'),
               (f'<geom name="lamp_floor" type="box" pos="0 0 {LAMP_H - 0.005}" size="0.015 0.015 0.005" group="3" '
                f'{scene.STATIC_CONTACT}/>'),
               "</body>"]
        for i in range(N_HOLDERS):
            out.append(
                f'<body name="holder{i}" pos="0.1 {0.15 * i} {scene.TABLE_Z}">'
                f'<geom name="holder{i}_g" type="box" pos="0 0 {HOLDER_H / 2}" '
                f'size="{HOLDER_HALF} {HOLDER_HALF} {HOLDER_H / 2}" rgba="1 0 0 1" {scene.STATIC_CONTACT}/></body>')
            out.append(
                f'<body name="bulb{i}" pos="0.1 {0.15 * i} {scene.TABLE_Z + HOLDER_H + BULB_BOTTOM}"><freejoint/>'
                f'<geom name="bulb{i}_glass" type="sphere" size="{GLASS_R}" mass="0.01" rgba="0.95 0.95 0.9 1" '
                f'{scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
                f'<geom name="bulb{i}_screw" type="box" pos="0 0 {SCREW_Z}" size="{SCREW_HALF[0]} {SCREW_HALF[0]} '
                f'{SCREW_HALF[1]}" mass="0.04" group="3" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
                f'<geom name="bulb{i}_thread" type="cylinder" pos="0 0 {SCREW_Z}" size="0.011 {SCREW_HALF[1]}" '
                f'rgba="{brass}" mass="0.001" {scene.NO_CONTACT}/></body>')
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(colour=base.COLOUR_NAMES[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_pos, k_col = jax.random.split(key)
        xy = base.slots(k_pos, N_HOLDERS + 1, region=REGION)
        holders = jnp.concatenate([xy[:N_HOLDERS], jnp.full((N_HOLDERS, 1), scene.TABLE_Z)], -1)
        lamp = jnp.array([xy[N_HOLDERS, 0], xy[N_HOLDERS, 1], scene.TABLE_Z])
        target = variation % N_HOLDERS
        other = (variation + 1 + jax.random.randint(k_col, (), 0, len(base.PALETTE) - 1)) % len(base.PALETTE)
        cols = jnp.asarray(base.COLOUR_RGBA)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("lamp")].set(lamp)
        qpos = jnp.asarray(world.home_qpos)
        for i in range(N_HOLDERS):
            rgba = rgba.at[world.geom(f"holder{i}_g")].set(jnp.where(target == i, cols[variation], cols[other]))
            body_pos = body_pos.at[world.body(f"holder{i}")].set(holders[i])
            qpos = base.free_qpos(world, qpos, f"bulb{i}", holders[i] + jnp.array([0.0, 0.0, HOLDER_H + BULB_BOTTOM]))
        info = Info(holders=holders, lamp=lamp, target=target)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def seated(self, lamp: jax.Array) -> jax.Array:
        """(3,) where a bulb's glass centre sits once the bulb stands in the lamp's socket."""
        return lamp + jnp.array([0.0, 0.0, LAMP_H + BULB_BOTTOM])

    def expert(self, world, d, ep):
        """Grasp the bulb's glass from above, lift it out, lower it into the socket, turn,
        release, back off. The glass is round: the hand's yaw is free, and the turn's sweep
        (+TURN/2 to -TURN/2) keeps the wrist (joint 7 ~ 0.785 - yaw) mid-range."""
        info = ep.info
        q0, q1 = base.top_down_quat(TURN / 2), base.top_down_quat(-TURN / 2)
        bulb = info.holders[info.target] + jnp.array([0.0, 0.0, HOLDER_H + BULB_BOTTOM])
        into = self.seated(info.lamp) + jnp.array([0.0, 0.0, DROP])
        kfs = [base.keypose(bulb, q0, 0.0, 0.0),  # grasp the glass: approach from above, close
               base.keypose(bulb + jnp.array([0.0, 0.0, LIFT]), q0, 0.0, 1.0),  # out of the holder
               base.keypose(into, q0, 0.0, 0.0),  # into the socket, from above
               base.keypose(into, q1, 0.0, 1.0),  # the screwing turn
               base.keypose(into, q1, 1.0, 1.0),  # release
               base.keypose(into + jnp.array([0.0, 0.0, 0.08]), q1, 1.0, 1.0)]  # back off
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def success(self, world, d, ep):
        ids = jnp.array([world.body(f"bulb{i}") for i in range(N_HOLDERS)])
        bulb = d.xpos[ids][ep.info.target]
        seat = self.seated(ep.info.lamp)
        inside = (jnp.linalg.norm(bulb[:2] - seat[:2]) < SUCCESS_XY) & (jnp.abs(bulb[2] - seat[2]) < SUCCESS_Z)
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return inside & nothing_grasped
