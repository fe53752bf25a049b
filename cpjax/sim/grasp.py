"""Grasping as RLBench does it: closing on an object welds it to the hand, opening releases it.

The grasp state lives in the simulation state `d`: `eq_active` says which weld is on and
`d.userdata` holds each graspable object's weld data (mjNEQDATA numbers a weld, MuJoCo's
eq_data layout), which `physics_step` copies into the model before stepping.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import mujoco
from mujoco import mjx

from cpjax import geometry as geo
from cpjax.sim import robot
from cpjax.sim.robot import Robot

# mjNEQDATA numbers a weld: anchor1 (3), anchor2 (3), relpose quat (4), torquescale (1), spare.
EQ_SIZE = mujoco.mjNEQDATA


# mjx.forward under its own jit: JAX traces a jitted function once for given argument types,
# so a program that calls it from both the reset and the physics step (every demo and
# evaluation program) traces MJX's forward dynamics once instead of twice.
forward = jax.jit(mjx.forward)


def physics_step(m: mjx.Model, d: mjx.Data, rb: Robot) -> mjx.Data:
    """One mjx.step (`forward`, then the integrator) with the grasp welds' data taken from
    d.userdata."""
    if len(rb.weld_ids):
        eq = m.eq_data.at[rb.weld_ids].set(d.userdata.reshape(len(rb.weld_ids), EQ_SIZE))
        m = m.replace(eq_data=eq)
    integrate = {mjx.IntegratorType.IMPLICITFAST: mjx.implicit, mjx.IntegratorType.EULER: mjx.euler}
    if m.opt.integrator not in integrate:  # RK4 calls forward at every stage itself
        return mjx.step(m, d)
    return integrate[m.opt.integrator](m, forward(m, d))


def _weld_data(d: mjx.Data, hand: int, body: int) -> jax.Array:
    """MuJoCo weld eq_data that holds `body` at its current pose relative to `hand`."""
    rel_pos = d.xmat[hand].T @ (d.xpos[body] - d.xpos[hand])
    rel_quat = geo.quat_mul(geo.quat_conj(d.xquat[hand]), d.xquat[body])
    wd = jnp.concatenate([jnp.zeros(3), rel_pos, rel_quat, jnp.ones(1)])
    return jnp.pad(wd, (0, EQ_SIZE - wd.shape[0]))


def grasp_candidate(d: mjx.Data, rb: Robot) -> jax.Array:
    """Index (into rb.graspable) of the object between the fingers, -1 if none.

    "Between the fingers" is a box in the hand frame around the finger pads:
    |x| < 3 cm, |y| < 4.5 cm, z within 3.5 cm of the tool centre point. An object is there
    when its body's origin is (the nearest such object), or else, where no origin is, when the
    centre of one of its collision geoms is (an object held by a part far from its origin: a
    ring of COLOSSEUM's larger sizes by one bar, `cpjax.sim.perturb`'s mo_size).
    """
    if not len(rb.graspable):
        return jnp.int32(-1)

    def nearest(points):  # [G, ..., 3] world points -> (any inside (G,), distance (G,))
        local = (points - d.xpos[rb.hand_body]) @ d.xmat[rb.hand_body]
        inside = (jnp.abs(local[..., 0]) < 0.03) & (jnp.abs(local[..., 1]) < 0.045) & (
            jnp.abs(local[..., 2] - robot.TCP_D) < 0.035)
        dist = jnp.where(inside, jnp.linalg.norm(local - jnp.array([0.0, 0.0, robot.TCP_D]), axis=-1), jnp.inf)
        return inside, dist

    inside, dist = nearest(d.xpos[rb.graspable])  # [G]
    i = jnp.argmin(dist)
    origin = jnp.where(jnp.any(inside), i, -1).astype(jnp.int32)
    if not rb.grasp_geoms.shape[1]:
        return origin
    _, g_dist = nearest(d.geom_xpos[np.maximum(rb.grasp_geoms, 0)])  # [G, K]
    g_dist = jnp.min(jnp.where(rb.grasp_geoms >= 0, g_dist, jnp.inf), axis=1)
    part = jnp.where(jnp.any(jnp.isfinite(g_dist)), jnp.argmin(g_dist), -1).astype(jnp.int32)
    return jnp.where(origin >= 0, origin, part)


def attached(d: mjx.Data, rb: Robot) -> jax.Array:
    """Index of the currently welded object, -1 if none."""
    if not len(rb.weld_ids):
        return jnp.int32(-1)
    on = d.eq_active[rb.weld_ids]
    return jnp.where(jnp.any(on), jnp.argmax(on), -1).astype(jnp.int32)


def set_grasp(d: mjx.Data, rb: Robot, index: jax.Array) -> mjx.Data:
    """Weld object `index` (into rb.graspable) to the hand at its current pose; -1 releases all."""
    if not len(rb.weld_ids):
        return d
    n = len(rb.weld_ids)
    onehot = (jnp.arange(n) == index) & (index >= 0)
    wd = jax.vmap(lambda b: _weld_data(d, rb.hand_body, b))(jnp.asarray(rb.graspable))  # [G, 11]
    old = d.userdata.reshape(n, EQ_SIZE)
    ud = jnp.where(onehot[:, None], wd, old).reshape(-1)
    return d.replace(eq_active=d.eq_active.at[rb.weld_ids].set(onehot), userdata=ud)
