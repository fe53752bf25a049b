"""open_drawer: "open the {option} drawer" (RLBench; 3 variations: bottom, middle, top).

A cabinet of three drawers stands on the table with its fronts facing the robot (-x). Each
drawer is a body on a slide joint (axis -x, so pulling towards the robot makes the joint
positive) with damping and a range of TRAVEL; it carries a front panel, a tray (hidden inside
the carcass until pulled) and a vertical bar handle. Variation v names the drawer, in
RLBench's order (rlbench/tasks/open_drawer.py: options = ['bottom', 'middle', 'top']).

Placement: the cabinet's centre is drawn uniformly from REGION (metres, world x forward, y
left), so its handles lie 0.22-0.30 m ahead of the world origin. The arm's damped-least-squares
IK reaches a pitched grasp (GRASP_PITCH below the horizontal, measured with the executor's IK)
over the whole pull there; a level hand, like RLBench's, is out of its reach that close to the
table (joint 6's range) except at a few points.

Success (as RLBench's JointCondition(drawer_joint, 0.15): the joint moved by more than 0.15 m
from where it started): the named drawer's joint is past SUCCESS_TRAVEL = 0.15 m. The drawers
here run TRAVEL = 0.2 m (the tray is 0.2 m deep), so 0.15 m is three quarters open, about
RLBench's proportion, and the expert pulls PULL = 0.17 m, leaving 2 cm for the weld's give.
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
CAB_HX, CAB_HY, CAB_H = 0.12, 0.13, 0.30  # carcass half depth, half width, height (m)
FRONT_T = 0.02  # drawer front thickness, standing proud of the carcass
DRAWER_HZ = 0.042  # drawer front half height
DRAWER_Z = (0.055, 0.15, 0.245)  # drawer centres above the table, bottom to top
HANDLE_OFF = 0.025  # handle bar axis in front of the drawer front
HANDLE_HALF, HANDLE_R = 0.025, 0.008  # vertical bar: half length, radius
HANDLE_X = -CAB_HX - FRONT_T - HANDLE_OFF  # handle axis in the cabinet frame (-0.165)
TRAVEL = 0.2  # slide range (m)
PULL = 0.17  # how far the expert pulls
SUCCESS_TRAVEL = 0.15  # RLBench's JointCondition threshold
DRAWER_DAMPING = 5.0  # N s/m: the drawer stops where the hand leaves it
REGION = ((0.385, 0.465), (-0.15, 0.15))  # cabinet centre (x, y)
GRASP_PITCH = math.radians(50.0)  # the approach points this far below the horizontal
PRE_GRASP = 0.08  # pre-grasp distance back along the approach axis


class Info(NamedTuple):
    cabinet: jax.Array  # (3,) cabinet centre on the table top
    handle: jax.Array  # (3,) the named drawer's handle centre at reset


def grasp_quat() -> jax.Array:
    """Hand quaternion (4,): approach axis (hand z) along +x pitched down by GRASP_PITCH,
    fingers closing along the world y (across the vertical handle bar).

    Ry(pi/2 + p) takes the hand z (0, 0, 1) to (cos p, 0, -sin p) and keeps the hand y on the
    world y; at p = pi/2 it is a top-down hand turned by 180 degrees.
    """
    return geo.axis_angle_to_quat(jnp.array([0.0, 1.0, 0.0]), math.pi / 2 + GRASP_PITCH)


class OpenDrawer(base.Task):
    name = "open_drawer"
    n_variations = len(OPTIONS)
    max_keyframes = 4
    graspable = tuple(f"drawer{i}" for i in range(len(OPTIONS)))
    template = "open the {option} drawer"

    def objects_xml(self) -> str:
        wood = "0.55 0.38 0.22 1"
        out = [f'<body name="cabinet" pos="0.42 0 {scene.TABLE_Z}">',
               f'<geom name="cabinet_g" type="box" pos="0 0 {CAB_H / 2}" size="{CAB_HX} {CAB_HY} {CAB_H / 2}" '
               f'rgba="{wood}" {scene.NO_CONTACT}/>']
        front_x = -CAB_HX - FRONT_T / 2 - HANDLE_X  # drawer geoms in the handle-centred body frame
        tray_x = -CAB_HX + TRAVEL / 2 - HANDLE_X
        for i, z in enumerate(DRAWER_Z):
            # The drawer body's origin is its handle: the grasp check and the weld look at a
            # graspable body's origin, which must lie between the fingers.
            out.append(
                f'<body name="drawer{i}" pos="{HANDLE_X} 0 {z}">'
                f'<joint name="drawer{i}_slide" type="slide" axis="-1 0 0" range="0 {TRAVEL}" '
                f'damping="{DRAWER_DAMPING}" armature="0.05"/>'
                f'<geom name="drawer{i}_front" type="box" pos="{front_x} 0 0" '
                f'size="{FRONT_T / 2} {CAB_HY - 0.01} {DRAWER_HZ}" rgba="0.8 0.7 0.55 1" mass="0.3" {scene.NO_CONTACT}/>'
                f'<geom name="drawer{i}_tray" type="box" pos="{tray_x} 0 0" '
                f'size="{TRAVEL / 2} {CAB_HY - 0.02} {DRAWER_HZ - 0.01}" rgba="0.7 0.6 0.45 1" mass="0.2" {scene.NO_CONTACT}/>'
                f'<geom name="drawer{i}_handle" type="capsule" size="{HANDLE_R} {HANDLE_HALF}" '
                f'rgba="0.75 0.75 0.78 1" mass="0.05" {scene.HAND_ONLY_CONTACT}/></body>')
        out.append("</body>")
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        return self.template.format(option=OPTIONS[self.check_variation(variation)])

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        (x0, x1), (y0, y1) = REGION
        lo, hi = jnp.array([x0, y0]), jnp.array([x1, y1])
        xy = jax.random.uniform(key, (2,), minval=lo, maxval=hi)
        cabinet = jnp.array([xy[0], xy[1], scene.TABLE_Z])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("cabinet")].set(cabinet)
        handle = cabinet + jnp.array([HANDLE_X, 0.0, 0.0]) + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(DRAWER_Z)[variation]
        info = Info(cabinet=cabinet, handle=handle)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        return jnp.asarray(world.home_qpos), base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Pre-grasp in front of the handle, in to grasp it, pull along the slide axis, release.

        All moves are straight lines (ignore_collision = 1): the executor's own pre-pose, 8 cm
        further back along the pitched approach, would sit too close to the robot's base.
        """
        q = grasp_quat()
        h = ep.info.handle
        approach = geo.quat_rotate(q, jnp.array([0.0, 0.0, 1.0]))
        pulled = h + jnp.array([-PULL, 0.0, 0.0])
        kfs = [base.keypose(h - PRE_GRASP * approach, q, 1.0, 1.0),
               base.keypose(h, q, 0.0, 1.0),  # close: the handle is welded to the hand
               base.keypose(pulled, q, 0.0, 1.0),
               base.keypose(pulled, q, 1.0, 1.0)]  # open: released, the drawer stays out
        return base.pad_keyframes(kfs, jnp.int32(self.max_keyframes), self.max_keyframes), jnp.int32(self.max_keyframes)

    def opening(self, world, d) -> jax.Array:
        """(3,) how far each drawer is pulled out (m), bottom to top."""
        adr = jnp.array([world.joint_qadr(f"drawer{i}_slide") for i in range(len(OPTIONS))])
        return d.qpos[adr]

    def success(self, world, d, ep):
        return self.opening(world, d)[ep.variation] > SUCCESS_TRAVEL
