"""Inverse kinematics of the tool centre point: damped least squares from two seeds, a
reachability check of a keypose sequence, and joint via points along straight tool paths.
Written for one environment; vmap it."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.sim import robot
from cpjax.sim.config import ControlConfig
from cpjax.sim.robot import Robot


def _quat_log_err(q_target: jax.Array, q: jax.Array) -> jax.Array:
    """Rotation vector (3,) of q_target * q^-1 (world frame), robust up to 180 degrees."""
    e = geo.quat_mul(q_target, geo.quat_conj(q))
    e = e * jnp.where(e[0] < 0, -1.0, 1.0)
    v = e[1:]
    n = geo.safe_norm(v)
    scale = jnp.where(n > 1e-7, 2.0 * jnp.arctan2(n, e[0]) / jnp.where(n > 1e-7, n, 1.0), 2.0)
    return v * scale


def ik(rb: Robot, pos: jax.Array, quat: jax.Array, q_seed: jax.Array, cfg: ControlConfig):
    """Damped-least-squares IK of the tool centre point; returns (q (7,), pos_err, rot_err).

    The geometric Jacobian comes straight from the chain's frames: joint i turns about its
    frame's z axis z_i at origin o_i, so J_p = z_i x (p_tcp - o_i) and J_r = z_i.
    """
    q_min, q_max = jnp.asarray(robot.Q_MIN), jnp.asarray(robot.Q_MAX)

    def residual(q):
        fr = robot.fk_frames(q, rb.base_pos)
        p, r = fr.pos[-1], fr.rot[-1]
        return jnp.concatenate([pos - p, _quat_log_err(quat, geo.mat_to_quat(r))]), fr

    def body(q, _):
        err, fr = residual(q)
        z = fr.rot[:-1, :, 2]  # [7, 3] joint axes
        jp = jnp.cross(z, fr.pos[-1] - fr.pos[:-1])
        jac = jnp.concatenate([jp, z], axis=1).T  # [6, 7]
        lam2 = cfg.ik_damping**2
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + lam2 * jnp.eye(6), err)
        dq = jnp.clip(dq, -0.5, 0.5)  # trust region: at most ~30 degrees a joint an iteration
        return jnp.clip(q + dq, q_min, q_max), None

    q, _ = jax.lax.scan(body, q_seed, None, length=cfg.ik_iters)
    err, _ = residual(q)
    return q, geo.safe_norm(err[:3]), geo.safe_norm(err[3:])


def ik_best(rb: Robot, pos, quat, q_now, cfg: ControlConfig):
    """IK from the current joints and from the home posture; keeps the better solution.

    Residuals are compared as pos_err + 0.1 * rot_err (1 cm ~ 0.1 rad), and among solutions
    within tolerance the one nearer the current joints wins, so the arm does not flip.
    """
    seeds = jnp.stack([q_now, jnp.asarray(robot.Q_HOME)])
    qs, pe, re = jax.vmap(lambda s: ik(rb, pos, quat, s, cfg))(seeds)
    good = (pe < cfg.pos_tol) & (re < cfg.rot_tol)
    cost = pe + 0.1 * re + jnp.where(good, 0.0, 10.0) + 1e-3 * jnp.sum(jnp.abs(qs - q_now), -1)
    i = jnp.argmin(cost)
    return qs[i], pe[i], re[i], good[i]


def reaches(rb: Robot, keyposes: jax.Array, cfg: ControlConfig = ControlConfig()) -> jax.Array:
    """bool: `execute`'s IK reaches every keypose of `keyposes` [K, 9] in turn from the home
    posture (each solve seeded by the last solution, as executing them would be), and the
    pre-pose of each one approached with ignore_collision = 0. Lets an expert check a path
    before it commits to it."""

    def body(q, kp):
        pos, quat = kp[:3], geo.normalize(kp[3:7])
        q_goal, _, _, ok = ik_best(rb, pos, quat, q, cfg)
        pre = pos - cfg.pre_pose_dist * geo.quat_rotate(quat, jnp.array([0.0, 0.0, 1.0]))
        ok_pre = ik_best(rb, pre, quat, q_goal, cfg)[3] | (kp[8] > 0.5)
        return jnp.where(ok, q_goal, q), ok & ok_pre

    return jnp.all(jax.lax.scan(body, jnp.asarray(robot.Q_HOME, jnp.float32), keyposes)[1])


def _slerp(a: jax.Array, b: jax.Array, t: jax.Array) -> jax.Array:
    """Shortest-arc spherical interpolation between unit quaternions."""
    b = b * jnp.where(jnp.sum(a * b) < 0, -1.0, 1.0)
    dot = jnp.clip(jnp.sum(a * b), -1.0, 1.0)
    theta = jnp.arccos(dot)
    small = theta < 1e-4
    st = jnp.where(small, 1.0, jnp.sin(theta))
    wa = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * theta) / st)
    wb = jnp.where(small, t, jnp.sin(t * theta) / st)
    return geo.normalize(wa * a + wb * b)


def line_vias(rb: Robot, p0, q0, p1, q1, q_seed, q_end, cfg: ControlConfig, bow: float = 0.0) -> jax.Array:
    """Joint via points (n_via + 1, 7) of a straight tool path (p0, q0) -> (p1, q1),
    optionally bowed up by `bow` metres at its middle (a parabola in z).

    Row 0 is q_seed (the start), the last row q_end (the separately checked goal); between,
    IK of evenly spaced poses on the line, each warm-started from the one before.
    """
    via_cfg = dataclasses.replace(cfg, ik_iters=cfg.via_iters)
    ts = jnp.arange(1, cfg.n_via) / cfg.n_via

    def body(q, t):
        lift = jnp.array([0.0, 0.0, bow * 4.0 * t * (1.0 - t)])
        q, _, _ = ik(rb, p0 + t * (p1 - p0) + lift, _slerp(q0, q1, t), q, via_cfg)
        return q, q

    _, mid = jax.lax.scan(body, q_seed, ts)
    return jnp.concatenate([q_seed[None], mid, q_end[None]])
