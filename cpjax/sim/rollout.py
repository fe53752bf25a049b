"""Batched episodes: reset, one keyframe step, and expert demonstrations (vmap over envs).

Everything here is written for one environment and vmapped late. The world's MJX model is
closed over as a constant (XLA folds the static model into the program; passing it as an
argument was 40x slower on the CPU, see DESIGN.md), and the per-env fields an episode changes
(fixed bodies' positions) are swapped in with `Model.replace`.

A demonstration records, before each keyframe k: the four cameras' RGB-D and parameters,
proprioception (gripper open, the two finger widths, k, the hand's pose) and the action
(keyframe k); and along every executed motion, every `record_every` substeps, either the
wrist camera's frames with the end-effector's 3D position (`WristFrames`, sim.record_wrist)
or all four cameras' RGB-D, parameters, proprioception and the end-effector's position
(`MotionFrames`, sim.record_all): what the dynamic virtual camera renders from
(`cpjax.render.egocentric`) and what RVT-2's demo augmentation trains on (an intermediate
observation labelled with the keyframe its motion heads to, `train.data.load_motion_samples`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cpjax.errors import BadInput
from cpjax.schema import CAMERA_NAMES, Observation, Proprio, pack_proprio
from cpjax.sim import control, displace as displacelib, grasp, perturb, raycast, robot, scene
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import base


class EnvState(NamedTuple):
    """One environment between keyframes."""

    d: mjx.Data
    ep: base.Episode
    k: jax.Array  # int32, keyframes executed so far
    failed: jax.Array  # bool, an action failed (unreachable pose, bad input)
    reason: jax.Array  # int32, the first failure's control.REASONS code


class WristFrames(NamedTuple):
    """Wrist-camera frames along a motion, [T, ...]."""

    rgb: jax.Array  # uint8 [T, H, W, 3]
    depth: jax.Array  # float32 [T, H, W]
    cam2world: jax.Array  # [T, 4, 4]
    ee_pos: jax.Array  # [T, 3] tool centre point, world frame


class MotionFrames(NamedTuple):
    """Every camera along a motion, [T, ...]: the `Observation` of each recorded substep (the
    four cameras in CAMERA_NAMES order, proprioception with the keyframe index k of the motion)
    and the tool centre point's world position."""

    rgb: jax.Array  # uint8 [T, 4, H, W, 3]
    depth: jax.Array  # float32 [T, 4, H, W]
    intrinsics: jax.Array  # [T, 4, 3, 3]
    cam2world: jax.Array  # [T, 4, 4, 4]
    proprio: jax.Array  # [T, PROPRIO_SIZE]
    ee_pos: jax.Array  # [T, 3]


def env_model(world: scene.World, ep: base.Episode) -> mjx.Model:
    """The world's model with this episode's per-env fields (and its evaluation setting's)."""
    m = world.mjx_model.replace(body_pos=ep.body_pos)
    f = ep.scene
    if f is None:
        return m
    return m.replace(cam_pos=f.cam_pos, cam_quat=f.cam_quat, geom_friction=f.geom_friction, body_mass=f.body_mass,
                     body_inertia=f.body_inertia, geom_size=f.geom_size, geom_pos=f.geom_pos, geom_rbound=f.geom_rbound)


def look(ep: base.Episode) -> raycast.Look | None:
    """The render's `Look` of an episode: its setting's, or None (the model's)."""
    return None if ep.scene is None else ep.scene.look


def geom_size(ep: base.Episode) -> jax.Array | None:
    """The render's geom sizes of an episode: its setting's (distractors), or None (the model's)."""
    return None if ep.scene is None else ep.scene.geom_size


def reset(world: scene.World, task: base.Task, key: jax.Array, variation: jax.Array,
          strengths: jax.Array | None = None, displace: jax.Array | None = None) -> EnvState:
    """Sample an episode and settle it: arm at home, gripper open, objects placed. strengths:
    COLOSSEUM's factors' (`cpjax.sim.perturb`, float32 [len(FACTOR_NAMES)], e.g.
    `Setting.strengths(task)`), drawn from fold_in(key, PERTURB_SALT) after the task's own
    sampling, which they leave as it is; None: no factor, and none traced. displace: the
    episode's mid-motion displacement (`cpjax.sim.displace`, an int32 setting code, drawn from
    fold_in(key, DISPLACE_SALT)); None: none, and none traced."""
    qpos, ep = task.sample(world, key, variation)
    if strengths is not None:
        ep, qpos = perturb.apply(world, task, ep, jax.random.fold_in(key, perturb.PERTURB_SALT), strengths, qpos)
    if displace is not None:
        ep = ep._replace(displace=displacelib.sample(world, task, jax.random.fold_in(key, displacelib.DISPLACE_SALT),
                                                     displace, qpos))
    m = env_model(world, ep)
    d = mjx.make_data(world.mjx_model, impl="jax")
    ctrl = jnp.zeros(world.mj_model.nu).at[:7].set(qpos[world.arm_qadr]).at[7:9].set(qpos[world.finger_qadr])
    d = d.replace(qpos=qpos, ctrl=ctrl)
    d = grasp.forward(m, d)
    return EnvState(d, ep, jnp.int32(0), jnp.bool_(False), jnp.int32(control.OK))


def _proprio(world: scene.World, d: mjx.Data, k: jax.Array) -> jax.Array:
    fingers = d.qpos[world.finger_qadr]
    n_arm = len(world.arm_qadr)
    grip_open = (d.ctrl[n_arm] > 0.5 * 0.04).astype(jnp.float32)
    hand_pos, hand_quat = robot.tcp_pose(d, robot.robot_of(world.mjx_model))
    return pack_proprio(Proprio(grip_open[None], fingers, k.astype(jnp.float32)[None], hand_pos, hand_quat))


def observe(world: scene.World, st: EnvState, cfg: SimConfig) -> Observation:
    """Render the four cameras and read proprioception."""
    d = st.d
    proprio = _proprio(world, d, st.k)
    if cfg.render:
        fr = raycast.render(world, d, st.ep.geom_rgba, shadows=cfg.shadows, look=look(st.ep), geom_size=geom_size(st.ep))
        return Observation(fr.rgb, fr.depth, fr.K, fr.cam2world, proprio)
    k, c2w = raycast.camera_poses(world, d)
    s = world.cfg.image_size
    return Observation(jnp.zeros((4, s, s, 3), jnp.uint8), jnp.zeros((4, s, s)), k, c2w, proprio)


def _motion_observer(world: scene.World, st: EnvState, rb: robot.Robot, cfg: SimConfig):
    """What `control.execute` records every record_every substeps: MotionFrames (record_all),
    WristFrames (record_wrist) or nothing."""
    if cfg.control.record_every <= 0 or not (cfg.record_all or cfg.record_wrist):
        return None
    m = env_model(world, st.ep)
    # A step integrates qpos after computing the poses (xpos, geom_xpos, cam_xpos) the render
    # reads, so those lag qpos by one substep, while tcp_pose reads qpos: recompute the poses
    # and cameras from qpos first (mjx.kinematics, mjx.camlight), so the images and the
    # end-effector are of one instant (on a fast motion a substep moves the hand about 1 cm).
    wrist = (CAMERA_NAMES.index("wrist"),)

    def obs(d):
        d = mjx.camlight(m, mjx.kinematics(m, d))
        if cfg.record_all:
            fr = raycast.render(world, d, st.ep.geom_rgba, shadows=cfg.shadows, stride=cfg.record_stride, look=look(st.ep),
                                geom_size=geom_size(st.ep))
            return MotionFrames(fr.rgb, fr.depth, fr.K, fr.cam2world, _proprio(world, d, st.k), robot.tcp_pose(d, rb)[0])
        fr = raycast.render(world, d, st.ep.geom_rgba, cams=wrist, shadows=cfg.shadows, look=look(st.ep), geom_size=geom_size(st.ep))
        return WristFrames(fr.rgb[0], fr.depth[0], fr.cam2world[0], robot.tcp_pose(d, rb)[0])

    return obs


def step(world: scene.World, task: base.Task, st: EnvState, action: jax.Array, cfg: SimConfig):
    """Execute one keypose action (9,). Returns (state, ExecInfo)."""
    m = env_model(world, st.ep)
    rb = robot.robot_of(world.mjx_model)
    disturb, fires = displacelib.motion(world, st.ep.displace, st.d, rb, cfg.control)
    d, info = control.execute(m, st.d, action, rb, cfg.control, _motion_observer(world, st, rb, cfg), disturb)
    ep = task.update(world, d, st.ep)
    if st.ep.displace is not None:
        ep = ep._replace(displace=displacelib.after(st.ep.displace, fires))
    failed = st.failed | ~info.ok
    reason = jnp.where(st.failed, st.reason, info.reason)
    return EnvState(d, ep, st.k + 1, failed, reason), info


class Demo(NamedTuple):
    """One expert demonstration (leading axes: K keyframes, then T recorded substeps)."""

    obs: Observation  # [K, ...]
    action: jax.Array  # [K, 9]
    n_keyframes: jax.Array  # int32
    wrist: WristFrames | MotionFrames | None  # [K, T, ...] along each keyframe's motion
    success: jax.Array  # bool
    failed: jax.Array  # bool
    reason: jax.Array  # int32
    variation: jax.Array  # int32


def demo(world: scene.World, task: base.Task, key: jax.Array, variation: jax.Array, cfg: SimConfig,
         strengths: jax.Array | None = None) -> Demo:
    """Run the task's expert in one environment and record it (vmap this); strengths: the
    COLOSSEUM factors to run it under, as `reset` takes them (the expert reads the true
    state, so only the physical factors can change what it does)."""
    st = reset(world, task, key, variation, strengths)
    keyframes, n = task.expert(world, st.d, st.ep)

    def body(st, action):
        ob = observe(world, st, cfg)
        st, info = step(world, task, st, action, cfg)
        return st, (ob, info.frames)

    st, (obs, wrist) = jax.lax.scan(body, st, keyframes)
    ok = task.success(world, st.d, st.ep) & ~st.failed
    return Demo(obs, keyframes, n, wrist, ok, st.failed, st.reason, st.ep.variation)


class ReplanOut(NamedTuple):
    """One closed-loop expert episode (`replan_run`)."""

    success: jax.Array  # bool
    steps: jax.Array  # int32 keyframes executed until success (all of them if it never did)
    failed: jax.Array  # bool: an action failed
    displaced: jax.Array  # bool: the episode's displacement happened (False without one)


def replan_run(world: scene.World, task: base.Task, key: jax.Array, variation: jax.Array, cfg: SimConfig,
               max_steps: int, displace: jax.Array | None = None, strengths: jax.Array | None = None) -> ReplanOut:
    """The task's expert in the loop, as a policy is evaluated: before every keyframe it plans
    the next keypose from the true state (`task.replan`), for at most max_steps keyframes,
    ending at the first success (vmap this). displace, strengths: as `reset` takes them."""
    if getattr(task, "replan", None) is None:
        raise BadInput(f"task {task.name} has no re-planning expert (Task.replan)")
    st = reset(world, task, key, variation, strengths, displace)

    def body(c, _):
        st, done, succ, n = c
        new, _ = step(world, task, st, task.replan(world, st.d, st.ep), cfg)
        ok = task.success(world, new.d, new.ep)
        st = jax.tree.map(lambda a, b: jnp.where(done, b, a), new, st)
        n = n + (~done).astype(jnp.int32)
        succ = succ | (ok & ~done)
        return (st, done | ok | new.failed, succ, n), None

    (st, _, succ, n), _ = jax.lax.scan(body, (st, jnp.bool_(False), jnp.bool_(False), jnp.int32(0)), None, length=max_steps)
    displaced = jnp.bool_(False) if st.ep.displace is None else st.ep.displace.done
    return ReplanOut(succ, n, st.failed, displaced)


def batched(fn, vectorise: bool | None = None):
    """Map a one-environment function over a leading batch axis: vmap on accelerators,
    `lax.map` (a loop) on the CPU, where XLA runs vmapped MJX far slower than a loop over
    environments (measured: 6-block scene, 4 envs, 227 s vmapped vs about 4 s looped).
    vectorise: True or False forces vmap or the loop (tests run both paths on the CPU)."""
    if vectorise is None:
        vectorise = jax.default_backend() != "cpu"
    if not vectorise:
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)
    return jax.vmap(fn)


@functools.lru_cache(maxsize=None)
def demo_fn(world: scene.World, task: base.Task, cfg: SimConfig, setting: perturb.Setting | None = None):
    """Jitted, batched `demo`: (keys [B, 2], variations [B]) -> Demo with leading axis B."""
    s = None if setting is None else setting.strengths(task)
    return jax.jit(batched(lambda k, v: demo(world, task, k, v, cfg, s)))


def video_frames(world: scene.World, task: base.Task, st: EnvState, every: int = 5, shadows: bool = False,
                 max_steps: int | None = None):
    """Front and wrist frames (T, 2, H, W, 3) of the expert's episode from state `st`, one
    every `every` substeps, and whether it succeeded. max_steps: the expert re-plans every
    keyframe from the true state (`task.replan`, as `replan_run`), for at most that many, up to
    its success (what a displaced episode needs); None: the expert's plan from `st`.
    Host-side convenience for the CLI."""
    cams = (CAMERA_NAMES.index("front"), CAMERA_NAMES.index("wrist"))
    ccfg = dataclasses.replace(control.ControlConfig(), record_every=every)
    rb = robot.robot_of(world.mjx_model)

    def act(st, action):
        m = env_model(world, st.ep)
        obs = lambda d: raycast.render(world, d, st.ep.geom_rgba, cams=cams, shadows=shadows, look=look(st.ep),  # noqa: E731
                                       geom_size=geom_size(st.ep)).rgb
        disturb, fires = displacelib.motion(world, st.ep.displace, st.d, rb, ccfg)
        d, info = control.execute(m, st.d, action, rb, ccfg, obs, disturb)
        ep = task.update(world, d, st.ep)
        if st.ep.displace is not None:
            ep = ep._replace(displace=displacelib.after(st.ep.displace, fires))
        return EnvState(d, ep, st.k + 1, st.failed | ~info.ok, st.reason), info.frames

    @jax.jit
    def run(st):
        if max_steps is None:
            keyframes, n = task.expert(world, st.d, st.ep)
            st, frames = jax.lax.scan(act, st, keyframes)
            return frames, n, task.success(world, st.d, st.ep) & ~st.failed

        def body(c, _):
            st, done, n = c
            new, frames = act(st, task.replan(world, st.d, st.ep))
            ok = task.success(world, new.d, new.ep)
            st = jax.tree.map(lambda a, b: jnp.where(done, b, a), new, st)
            n = n + (~done).astype(jnp.int32)
            return (st, done | ok | new.failed, n), frames

        (st, _, n), frames = jax.lax.scan(body, (st, jnp.bool_(False), jnp.int32(0)), None, length=max_steps)
        return frames, n, task.success(world, st.d, st.ep) & ~st.failed

    frames, n, ok = run(st)
    frames = np.asarray(frames)[: int(n)]  # the padding keyframes repeat the last (or held the state): not shown
    return frames.reshape((-1,) + frames.shape[2:]), bool(ok)


def sample_episode(task: base.Task, seed: int, variation: int | None = None, setting: perturb.Setting | None = None,
                   displace: str | None = None, perturbable: bool = False):
    """One sampled, settled episode for the command lines: (world, state, variation). The
    variation defaults to one drawn from the seed; BadInput if it is out of range. setting:
    an evaluation setting (`cpjax.sim.perturb`) to sample it under; displace: a mid-motion
    displacement of `cpjax.sim.displace` (refused in one line where the task lacks it). With a
    setting, or perturbable, the world is `perturb.world`'s (with the distractor slots)."""
    if variation is None:
        variation = int(jax.random.randint(jax.random.PRNGKey(seed + 7919), (), 0, task.n_variations))
    try:
        task.check_variation(variation)
    except ValueError as e:
        raise BadInput(str(e)) from None
    world = task.world() if setting is None and not perturbable else perturb.world(task)
    s = None if setting is None else setting.strengths(task)
    dp = None if displace is None else jnp.int32(displacelib.check(task, displace))
    st = jax.jit(lambda k, v, s, dp: reset(world, task, k, v, s, dp))(jax.random.PRNGKey(seed), jnp.int32(variation), s, dp)
    return world, st, variation
