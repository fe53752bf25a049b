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

The grasp state (which object is welded, with what relative pose) is part of the simulation
state, so it lives in `d`: `eq_active` says which weld is on and `d.userdata` holds each
graspable object's weld data (mjNEQDATA numbers a weld, MuJoCo's eq_data layout), which
`physics_step` copies into the model before stepping. Everything is written for one
environment; vmap it.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cpjax import geometry as geo
from cpjax.sim import robot

# Failure reasons reported in ExecInfo.reason.
OK, UNREACHABLE, PRE_POSE_UNREACHABLE, BAD_INPUT = 0, 1, 2, 3
REASONS = {OK: "ok", UNREACHABLE: "pose unreachable (IK did not converge within tolerance)",
           PRE_POSE_UNREACHABLE: "pre-pose unreachable (IK did not converge within tolerance)",
           BAD_INPUT: "keypose has non-finite values"}
# mjNEQDATA numbers a weld: anchor1 (3), anchor2 (3), relpose quat (4), torquescale (1), spare.
EQ_SIZE = mujoco.mjNEQDATA


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """Executor timing (in physics substeps) and IK settings. Static."""

    move_steps: int = 60
    approach_steps: int = 30
    settle_steps: int = 10
    gripper_steps: int = 25
    pre_pose_dist: float = 0.08
    ik_iters: int = 40
    ik_damping: float = 0.03
    pos_tol: float = 0.01  # m
    rot_tol: float = 0.1  # rad
    record_every: int = 0  # > 0: call `observe` every that many substeps
    n_via: int = 6  # straight-line moves pass through this many IK via points
    arc_height: float = 0.06  # free moves to a pre-pose bow up by this much mid-way (m)
    via_iters: int = 12  # IK iterations a via point (warm-started from the previous one)

    @property
    def arm_steps(self) -> int:
        return self.move_steps + self.approach_steps + self.settle_steps

    @property
    def total_steps(self) -> int:
        return self.arm_steps + self.gripper_steps


class Robot(NamedTuple):
    """Static indices of the arm in a world (see scene.World); NumPy, so usable under jit."""

    arm_qadr: np.ndarray
    arm_dofadr: np.ndarray
    finger_qadr: np.ndarray
    hand_body: int
    graspable: np.ndarray
    weld_ids: np.ndarray
    base_pos: np.ndarray


def robot_of(m: mjx.Model) -> Robot:
    """The arm's static indices, looked up by name in a model built by scene.build_world.

    Graspable objects are the bodies with a weld named "grasp_<body>".
    """
    ids = lambda kind, names: [mjx.name2id(m, kind, n) for n in names]  # noqa: E731
    jnt = ids(mujoco.mjtObj.mjOBJ_JOINT, [f"joint{i + 1}" for i in range(robot.N_ARM)])
    fng = ids(mujoco.mjtObj.mjOBJ_JOINT, ["finger_left", "finger_right"])
    welds = [i for i in range(m.neq) if (mjx.id2name(m, mujoco.mjtObj.mjOBJ_EQUALITY, i) or "").startswith("grasp_")]
    return Robot(
        arm_qadr=np.asarray(m.jnt_qposadr)[jnt].astype(np.int32),
        arm_dofadr=np.asarray(m.jnt_dofadr)[jnt].astype(np.int32),
        finger_qadr=np.asarray(m.jnt_qposadr)[fng].astype(np.int32),
        hand_body=mjx.name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand"),
        graspable=np.asarray(m.eq_obj2id)[welds].astype(np.int32),
        weld_ids=np.asarray(welds, np.int32),
        base_pos=np.asarray(robot.BASE_POS, np.float32),
    )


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


# --- inverse kinematics ------------------------------------------------------------------------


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


def _along(vias: jax.Array, s: jax.Array) -> jax.Array:
    """Piecewise-linear joint path through via rows at parameter s in [0, 1]."""
    n = vias.shape[0] - 1
    x = jnp.clip(s, 0.0, 1.0) * n
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, n - 1)
    return vias[i] + (x - i) * (vias[i + 1] - vias[i])


# --- physics -----------------------------------------------------------------------------------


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


def _smooth(s: jax.Array) -> jax.Array:
    """Quintic ease-in-out on [0, 1]: zero velocity and acceleration at both ends."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _weld_data(d: mjx.Data, hand: int, body: int) -> jax.Array:
    """MuJoCo weld eq_data that holds `body` at its current pose relative to `hand`."""
    rel_pos = d.xmat[hand].T @ (d.xpos[body] - d.xpos[hand])
    rel_quat = geo.quat_mul(geo.quat_conj(d.xquat[hand]), d.xquat[body])
    wd = jnp.concatenate([jnp.zeros(3), rel_pos, rel_quat, jnp.ones(1)])
    return jnp.pad(wd, (0, EQ_SIZE - wd.shape[0]))


def grasp_candidate(d: mjx.Data, rb: Robot) -> jax.Array:
    """Index (into rb.graspable) of the object between the fingers, -1 if none.

    "Between the fingers" is a box in the hand frame around the finger pads:
    |x| < 3 cm, |y| < 4.5 cm, z within 3.5 cm of the tool centre point.
    """
    if not len(rb.graspable):
        return jnp.int32(-1)
    local = (d.xpos[rb.graspable] - d.xpos[rb.hand_body]) @ d.xmat[rb.hand_body]  # [G, 3]
    inside = (jnp.abs(local[:, 0]) < 0.03) & (jnp.abs(local[:, 1]) < 0.045) & (
        jnp.abs(local[:, 2] - robot.TCP_D) < 0.035)
    dist = jnp.linalg.norm(local - jnp.array([0.0, 0.0, robot.TCP_D]), axis=-1)
    i = jnp.argmin(jnp.where(inside, dist, jnp.inf))
    return jnp.where(jnp.any(inside), i, -1).astype(jnp.int32)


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


def _run_steps(d, body, n_steps, cfg, observe):
    """From d, run `body(d, k) -> d` for substeps k = 0..n_steps-1; record `observe` if asked."""
    rec = cfg.record_every if observe is not None else 0
    step = lambda d, k: (body(d, k), None)  # noqa: E731

    if rec <= 0:
        d, _ = jax.lax.scan(step, d, jnp.arange(n_steps))
        return d, None
    for n in (cfg.arm_steps, cfg.gripper_steps):
        assert n % rec == 0, f"phase length {n} must be a multiple of record_every={rec}"

    def chunk(d, ks):
        d, _ = jax.lax.scan(step, d, ks)
        return d, observe(d)

    return jax.lax.scan(chunk, d, jnp.arange(n_steps).reshape(-1, rec))


def execute(m: mjx.Model, d: mjx.Data, keypose: jax.Array, rb: Robot | None = None,
            cfg: ControlConfig = ControlConfig(),
            observe: Callable[[mjx.Data], object] | None = None):
    """Move to one keypose and apply its gripper command. Returns (d, ExecInfo).

    keypose: (9,) = translation (3), quaternion wxyz (4), gripper_open (1), ignore_collision (1).
    An unreachable pose (IK residual over tolerance) or a non-finite keypose leaves the arm
    where it is (the substeps still run, holding position) and reports the reason; nothing
    becomes NaN. `observe(d)` (optional) is called every cfg.record_every substeps and its
    outputs are stacked in info.frames (e.g. wrist-camera frames along the motion).
    `rb` defaults to robot_of(m); pass it to skip the name look-ups when tracing.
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
        d = jax.lax.cond(k == t_arm, regrasp, lambda d: d, d)
        d = d.replace(ctrl=jnp.where(k < t_arm, path(k), ctrl_grip))
        return physics_step(m, d, rb)

    d, frames = _run_steps(d, body, cfg.total_steps, cfg, observe)  # frames None unless recording
    info = ExecInfo(ok=ok, reason=reason.astype(jnp.int32), pos_err=pe, rot_err=re,
                    grasped=attached(d, rb), frames=frames)
    return d, info


def tcp_pose(d: mjx.Data, rb: Robot) -> tuple[jax.Array, jax.Array]:
    """Tool centre point (position (3,), quaternion (4,)) from the arm joints in d."""
    p, r = robot.fk(d.qpos[rb.arm_qadr], rb.base_pos)
    return p, geo.mat_to_quat(r)
