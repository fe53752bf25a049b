"""Objects displaced mid-motion: the paper's "stack 2 blocks with target / base displacement"
(Cortical Policy, Section 4.5: "While the robot is approaching the first block, it is
displaced"; "displacing the already-stacked orange block during the yellow block's approach
phase"), as evaluation settings of a task that declares them (`Task.displaceable`).

A setting names a body and a trigger: the first executed motion that starts with the hand
holding a given object, lifted at least LIFTED off the table (the target setting: holding
nothing, i.e. the approach to the first block; the base setting: holding the yellow block up
in the air, i.e. carrying it to the orange one, not the lift that raised it). During
that motion, at substep `substep` of the executor's move phase, the body jumps by `delta` in
x-y on the table, its velocity zeroed. Nothing else changes: the displacement happens inside
one motion, never before or after it, and at most once an episode. The policy (or the expert)
is queried at the end of the motion as always, so re-planning from what it then sees is the
only way to succeed.

Ranges (the paper gives none; its real-world trials move blocks by hand): the time is uniform
over WHEN of the move phase (the arm is on its way, the hand well above the table); the
distance is uniform over DISTANCE, at least a block and a half, so that the hand closes on
nothing or the block lands beside its base; the direction is the first of N_DIRECTIONS drawn
uniformly whose destination stays in the task's workspace with CLEARANCE from every other
free body (else the one with the most clearance).

Each episode's setting is an int32 input of the program (0 none, then 1 + the index in
SETTINGS), drawn from fold_in(episode key, DISPLACE_SALT): one compiled program runs the
undisplaced and the displaced episodes of a task alike.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cpjax.errors import BadInput
from cpjax.sim import grasp, scene
from cpjax.sim.config import ControlConfig
from cpjax.sim.robot import Robot
from cpjax.sim.tasks import base

SETTINGS = ("target", "base")
NONE = 0  # the setting code of an undisplaced episode
DISPLACE_SALT = 0xD15C  # fold_in of the episode's key: the displacement's draws, apart from the task's
DISTANCE = (0.08, 0.14)  # m
WHEN = (0.3, 0.7)  # fraction of the executor's move phase (ControlConfig.move_steps)
N_DIRECTIONS = 16
CLEARANCE = 0.1  # m, from every other free body's centre
MARGIN = 0.02  # m inside base.WORKSPACE
LIFTED = 0.05  # m: a held object this far above its resting height is being carried


class Displacement(NamedTuple):
    """One episode's displacement (an `Episode.displace`)."""

    active: jax.Array  # bool: this episode is displaced at all
    body: jax.Array  # int32: the body moved
    qadr: jax.Array  # int32: its free joint's qpos address
    dadr: jax.Array  # int32: its free joint's first dof
    held: jax.Array  # int32: the trigger, the graspable index held (and lifted) as the motion starts (-1: nothing)
    when: jax.Array  # float32: when, as a fraction of the executor's move phase
    deltas: jax.Array  # float32 [N_DIRECTIONS, 2]: candidate moves, the first clear one taken
    done: jax.Array  # bool: it has happened
    rest_z: jax.Array  # float32: the held object's resting height (its centre, at reset)


def code(setting: str | None) -> int:
    """The int32 code of a setting name (None or "none": NONE); BadInput naming the known ones."""
    if setting is None or setting == "none":
        return NONE
    if setting not in SETTINGS:
        raise BadInput(f"unknown displacement {setting!r}; known: none, {', '.join(SETTINGS)}")
    return 1 + SETTINGS.index(setting)


def why_not(task: base.Task, setting: str) -> str | None:
    """Why `setting` does not apply to `task` (None where it does)."""
    if setting not in task.displaceable:
        have = sorted(task.displaceable)
        return (f"displacement {setting!r} does not apply to {task.name}: "
                + (f"it has {', '.join(have)}" if have else "it declares no displacement (stack_two_blocks does)"))
    return None


def check(task: base.Task, setting: str | None) -> int:
    """`code(setting)`, BadInput in one line where it is unknown or not the task's."""
    c = code(setting)
    if c != NONE and (reason := why_not(task, setting)):
        raise BadInput(reason)
    return c


def _free_bodies(world: scene.World) -> np.ndarray:
    m = world.mj_model
    return np.array([b for b in range(m.nbody) if m.body_jntnum[b] == 1
                     and m.jnt_type[m.body_jntadr[b]] == 0], np.int32)  # mjJNT_FREE


def sample(world: scene.World, task: base.Task, key: jax.Array, setting: jax.Array, qpos: jax.Array) -> Displacement:
    """The displacement of an episode of `task` (reset to `qpos`) under setting code `setting`
    (int32 (); NONE: inactive). Its draws come from `key` (fold_in(episode key, DISPLACE_SALT))."""
    table = task.displaceable
    m = world.mj_model
    rows = [(0, 0, 0, -1, 0)]  # NONE: an inactive placeholder; then body, qpos and dof address, held, its z's qpos address
    graspable = list(task.graspable)
    for name in SETTINGS:
        if name not in table:
            rows.append((0, 0, 0, -1, 0))
            continue
        body, held = table[name]
        b = world.body(body)
        j = m.body_jntadr[b]
        hz = 0 if held is None else int(m.jnt_qposadr[m.body_jntadr[world.body(held)]]) + 2
        rows.append((b, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), -1 if held is None else graspable.index(held), hz))
    rows = jnp.asarray(np.array(rows, np.int32))
    setting = jnp.asarray(setting, jnp.int32)
    known = jnp.asarray(np.array([False] + [n in table for n in SETTINGS]))
    row = rows[setting]
    k_t, k_d, k_a = jax.random.split(key, 3)
    when = jax.random.uniform(k_t, (), minval=WHEN[0], maxval=WHEN[1])
    dist = jax.random.uniform(k_d, (), minval=DISTANCE[0], maxval=DISTANCE[1])
    ang = jax.random.uniform(k_a, (N_DIRECTIONS,), minval=-jnp.pi, maxval=jnp.pi)
    deltas = dist * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    return Displacement(active=(setting != NONE) & known[setting], body=row[0], qadr=row[1], dadr=row[2], held=row[3],
                        when=when, deltas=deltas, done=jnp.bool_(False), rest_z=qpos[row[4]])


def choose(world: scene.World, dp: Displacement, d: mjx.Data) -> jax.Array:
    """The move (2,) of the body from where it is in `d`: the first candidate that keeps it on
    the workspace and CLEARANCE from every other free body, else the clearest candidate."""
    free = jnp.asarray(_free_bodies(world))
    here = d.xpos[dp.body, :2]
    dest = here + dp.deltas  # [N, 2]
    others = d.xpos[free, :2]  # [F, 2]
    gap = jnp.linalg.norm(dest[:, None] - others[None], axis=-1)  # [N, F]
    gap = jnp.min(jnp.where((free == dp.body)[None], jnp.inf, gap), axis=-1)  # [N]
    (x0, x1), (y0, y1) = base.WORKSPACE
    inside = ((dest[:, 0] > x0 + MARGIN) & (dest[:, 0] < x1 - MARGIN) & (dest[:, 1] > y0 + MARGIN)
              & (dest[:, 1] < y1 - MARGIN))
    ok = inside & (gap > CLEARANCE)
    best = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(jnp.where(inside, gap, -jnp.inf)))
    return dp.deltas[best]


def substep(dp: Displacement, cfg: ControlConfig) -> jax.Array:
    """The executor substep (int32) at which the body moves."""
    return jnp.round(dp.when * cfg.move_steps).astype(jnp.int32)


def motion(world: scene.World, dp: Displacement | None, d: mjx.Data, rb: Robot, cfg: ControlConfig):
    """For the motion about to start from `d`: (disturb, fires) where disturb(d, k) is
    `control.execute`'s hook (None where `dp` is None) and fires (bool) whether this motion is
    the displaced one: active, not yet done, and the hand holds the trigger's object."""
    if dp is None:
        return None, None
    holding = grasp.attached(d, rb)
    lifted = d.xpos[jnp.asarray(rb.graspable)[jnp.maximum(dp.held, 0)], 2] > dp.rest_z + LIFTED
    fires = dp.active & ~dp.done & (holding == dp.held) & ((dp.held < 0) | lifted)
    at = substep(dp, cfg)

    def move(d):
        delta = choose(world, dp, d)
        qpos = d.qpos.at[dp.qadr + jnp.arange(2)].add(delta)
        qvel = d.qvel.at[dp.dadr + jnp.arange(6)].set(0.0)
        return d.replace(qpos=qpos, qvel=qvel)

    def disturb(d, k):
        return jax.lax.cond(fires & (k == at), move, lambda d: d, d)

    return disturb, fires


def after(dp: Displacement | None, fires) -> Displacement | None:
    """The displacement's state after a motion: done once its motion has run."""
    return None if dp is None else dp._replace(done=dp.done | fires)
