"""The paper's real-world tasks in simulation (Cortical Policy, Section 4.5 and Appendix
"Real-world setup"): "stack 2 blocks" and "stack 2 blocks in between the bottles".

stack_two_blocks: "stack the yellow block on the orange block". A yellow and an orange 5 cm
block (stack_blocks' size) on the table at random grid cells and yaws. The paper's basic task,
"aligned with the RLBench stack blocks task": one block onto the other. Its displaced
versions, the target (yellow) block moved while the arm approaches it and the base (orange)
block moved while the arm carries the yellow one, are evaluation settings of this task
(`cpjax.sim.displace`); demos come from the undisplaced task.

stack_two_blocks_between_bottles: "stack 2 blocks in between the bottles". The orange block
goes on the table between two bottles, then the yellow block on it: the paper's spatial
reasoning task. The bottles stand BOTTLE_GAP apart (centre to centre) on an axis within
+-45 degrees of the world x, about a random inner cell of the workspace; they are free bodies, and one knocked over
(tilted past FALLEN) fails the episode.

Success, both (RLBench's stack_blocks checks proximity over a platform; the paper counts a
trial only if every sub-action is right): the yellow block rests on the orange block (centres
within ON_XY in x-y, heights one block apart within ON_Z), the orange block rests on the table,
and the gripper holds nothing; between the bottles also: the orange block lies in the gap
(within GAP_ALONG of the bottles' midpoint along their axis and GAP_ACROSS across it) and
both bottles stand (their axes within FALLEN of vertical).

The expert picks each block top-down (grasp, lift, place, retreat, as stack_blocks'); between
the bottles it places the orange block with the hand's x along the bottles' axis, so the
fingers open across the gap, not into a bottle, and carries each block over the bottles at
CARRY before lowering it (5 keyposes a block). `replan` is the expert from the true state,
keyframe by keyframe, which a displaced episode needs (an approach that closes on nothing, a
block released where its base was).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.sim import grasp, robot, scene
from cpjax.sim.tasks import base

HALF = 0.025  # block half size (stack_blocks')
LIFT = 0.12  # blocks are carried this high above the table
RETREAT = 0.1
PLACE_DROP = 0.008  # a placed block is released this far above where it rests
YELLOW, ORANGE = (1.0, 1.0, 0.0, 1.0), (1.0, 0.5, 0.0, 1.0)
ON_XY, ON_Z = 0.02, 0.01  # "on": centres within 2 cm in x-y, 1 cm of one block height apart
# The bottles (collision: a square-section box, which stands; seen as a capsule body and neck).
BOTTLE_HALF = (0.025, 0.025, 0.07)
BOTTLE_R, NECK_R = 0.028, 0.012
BOTTLE_GAP = 0.18  # centre to centre: 0.13 m between their collision boxes
BOTTLE_YAW = math.pi / 4  # the bottles' axis is within this of the world x (the hand's yaw reach)
GAP_ALONG, GAP_ACROSS = 0.04, 0.035  # "between": the orange block's centre from the midpoint
FALLEN = math.radians(20.0)
CARRY = 0.25  # between the bottles, blocks are carried this high: over the bottles (0.18 m with the neck)
BOTTLE_CLEAR = 0.22  # blocks start at least this far from the bottles' midpoint (cells are 0.12 apart)


class Info(NamedTuple):
    top: jax.Array  # (3,) yellow block's centre at reset
    top_yaw: jax.Array
    base: jax.Array  # (3,) orange block's centre at reset
    base_yaw: jax.Array
    mid: jax.Array  # (3,) the bottles' midpoint on the table (between-bottles only; else the base)
    axis_yaw: jax.Array  # the bottles' axis angle (between-bottles only; else 0)


def _yaw_of(d, body: int) -> jax.Array:
    """A body's yaw about the world z, from its rotation matrix (upright bodies)."""
    r = d.xmat[body]
    return jnp.arctan2(r[1, 0], r[0, 0])


class StackTwoBlocks(base.Task):
    n_variations = 1
    graspable = ("top", "base")
    yaw_symmetry = 4  # square blocks: grasp and place yaws folded to [-45, 45) (base.grasp_yaw)

    def __init__(self, bottles: bool = False):
        self.bottles = bottles
        self.name = "stack_two_blocks_between_bottles" if bottles else "stack_two_blocks"
        self.template = "stack 2 blocks in between the bottles" if bottles else "stack the yellow block on the orange block"
        self.max_keyframes = 10 if bottles else 4
        # cpjax.sim.displace: setting -> (the body moved, what the hand holds as that motion starts:
        # a graspable body, or None for nothing); the basic task only, as the paper's.
        self.displaceable = {} if bottles else {"target": ("top", None), "base": ("base", "top")}
        if bottles:
            self.replan = None  # no re-planning expert either: nothing is displaced here

    def objects_xml(self) -> str:
        def block(name, rgba):
            return (f'<body name="{name}" pos="0 0 {scene.TABLE_Z + HALF}"><freejoint/>'
                    f'<geom name="{name}_g" type="box" size="{HALF} {HALF} {HALF}" mass="0.05" '
                    f'rgba="{" ".join(map(str, rgba))}" {scene.OBJECT_CONTACT} friction="1 0.01 0.001"/></body>')

        xml = block("top", YELLOW) + "\n" + block("base", ORANGE)
        if self.bottles:
            hx, hy, hz = BOTTLE_HALF
            for i in range(2):
                xml += (f'\n<body name="bottle{i}" pos="{0.3 + 0.2 * i} 0.3 {scene.TABLE_Z + hz}"><freejoint/>'
                        f'<geom name="bottle{i}_g" type="box" size="{hx} {hy} {hz}" mass="0.3" rgba="0 0 0 0" '
                        f'{scene.OBJECT_CONTACT}/>'
                        f'<geom name="bottle{i}_body" type="capsule" fromto="0 0 {-hz + BOTTLE_R} 0 0 {hz - BOTTLE_R}" '
                        f'size="{BOTTLE_R}" rgba="0.1 0.45 0.2 1" {scene.NO_CONTACT}/>'
                        f'<geom name="bottle{i}_neck" type="capsule" fromto="0 0 {hz - 0.01} 0 0 {hz + 0.04}" '
                        f'size="{NECK_R}" rgba="0.1 0.45 0.2 1" {scene.NO_CONTACT}/></body>')
        return xml

    def instruction(self, variation: int) -> str:
        self.check_variation(variation)
        return self.template

    def sample(self, world, key, variation):
        k_cell, k_yaw, k_axis, k_pick = jax.random.split(key, 4)
        z = scene.TABLE_Z + HALF
        yaw = jax.random.uniform(k_yaw, (2,), minval=-math.pi, maxval=math.pi)
        qpos = jnp.asarray(world.home_qpos)
        if self.bottles:
            cells = base.slots(k_cell, 20)  # every cell, shuffled and jittered
            # The bottles' midpoint: the first inner cell (the bottles then stay on the workspace).
            inner = (jnp.abs(cells[:, 0] - 0.18) < 0.1) & (jnp.abs(cells[:, 1]) < 0.2)
            mid = cells[jnp.argmax(inner)]
            far = jnp.linalg.norm(cells - mid, axis=-1) >= BOTTLE_CLEAR
            order = jnp.argsort(jnp.where(far, jax.random.uniform(k_pick, (20,)), 2.0))
            xy = cells[order[:2]]
            axis = jax.random.uniform(k_axis, (), minval=-BOTTLE_YAW, maxval=BOTTLE_YAW)
            u = jnp.array([jnp.cos(axis), jnp.sin(axis)])
            for i, s in enumerate((-0.5, 0.5)):
                p = jnp.concatenate([mid + s * BOTTLE_GAP * u, jnp.array([scene.TABLE_Z + BOTTLE_HALF[2]])])
                qpos = base.free_qpos(world, qpos, f"bottle{i}", p, axis)
            mid3 = jnp.concatenate([mid, jnp.array([z])])
        else:
            xy = base.slots(k_cell, 2)
            axis = jnp.float32(0.0)
        top = jnp.concatenate([xy[0], jnp.array([z])])
        bottom = jnp.concatenate([xy[1], jnp.array([z])])
        qpos = base.free_qpos(world, qpos, "top", top, yaw[0])
        qpos = base.free_qpos(world, qpos, "base", bottom, yaw[1])
        info = Info(top=top, top_yaw=yaw[0], base=bottom, base_yaw=yaw[1], mid=mid3 if self.bottles else bottom,
                    axis_yaw=axis)
        ep = base.Episode(jnp.asarray(variation, jnp.int32), jnp.asarray(world.mj_model.body_pos),
                          jnp.asarray(world.mj_model.geom_rgba), info)
        return qpos, ep

    # --- the expert -------------------------------------------------------------------------

    @staticmethod
    def _pick_place(obj, obj_yaw, dest, dest_yaw, carry: float | None = None):
        """grasp, lift, place at dest (the block's resting centre), retreat: 4 keyposes; with
        `carry`, the block is lifted that high and taken over dest at that height before the
        place (5 keyposes), so that it passes over the bottles rather than through them."""
        q = base.top_down_quat(base.grasp_yaw(obj_yaw))
        q_place = base.top_down_quat(dest_yaw)
        place = dest + jnp.array([0.0, 0.0, PLACE_DROP])
        lift = jnp.array([0.0, 0.0, LIFT if carry is None else carry])
        over = [] if carry is None else [base.keypose(dest + lift, q_place, 0.0, 1.0)]  # level, straight
        return [
            base.keypose(obj, q, 0.0, 0.0),  # approach from above, close
            base.keypose(obj + lift, q, 0.0, 1.0),  # straight up
            *over,
            base.keypose(place, q_place, 1.0, 0.0),  # over the destination, lower, open
            base.keypose(place + jnp.array([0.0, 0.0, RETREAT]), q_place, 1.0, 1.0),  # straight up
        ]

    def expert(self, world, d, ep):
        i = ep.info
        up = jnp.array([0.0, 0.0, 2 * HALF])
        if self.bottles:
            kfs = (self._pick_place(i.base, i.base_yaw, i.mid, base.grasp_yaw(i.axis_yaw), CARRY)
                   + self._pick_place(i.top, i.top_yaw, i.mid + up, base.grasp_yaw(i.axis_yaw), CARRY))
        else:
            kfs = self._pick_place(i.top, i.top_yaw, i.base + up, base.grasp_yaw(i.base_yaw))
        return jnp.stack(kfs), jnp.int32(len(kfs))

    def replan(self, world, d, ep):
        """The expert's next keypose (9,) from the true state (the basic task): re-grasp the
        yellow block wherever it is (opening above it first if the hand closed on nothing),
        lift it, place it on the orange block where that is now, retreat once it rests there."""
        rb = robot.robot_of(world.mjx_model)
        t, b = world.body("top"), world.body("base")
        top, bottom = d.xpos[t], d.xpos[b]
        held = grasp.attached(d, rb) == 0  # graspable index of "top"
        closed = d.ctrl[rb.arm_qadr.size] < 0.5 * robot.FINGER_MAX
        grasp_kf, lift_kf, place_kf, _ = self._pick_place(top, _yaw_of(d, t), bottom + jnp.array([0.0, 0.0, 2 * HALF]),
                                                           base.grasp_yaw(_yaw_of(d, b)))
        open_above = base.keypose(top + jnp.array([0.0, 0.0, LIFT]), grasp_kf[3:7], 1.0, 0.0)
        hand = robot.tcp_pose(d, rb)[0]
        retreat = base.keypose(hand + jnp.array([0.0, 0.0, RETREAT]), place_kf[3:7], 1.0, 1.0)
        lifted = top[2] > scene.TABLE_Z + HALF + 0.5 * LIFT
        return jnp.where(held, jnp.where(lifted, place_kf, lift_kf),
                         jnp.where(_on(top, bottom), retreat, jnp.where(closed, open_above, grasp_kf)))

    def success(self, world, d, ep):
        top, bottom = d.xpos[world.body("top")], d.xpos[world.body("base")]
        rb = robot.robot_of(world.mjx_model)
        ok = _on(top, bottom) & (jnp.abs(bottom[2] - scene.TABLE_Z - HALF) < ON_Z) & (grasp.attached(d, rb) < 0)
        if not self.bottles:
            return ok
        i = ep.info
        rel = bottom[:2] - i.mid[:2]
        u = jnp.array([jnp.cos(i.axis_yaw), jnp.sin(i.axis_yaw)])
        along, across = rel @ u, rel @ jnp.array([-u[1], u[0]])
        between = (jnp.abs(along) < GAP_ALONG) & (jnp.abs(across) < GAP_ACROSS)
        standing = jnp.all(jnp.stack([d.xmat[world.body(f"bottle{j}")][2, 2] for j in range(2)]) > math.cos(FALLEN))
        return ok & between & standing


def _on(top: jax.Array, bottom: jax.Array) -> jax.Array:
    """The top block rests on the bottom one (centres within ON_XY, ON_Z of a block apart)."""
    return (jnp.linalg.norm(top[:2] - bottom[:2]) < ON_XY) & (jnp.abs(top[2] - bottom[2] - 2 * HALF) < ON_Z)
