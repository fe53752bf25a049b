"""place_wine_at_rack_location: "stack the wine bottle to the {location} of the rack"
(RLBench; 3 variations).

A wine bottle stands on the table beside a wine rack: a stand carrying three open-topped
cradles side by side (left +y, middle, right -y), each holding one bottle lying along x, its
base TILT lower than its neck.
Variation v names the cradle, in RLBench's order (rlbench/tasks/place_wine_at_rack_location.py:
locations = ['middle', 'left', 'right']).

The bottle's collision shape is a square-section box (it stands stably upright and lies flat
in a cradle; the cameras see a round body, a capsule, instead) and a capsule neck the fingers
close on; its origin is the grasp point on the neck. Cradle floors are in the static contact
class (`contype="4" conaffinity="0"`: they meet objects only); the stand, cradle walls and end
boards are visual.

The expert grasps the neck top-down, lifts the bottle, turns it to lie along x (base first,
away from the robot) in front of the rack, moves it over the named cradle and lowers it in,
lets go and backs away along the neck. RLBench slides the bottle into the rack; here the
cradles are open at the top and the bottle goes in from above, which keeps the hand, pointing
along the bottle, within the arm's reach.

Placement: the rack's centre is uniform over REGION (its yaw stays fixed: an Episode only
moves fixed bodies, it does not turn them; RLBench turns the task by +-45 degrees); the bottle
stands BOTTLE_DY to the side of the rack with more room, at x in BOTTLE_X, at a random yaw.

Success (as RLBench's DetectedCondition(wine_bottle, success_<location>) and NothingGrasped):
the centre of the bottle's body lies in the named cradle (over its floor, between its walls,
below the walls' top) and the gripper holds nothing.

COLOSSEUM's size factors scale the bottle about its grasp point and the rack about its
footprint's centre (`cpjax.sim.perturb`); `resize` stands the bottle back on the table, and the
expert and success read both scales (the cradles' height, spacing and size, the bottle's).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.sim import scene
from cpjax.sim.tasks import base

LOCATIONS = ("middle", "left", "right")
SLOT_Y = (0.0, 0.1, -0.1)  # cradle centre lines in the rack frame, in LOCATIONS order
SLOT_HX, SLOT_HY = 0.1, 0.045  # cradle floor half length (along x) and half width
FLOOR_Z = 0.27  # cradle floor top above the table, at the cradle's centre
# Cradles (and the bottle, once placed) tilt base-down by this: a level hand this low near the
# table is at the edge of the IK's reach, 10 degrees of pitch brings it well inside.
TILT = math.radians(10.0)
FLOOR_T = 0.01
WALL_H = 0.05  # cradle walls rise this far above the floor
# The bottle, in its body frame (origin: the grasp point on the neck, z up the bottle's axis).
BODY_HALF = (0.03, 0.03, 0.09)  # collision box: half side, half side, half length
BODY_Z = -0.16  # box centre: the body runs from 0.07 to 0.25 below the grasp point
BODY_R = 0.033  # visual body radius
NECK_R = 0.013
NECK = (-0.093, 0.033)  # neck extent along the axis (capsule ends, radius included)
BOTTOM = BODY_Z - BODY_HALF[2]  # -0.25: the base, below the grasp point
REGION = ((0.38, 0.44), (-0.1, 0.1))  # rack centre (x, y)
BOTTLE_X = (0.08, 0.22)
BOTTLE_DY = (0.25, 0.28)  # bottle's distance from the rack's centre line (y)
LIFT_Z = 0.45  # the bottle is lifted by its grasp point to this height above the table,
TURN_Z = 0.5  # turned to lie along x at this height,
BACK = 0.15  # this far in front of its final place (closer to the robot is out of reach),
ABOVE = 0.12  # then lowered into the cradle from this high above it
DROP = 0.005
# Top-down at yaw pi the hand's y is the world y, as in place_quat: the turn is then a pitch.
# The 90-degree window of grasp yaws is [90, 180) degrees: beyond 180 the IK from the home
# posture fails (joint 7, about 0.785 - yaw top-down, nears its limit of -2.9 rad), and
# nearer 0 the turn needs a half roll more (seen to drive joint 7 to its other limit).
GRASP_YAW_MID = 3 * math.pi / 4


class Info(NamedTuple):
    rack: jax.Array  # (3,) rack centre on the table top
    bottle: jax.Array  # (3,) grasp point at reset
    yaw: jax.Array  # () bottle yaw


def place_quat() -> jax.Array:
    """Hand quaternion (4,) pointing along +x tilted TILT down, fingers closing along the
    world y (Ry(pi/2 + t) takes the hand z to (cos t, 0, -sin t), keeps the hand y on y)."""
    return geo.axis_angle_to_quat(jnp.array([0.0, 1.0, 0.0]), math.pi / 2 + TILT)


def rack_xml() -> str:
    """The rack's MJCF body (origin: centre of its footprint on the table top)."""
    wood, dark = "0.62 0.42 0.25 1", "0.45 0.3 0.17 1"
    half_w = 0.16  # three cradles 0.1 apart, walls between and beside them
    leg_h = (FLOOR_Z - 0.03) / 2
    out = [f'<body name="rack" pos="0.41 0 {scene.TABLE_Z}">']
    for k, (sx, sy) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):
        out.append(f'<geom name="rack_leg{k}" type="box" '
                   f'pos="{sx * (SLOT_HX - 0.015)} {sy * (half_w - 0.015)} {leg_h}" '
                   f'size="0.015 0.015 {leg_h}" rgba="{dark}" {scene.NO_CONTACT}/>')
    for k, sx in enumerate((-1, 1)):  # end boards under the cradles' ends
        out.append(f'<geom name="rack_end{k}" type="box" pos="{sx * (SLOT_HX - 0.01)} 0 {FLOOR_Z - 0.04}" '
                   f'size="0.01 {half_w} 0.03" rgba="{wood}" {scene.NO_CONTACT}/>')
    # Floors turned by TILT about y (their +x end lower), their top faces through
    # (0, y, FLOOR_Z); walls tilt with them.
    n = (math.sin(TILT), math.cos(TILT))  # the floor's normal (x, z)
    tilt = f'axisangle="0 1 0 {TILT:.5f}"'
    for i, y in enumerate(SLOT_Y):
        c = (-n[0] * FLOOR_T / 2, FLOOR_Z - n[1] * FLOOR_T / 2)
        out.append(f'<geom name="rack_floor{i}" type="box" pos="{c[0]:.5f} {y} {c[1]:.5f}" {tilt} '
                   f'size="{SLOT_HX} {SLOT_HY} {FLOOR_T / 2}" rgba="{wood}" {scene.STATIC_CONTACT}/>')
    for k, y in enumerate((-0.15, -0.05, 0.05, 0.15)):  # walls between and beside the cradles
        c = (n[0] * WALL_H / 2, FLOOR_Z + n[1] * WALL_H / 2)
        out.append(f'<geom name="rack_wall{k}" type="box" pos="{c[0]:.5f} {y} {c[1]:.5f}" {tilt} '
                   f'size="{SLOT_HX} 0.005 {WALL_H / 2}" rgba="{dark}" {scene.NO_CONTACT}/>')
    out.append("</body>")
    return "\n".join(out)


class PlaceWineAtRackLocation(base.Task):
    name = "place_wine_at_rack_location"
    n_variations = len(LOCATIONS)
    max_keyframes = 6
    graspable = ("wine_bottle",)
    template = "stack the wine bottle to the {location} of the rack"

    def objects_xml(self) -> str:
        glass, label = "0.12 0.32 0.18 1", "0.9 0.86 0.72 1"
        bx, by, bz = BODY_HALF
        bottle = (
            f'<body name="wine_bottle" pos="0.15 0.25 {scene.TABLE_Z - BOTTOM}"><freejoint/>'
            f'<geom name="wine_body_c" type="box" pos="0 0 {BODY_Z}" size="{bx} {by} {bz}" mass="0.2" group="3" '
            f'{scene.OBJECT_CONTACT} friction="1 0.01 0.001"/>'
            f'<geom name="wine_neck" type="capsule" fromto="0 0 {NECK[0] + NECK_R} 0 0 {NECK[1] - NECK_R}" '
            f'size="{NECK_R}" mass="0.02" rgba="{glass}" {scene.OBJECT_CONTACT}/>'
            f'<geom name="wine_body" type="capsule" fromto="0 0 {BOTTOM + BODY_R} 0 0 {BODY_Z + bz - BODY_R}" '
            f'size="{BODY_R}" mass="0.001" rgba="{glass}" {scene.NO_CONTACT}/>'
            f'<geom name="wine_label" type="capsule" fromto="0 0 {BODY_Z - 0.04} 0 0 {BODY_Z + 0.02}" '
            f'size="{BODY_R + 0.001}" mass="0.001" rgba="{label}" {scene.NO_CONTACT}/>'
            f'<geom name="wine_cap" type="capsule" fromto="0 0 {NECK[1] - NECK_R - 0.01} 0 0 {NECK[1] - NECK_R}" '
            f'size="{NECK_R + 0.002}" mass="0.001" rgba="0.55 0.1 0.12 1" {scene.NO_CONTACT}/></body>')
        return rack_xml() + "\n" + bottle

    def instruction(self, variation: int) -> str:
        return self.template.format(location=LOCATIONS[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_rack, k_x, k_dy, k_yaw, k_side = jax.random.split(key, 5)
        (x0, x1), (y0, y1) = REGION
        xy = jax.random.uniform(k_rack, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        rack = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        coin = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        side = jnp.where(jnp.abs(xy[1]) < 0.03, coin, -jnp.sign(xy[1]))
        bottle = jnp.array([jax.random.uniform(k_x, (), minval=BOTTLE_X[0], maxval=BOTTLE_X[1]),
                            xy[1] + side * jax.random.uniform(k_dy, (), minval=BOTTLE_DY[0], maxval=BOTTLE_DY[1]),
                            scene.TABLE_Z - BOTTOM])
        yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "wine_bottle", bottle, yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("rack")].set(rack)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, Info(rack, bottle, yaw))

    def expert(self, world, d, ep):
        """Grasp the neck top-down, lift, turn the bottle along x BACK in front of its final
        place (high, so the swinging bottle clears the rack), move over the cradle, lower, let
        go, back off along the neck.

        The top-down grasp yaw is the bottle's, up to a quarter turn (the collision box's
        symmetry), taken in [GRASP_YAW_MID - 45, GRASP_YAW_MID + 45) degrees: the hand's axes
        then lie along the box's faces (once turned the box lies flat on a face), and the
        turn is within a quarter roll of a pure pitch about the world y, which keeps the wrist
        (joint 7) inside its range.
        """
        info = ep.info
        s_bottle, s_rack = base.scale_of(world, ep, "wine_body_c"), base.scale_of(world, ep, "rack_floor0")
        q_grasp = base.top_down_quat(base.grasp_yaw(info.yaw - GRASP_YAW_MID) + GRASP_YAW_MID)
        q_level = place_quat()
        slot_y = info.rack[1] + jnp.asarray(SLOT_Y)[ep.variation] * s_rack
        # The body box's centre rests BODY_HALF[0] above the cradle's centre along the floor's
        # normal; the grasp point lies -BODY_Z behind it along the bottle's (tilted) axis.
        normal = jnp.array([math.sin(TILT), 0.0, math.cos(TILT)])
        axis = jnp.array([math.cos(TILT), 0.0, -math.sin(TILT)])
        floor = base.grown(scene.TABLE_Z + FLOOR_Z, (s_rack, FLOOR_Z))
        centre = jnp.array([info.rack[0], slot_y, floor]) + base.grown(BODY_HALF[0] + DROP, (s_bottle, BODY_HALF[0])) * normal
        place = centre + (BODY_Z * s_bottle) * axis
        above = place + jnp.array([0.0, 0.0, ABOVE])
        lifted = info.bottle.at[2].set(scene.TABLE_Z + LIFT_Z)
        turned = jnp.array([place[0] - BACK, slot_y, scene.TABLE_Z + TURN_Z])
        kfs = [base.keypose(info.bottle, q_grasp, 0.0, 0.0),  # close on the neck: welded
               base.keypose(lifted, q_grasp, 0.0, 1.0),
               base.keypose(turned, q_level, 0.0, 1.0),
               base.keypose(above, q_level, 0.0, 1.0),
               base.keypose(place, q_level, 1.0, 1.0),  # lower into the cradle, open: released
               base.keypose(place - 0.08 * axis, q_level, 1.0, 1.0)]  # back off along the neck
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def bottle_in_slots(self, world, d, ep) -> jax.Array:
        """(3,) bool: the bottle body's centre lies in each cradle, in LOCATIONS order."""
        r = base.scale_of(world, ep, "rack_floor0")  # the rack's dimensions scale about its origin
        local = d.geom_xpos[world.geom("wine_body_c")] - ep.info.rack  # the rack keeps its yaw
        dy = local[1] - jnp.asarray(SLOT_Y) * r
        along = local[0] * math.cos(TILT) - (local[2] - FLOOR_Z * r) * math.sin(TILT)  # in the floor's frame
        up = local[0] * math.sin(TILT) + (local[2] - FLOOR_Z * r) * math.cos(TILT)
        return (jnp.abs(along) < SLOT_HX * r) & (jnp.abs(dy) < SLOT_HY * r) & (up > 0.0) & (up < WALL_H * r)

    def resize(self, world, qpos, ep):
        """The bottle back on the table at its scale (`base.Task.resize`; the rack stands on its
        origin, which its scale keeps on the table)."""
        z = base.grown(scene.TABLE_Z - BOTTOM, (base.scale_of(world, ep, "wine_body_c"), -BOTTOM))
        info = ep.info._replace(bottle=ep.info.bottle.at[2].set(z))
        return base.free_z(world, qpos, "wine_bottle", z), ep._replace(info=info)

    def success(self, world, d, ep):
        nothing_grasped = ~jnp.any(d.eq_active[world.weld_ids])
        return self.bottle_in_slots(world, d, ep)[ep.variation] & nothing_grasped
