"""put_item_in_drawer: "put the item in the {option} drawer" (RLBench; 3 variations).

The cabinet of open_drawer (its constants and grasp pose: three drawers on slide joints, fronts
facing the robot) stands on the table, and a block (the item) lies beside it. Variation v names
the drawer, in RLBench's order (rlbench/tasks/put_item_in_drawer.py: OPTIONS = ['bottom',
'middle', 'top']). Here each drawer's tray is hollow: a floor that objects rest on (the static
contact class, `contype="4" conaffinity="0"`: it meets objects only) and visual walls.

The expert opens the named drawer as open_drawer's does (pitched grasp of the handle, pull by
PULL, release), backs off upwards, grasps the item top-down, lifts it and lowers it into the open tray
from above (the drawers above it are closed, so the tray's exposed part is open from above),
then retreats.

Placement: the cabinet's centre is uniform over open_drawer.REGION (its yaw stays fixed: an
Episode only moves fixed bodies, it does not turn them). The item lies on the side of the
cabinet with more room (either, by a coin flip, within 3 cm of the centre): ITEM_DY from its
centre line, at x in ITEM_X (in front of the carcass, clear of the drawer's pull and of the
hand), with a random yaw.

Success (as RLBench's DetectedCondition(item, success_<option>): a proximity sensor inside the
named drawer): the item's centre lies inside the named drawer's tray, a box that moves with the
drawer (floor to wall top, between the walls).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.sim import scene
from cpjax.sim.tasks import base
from cpjax.sim.tasks import open_drawer as od

OPTIONS = od.OPTIONS  # bottom, middle, top
ITEM_HALF = 0.02  # the item: a 4 cm cube
ITEM_X = (0.08, 0.2)  # item centre x (world)
ITEM_DY = (0.2, 0.24)  # item centre's distance from the cabinet's centre line (y)
LIFT = 0.12  # how high above the table the item is carried
# After letting go of the handle the open fingers slide up off the vertical bar: backing off
# along the pitched approach axis instead is out of reach for the top drawer near the base,
# and going straight for the item drags the handle (and the drawer) along.
BACK_OFF = 0.1
# The tray in the drawer body's frame (origin at the handle, see open_drawer): it runs from the
# front panel's inner face to TRAVEL behind it; its floor is FLOOR_T thick at the tray's
# bottom, its walls rise TRAY_HZ above the drawer's centre.
TRAY_X0 = -od.CAB_HX - od.HANDLE_X  # front panel's inner face (0.045)
TRAY_X1 = TRAY_X0 + od.TRAVEL  # back of the tray (0.245)
TRAY_HY = od.CAB_HY - 0.02  # half width of the tray
TRAY_HZ = od.DRAWER_HZ - 0.01  # the tray reaches +-this about the drawer's centre
FLOOR_T = 0.008
WALL_T = 0.006
FLOOR_TOP = -TRAY_HZ + FLOOR_T  # floor's top face (drawer frame, z)
# Where the item is let go, in the drawer frame: 4.5 cm behind the front panel (clear of the
# handle of the drawer above, 8 cm further in, which the hand must not touch), 1 cm above the
# floor.
PLACE_LOCAL = (TRAY_X0 + 0.045, 0.0, FLOOR_TOP + ITEM_HALF + 0.01)


class Info(NamedTuple):
    cabinet: jax.Array  # (3,) cabinet centre on the table top
    handle: jax.Array  # (3,) the named drawer's handle centre at reset
    item: jax.Array  # (3,) item centre at reset
    item_yaw: jax.Array  # ()


def cabinet_xml() -> str:
    """open_drawer's cabinet with hollow trays whose floors objects rest on."""
    wood = "0.55 0.38 0.22 1"
    out = [f'<body name="cabinet" pos="0.42 0 {scene.TABLE_Z}">',
           (f'<geom name="cabinet_g" type="box" pos="0 0 {od.CAB_H / 2}" size="{od.CAB_HX} {od.CAB_HY} {od.CAB_H / 2}" '
           f'rgba="{wood}" {scene.NO_CONTACT}/>')]
    front_x = -od.CAB_HX - od.FRONT_T / 2 - od.HANDLE_X
    tray_x = (TRAY_X0 + TRAY_X1) / 2
    wall_z = FLOOR_TOP / 2 + TRAY_HZ / 2  # walls span the floor's top to the tray's top
    wall_hz = (TRAY_HZ - FLOOR_TOP) / 2
    tray_rgba = "0.7 0.6 0.45 1"
    for i, z in enumerate(od.DRAWER_Z):
        out.append(
            f'<body name="drawer{i}" pos="{od.HANDLE_X} 0 {z}">'
            f'<joint name="drawer{i}_slide" type="slide" axis="-1 0 0" range="0 {od.TRAVEL}" '
            f'damping="{od.DRAWER_DAMPING}" armature="0.05"/>'
            f'<geom name="drawer{i}_front" type="box" pos="{front_x} 0 0" '
            f'size="{od.FRONT_T / 2} {od.CAB_HY - 0.01} {od.DRAWER_HZ}" rgba="0.8 0.7 0.55 1" mass="0.3" '
            f'{scene.NO_CONTACT}/>'
            f'<geom name="drawer{i}_floor" type="box" pos="{tray_x} 0 {-TRAY_HZ + FLOOR_T / 2}" '
            f'size="{od.TRAVEL / 2} {TRAY_HY} {FLOOR_T / 2}" rgba="{tray_rgba}" mass="0.1" {scene.STATIC_CONTACT}/>'
            f'<geom name="drawer{i}_back" type="box" pos="{TRAY_X1 - WALL_T / 2} 0 {wall_z}" '
            f'size="{WALL_T / 2} {TRAY_HY} {wall_hz}" rgba="{tray_rgba}" mass="0.03" {scene.NO_CONTACT}/>'
            + "".join(
                f'<geom name="drawer{i}_side{k}" type="box" pos="{tray_x} {s * (TRAY_HY - WALL_T / 2)} {wall_z}" '
                f'size="{od.TRAVEL / 2} {WALL_T / 2} {wall_hz}" rgba="{tray_rgba}" mass="0.03" {scene.NO_CONTACT}/>'
                for k, s in enumerate((-1, 1)))
            + f'<geom name="drawer{i}_handle" type="capsule" size="{od.HANDLE_R} {od.HANDLE_HALF}" '
            f'rgba="0.75 0.75 0.78 1" mass="0.05" {scene.HAND_ONLY_CONTACT}/></body>')
    out.append("</body>")
    return "\n".join(out)


class PutItemInDrawer(base.Task):
    name = "put_item_in_drawer"
    n_variations = len(OPTIONS)
    max_keyframes = 9
    graspable = tuple(f"drawer{i}" for i in range(len(OPTIONS))) + ("item",)
    template = "put the item in the {option} drawer"

    def objects_xml(self) -> str:
        item = (f'<body name="item" pos="0.1 0.25 {scene.TABLE_Z + ITEM_HALF}"><freejoint/>'
                f'<geom name="item_g" type="box" size="{ITEM_HALF} {ITEM_HALF} {ITEM_HALF}" mass="0.05" '
                f'rgba="0.85 0.15 0.15 1" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>')
        return cabinet_xml() + "\n" + item

    def instruction(self, variation: int) -> str:
        return self.template.format(option=OPTIONS[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_cab, k_x, k_dy, k_yaw, k_side = jax.random.split(key, 5)
        (x0, x1), (y0, y1) = od.REGION
        xy = jax.random.uniform(k_cab, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        cabinet = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        handle = cabinet + jnp.array([od.HANDLE_X, 0.0, jnp.asarray(od.DRAWER_Z)[variation]])
        # The item goes on the side with more room; a cabinet within 3 cm of the centre lets
        # either side do.
        coin = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        side = jnp.where(jnp.abs(xy[1]) < 0.03, coin, -jnp.sign(xy[1]))
        item = jnp.array([jax.random.uniform(k_x, (), minval=ITEM_X[0], maxval=ITEM_X[1]),
                          xy[1] + side * jax.random.uniform(k_dy, (), minval=ITEM_DY[0], maxval=ITEM_DY[1]),
                          scene.TABLE_Z + ITEM_HALF])
        yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
        qpos = base.free_qpos(world, jnp.asarray(world.home_qpos), "item", item, yaw)
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("cabinet")].set(cabinet)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return qpos, base.Episode(variation, body_pos, rgba, Info(cabinet, handle, item, yaw))

    def expert(self, world, d, ep):
        """Open the drawer (open_drawer's four keyframes), back off upwards (along the bar),
        grasp the item from above, lift it, lower it into the tray from above and let go,
        retreat upwards."""
        info = ep.info
        q = od.grasp_quat()
        approach = geo.quat_rotate(q, jnp.array([0.0, 0.0, 1.0]))
        pulled = info.handle + jnp.array([-od.PULL, 0.0, 0.0])
        q_item = base.top_down_quat(base.grasp_yaw(info.item_yaw))
        q_place = base.top_down_quat(0.0)  # the hand's narrow side along x, clear of handles
        place = pulled + jnp.asarray(PLACE_LOCAL)
        up = jnp.array([0.0, 0.0, 1.0])
        kfs = [base.keypose(info.handle - od.PRE_GRASP * approach, q, 1.0, 1.0),
               base.keypose(info.handle, q, 0.0, 1.0),
               base.keypose(pulled, q, 0.0, 1.0),
               base.keypose(pulled, q, 1.0, 1.0),
               base.keypose(pulled + BACK_OFF * up, q, 1.0, 1.0),  # fingers slide up off the bar
               base.keypose(info.item, q_item, 0.0, 0.0),  # from above, close: welded
               base.keypose(info.item + LIFT * up, q_item, 0.0, 1.0),
               base.keypose(place, q_place, 1.0, 0.0),  # down into the tray, open: released
               base.keypose(place + 0.1 * up, q_place, 1.0, 1.0)]
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def item_in_drawers(self, world, d) -> jax.Array:
        """(3,) bool: the item's centre lies inside each drawer's tray, bottom to top."""
        ids = jnp.array([world.body(f"drawer{i}") for i in range(len(OPTIONS))])
        local = d.xpos[world.body("item")] - d.xpos[ids]  # [3, 3] drawers keep their yaw
        return ((local[:, 0] > TRAY_X0) & (local[:, 0] < TRAY_X1) & (jnp.abs(local[:, 1]) < TRAY_HY)
                & (local[:, 2] > -TRAY_HZ) & (local[:, 2] < TRAY_HZ))

    def success(self, world, d, ep):
        return self.item_in_drawers(world, d)[ep.variation]
