"""The keypose executor: IK, a joint-space path over physics substeps, then the gripper.

RLBench moves the arm to each predicted keypose with a sampling-based motion planner and then
opens or closes the gripper. Here that is a deterministic, jitted executor:

  1. damped-least-squares IK for the keypose (and, when `ignore_collision == 0`, for a pre-pose
     `pre_pose_dist` behind it along the gripper's approach axis), from two seeds;
  2. a smooth path over a fixed number of substeps (`lax.scan` over `mjx.step`, position
     actuators tracking it), then settle steps. With `ignore_collision == 0` the tool moves
     on an upward-bowed line to the pre-pose (clearing what stands between, the role of
     RLBench's collision-aware planner) and then in a straight line to the pose; with
     `ignore_collision == 1` it moves in a straight line from where it is (pushes, lifts,
     presses). Straight lines pass through `n_via` IK via points, joint-linear between them;
  3. the gripper opens or closes, with settle steps. Closing on a graspable object attaches it
     to the hand through a weld equality (RLBench's gripper does the same instead of relying
     on friction); opening releases it.

IK lives in `ik.py`, the welds in `grasp.py`, the arm's indices and forward kinematics in
`robot.py`. Everything is written for one environment; vmap it.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from cpjax import geometry as geo
from cpjax.sim import robot
from cpjax.sim.config import ControlConfig
from cpjax.sim.grasp import attached, grasp_candidate, physics_step, set_grasp
from cpjax.sim.ik import ik_best, line_vias
from cpjax.sim.robot import Robot, robot_of

# Failure reasons reported in ExecInfo.reason.
OK, UNREACHABLE, PRE_POSE_UNREACHABLE, BAD_INPUT = 0, 1, 2, 3
CHUNK = 25  # substeps a chunk of the executor's scans when nothing is recorded (`_run_steps`)
REASONS = {OK: "ok", UNREACHABLE: "pose unreachable (IK did not converge within tolerance)",
           PRE_POSE_UNREACHABLE: "pre-pose unreachable (IK did not converge within tolerance)",
           BAD_INPUT: "keypose has non-finite values"}


class ExecInfo(NamedTuple):
    """What happened while executing one keypose.

    ok: bool, the pose (and pre-pose) was reachable and the motion ran.
    reason: int32 code (REASONS). pos_err, rot_err: IK residual at the pose (m, rad).
    grasped: int32 index into Robot.graspable of the attached object, -1 if none.
    frames: whatever `observe` returned, stacked over the recorded substeps (or None).
    """

    ok: jax.Array
    reason: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array
    grasped: jax.Array
    frames: object = None


def _along(vias: jax.Array, s: jax.Array) -> jax.Array:
    """Piecewise-linear joint path through via rows at parameter s in [0, 1]."""
    n = vias.shape[0] - 1
    x = jnp.clip(s, 0.0, 1.0) * n
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, n - 1)
    return vias[i] + (x - i) * (vias[i + 1] - vias[i])


def _smooth(s: jax.Array) -> jax.Array:
    """Quintic ease-in-out on [0, 1]: zero velocity and acceleration at both ends."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _run_steps(d, body, n_steps, cfg, observe):
    """From d, run `body(d, k) -> d` for substeps k = 0..n_steps-1; record `observe` if asked."""
    rec = cfg.record_every if observe is not None else 0
    step = lambda d, k: (body(d, k), None)  # noqa: E731

    if rec <= 0:
        # Chunks of substeps, a scan in a scan, though nothing is recorded: XLA's CPU backend
        # runs one flat scan of a phase's 100 MJX substeps 12-16x slower than the same
        # substeps in chunks of 25 (benchmarks/executor_chunks.py: a keypose of 75 cpu_tiny
        # environments, 16.6 s against 1.05 s on push_buttons, 2 CPU cores).
        size = math.gcd(n_steps, CHUNK)
        ks = jnp.arange(n_steps).reshape(-1, size)
        d, _ = jax.lax.scan(lambda d, k: (jax.lax.scan(step, d, k)[0], None), d, ks)
        return d, None
    for n in (cfg.arm_steps, cfg.gripper_steps):
        assert n % rec == 0, f"phase length {n} must be a multiple of record_every={rec}"

    def chunk(d, ks):
        d, _ = jax.lax.scan(step, d, ks)
        return d, observe(d)

    return jax.lax.scan(chunk, d, jnp.arange(n_steps).reshape(-1, rec))


def execute(m: mjx.Model, d: mjx.Data, keypose: jax.Array, rb: Robot | None = None,
            cfg: ControlConfig = ControlConfig(),
            observe: Callable[[mjx.Data], object] | None = None,
            disturb: Callable[[mjx.Data, jax.Array], mjx.Data] | None = None):
    """Move to one keypose and apply its gripper command. Returns (d, ExecInfo).

    keypose: (9,) = translation (3), quaternion wxyz (4), gripper_open (1), ignore_collision (1).
    An unreachable pose (IK residual over tolerance) or a non-finite keypose leaves the arm
    where it is (the substeps still run, holding position) and reports the reason; nothing
    becomes NaN. `observe(d)` (optional) is called every cfg.record_every substeps and its
    outputs are stacked in info.frames (e.g. wrist-camera frames along the motion).
    `rb` defaults to robot_of(m); pass it to skip the name look-ups when tracing.
    `disturb(d, k)` (optional) is applied before every substep k: what moves the world while
    the arm moves (`cpjax.sim.displace`); None leaves the program as it was.
    """
    rb = robot_of(m) if rb is None else rb
    finite = jnp.all(jnp.isfinite(keypose))
    keypose = jnp.where(finite, keypose, 0.0)
    pos, quat = keypose[:3], geo.normalize(keypose[3:7])
    quat = jnp.where(finite, quat, jnp.array([1.0, 0.0, 0.0, 0.0]))
    grip_open, ignore_col = keypose[7] > 0.5, keypose[8] > 0.5

    q0 = d.qpos[rb.arm_qadr]
    q_goal, pe, re, ok_goal = ik_best(rb, pos, quat, q0, cfg)
    approach = geo.quat_rotate(quat, jnp.array([0.0, 0.0, 1.0]))
    pre = pos - cfg.pre_pose_dist * approach
    q_pre, _, _, ok_pre = ik_best(rb, pre, quat, q_goal, cfg)
    ok_pre = ok_pre | ignore_col
    ok = finite & ok_goal & ok_pre
    reason = jnp.where(~finite, BAD_INPUT, jnp.where(~ok_goal, UNREACHABLE, jnp.where(~ok_pre, PRE_POSE_UNREACHABLE, OK)))
    q_goal = jnp.where(ok, q_goal, q0)

    # Via tables of the two path segments (see the module docstring).
    p_now, r_now = robot.fk(q0, rb.base_pos)
    n = cfg.n_via + 1
    line_now = line_vias(rb, p_now, geo.mat_to_quat(r_now), pos, quat, q0, q_goal, cfg)
    line_pre = line_vias(rb, pre, quat, pos, quat, q_pre, q_goal, cfg)
    to_pre = line_vias(rb, p_now, geo.mat_to_quat(r_now), pre, quat, q0, q_pre, cfg, cfg.arc_height)
    vias_a = jnp.where(ignore_col, line_now, to_pre)
    vias_b = jnp.where(ignore_col, jnp.broadcast_to(q_goal, (n, 7)), line_pre)
    hold = jnp.broadcast_to(q0, (n, 7))
    vias_a, vias_b = jnp.where(ok, vias_a, hold), jnp.where(ok, vias_b, hold)

    fingers_now = d.ctrl[rb.arm_qadr.size:rb.arm_qadr.size + 2]
    n_arm = rb.arm_qadr.size

    def arm_ctrl(q):
        return d.ctrl.at[:n_arm].set(q).at[n_arm:n_arm + 2].set(fingers_now)

    # Phases 1-3 (segment a, segment b, settle) follow a piecewise path; phase 4 is the
    # gripper. Before it, release before opening, or attach before closing when an object is
    # between the fingers and nothing is attached yet. All phases run in one scan, so the
    # compiled program holds a single physics loop (each copy of mjx.step costs compile time).
    t_move, t_app, t_arm = cfg.move_steps, cfg.approach_steps, cfg.arm_steps
    finger_target = jnp.where(grip_open, robot.FINGER_MAX, 0.0)
    ctrl_grip = d.ctrl.at[:n_arm].set(q_goal).at[n_arm:n_arm + 2].set(finger_target)

    def path(k):
        qa = _along(vias_a, _smooth((k + 1) / t_move))
        qb = _along(vias_b, _smooth((k + 1 - t_move) / t_app))
        return arm_ctrl(jnp.where(k < t_move, qa, qb))

    def regrasp(d):
        holding = attached(d, rb)
        new_grasp = jnp.where(grip_open, -1, jnp.where(holding >= 0, holding, grasp_candidate(d, rb)))
        return jax.lax.cond(new_grasp != holding, lambda d: set_grasp(d, rb, new_grasp), lambda d: d, d)

    def body(d, k):
        if disturb is not None:
            d = disturb(d, k)
        d = jax.lax.cond(k == t_arm, regrasp, lambda d: d, d)
        d = d.replace(ctrl=jnp.where(k < t_arm, path(k), ctrl_grip))
        return physics_step(m, d, rb)

    d, frames = _run_steps(d, body, cfg.total_steps, cfg, observe)  # frames None unless recording
    info = ExecInfo(ok=ok, reason=reason.astype(jnp.int32), pos_err=pe, rot_err=re,
                    grasped=attached(d, rb), frames=frames)
    return d, info
