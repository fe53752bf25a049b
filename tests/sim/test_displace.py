"""Objects displaced mid-motion (`cpjax.sim.displace`) on stack_two_blocks, and the
re-planning expert (`rollout.replan_run`): the body moves inside the triggering motion, not
before or after it, by a distance in range and onto a clear spot; an undisplaced episode
through the displacing program is the plain episode bit for bit; the expert re-planning from
the true state succeeds under each setting; settings a task does not declare are refused.

One compiled program (the closed-loop expert, 8 episodes of each setting as its input) serves
the expert's checks (the 100-episode figures are benchmarks/displace_expert.py's); the
trajectory test runs the executor alone on one motion.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from cpjax.errors import BadInput
from cpjax.sim import control, displace, grasp, robot, rollout, scene
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import base, get_task

TASK = get_task("stack_two_blocks")
WORLD = TASK.world()
CFG = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)
EPISODES = 8  # a setting
MAX_STEPS = 10


def _keys(n, seed=0):
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(n))


@pytest.fixture(scope="module")
def runs():
    """The re-planning expert on the same 8 episodes undisplaced, target- and base-displaced,
    in one program (the setting is its input), and once more without any displacement traced."""
    fn = jax.jit(rollout.batched(lambda k, s: rollout.replan_run(WORLD, TASK, k, jnp.int32(0), CFG, MAX_STEPS, s)))
    keys = jnp.tile(_keys(EPISODES), (3, 1))
    codes = jnp.repeat(jnp.array([displace.NONE, displace.code("target"), displace.code("base")], jnp.int32), EPISODES)
    out = jax.tree.map(lambda x: np.asarray(x).reshape(3, EPISODES), fn(keys, codes))
    plain = jax.jit(rollout.batched(lambda k: rollout.replan_run(WORLD, TASK, k, jnp.int32(0), CFG, MAX_STEPS)))(_keys(EPISODES))
    return out, jax.tree.map(np.asarray, plain)


def test_expert_replans_through_each_displacement(runs):
    out, _ = runs
    for i, name in enumerate(("none", "target", "base")):
        assert out.success[i].all(), (name, out.success[i], out.steps[i])
        assert not out.failed[i].any()
    assert not out.displaced[0].any() and out.displaced[1:].all()
    # Undisplaced: grasp, lift, place. Target: the approach closes on nothing, so open above the
    # block's new place and grasp again (+2). Base: the yellow block is released where the base
    # was, so grasp, lift and place it again (+3).
    assert (out.steps[0] == 3).all()
    assert np.median(out.steps[1]) == 5 and np.median(out.steps[2]) == 6


def test_undisplaced_episode_through_the_displacing_program_is_the_plain_one(runs):
    out, plain = runs
    for a, b in zip(jax.tree.leaves(plain), (out.success[0], out.steps[0], out.failed[0], out.displaced[0])):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def first_motions():
    """The first keyframe (the approach and grasp of the yellow block) of one episode under
    each setting, the executor recording the yellow and orange blocks' positions every 5
    substeps, with the displacement's hook."""
    rb = robot.robot_of(WORLD.mjx_model)
    ccfg = dataclasses.replace(CFG.control, record_every=5)
    t, b = WORLD.body("top"), WORLD.body("base")

    def one(key, code):
        st = rollout.reset(WORLD, TASK, key, jnp.int32(0), None, code)
        kf, _ = TASK.expert(WORLD, st.d, st.ep)
        disturb, fires = displace.motion(WORLD, st.ep.displace, st.d, rb, ccfg)
        m = rollout.env_model(WORLD, st.ep)
        d, info = control.execute(m, st.d, kf[0], rb, ccfg, lambda d: (d.xpos[t], d.xpos[b]), disturb)
        return st.d.xpos[t], info.frames, fires, displace.substep(st.ep.displace, ccfg), grasp.attached(d, rb)

    keys = _keys(4, seed=3)
    out = [jax.jit(rollout.batched(one))(keys, jnp.full(4, displace.code(s), jnp.int32)) for s in ("target", "base")]
    return jax.tree.map(np.asarray, out)


def test_target_moves_during_the_approach_not_before_or_after(first_motions):
    """The yellow block stays put until the hook's substep, has moved by DISTANCE on the table
    (same height) at the first recorded instant after it, and stays there to the motion's end;
    the hand, arriving where the block was, closes on nothing."""
    (start, (top, bottom), fires, at, held), _ = first_motions
    every = 5
    assert fires.all()
    for e in range(start.shape[0]):
        before = (np.arange(top.shape[1]) + 1) * every <= at[e]  # frame i is after substeps 0 .. 5 (i + 1) - 1
        assert before.any() and (~before).any()
        np.testing.assert_allclose(top[e, before], np.broadcast_to(start[e], top[e, before].shape), atol=2e-3)
        moved = top[e, ~before] - start[e]
        dist = np.linalg.norm(moved[:, :2], axis=-1)
        assert (dist > displace.DISTANCE[0] - 5e-3).all() and (dist < displace.DISTANCE[1] + 5e-3).all(), dist
        np.testing.assert_allclose(moved[:, 2], 0.0, atol=3e-3)
        np.testing.assert_allclose(top[e, -1], top[e, ~before][0], atol=3e-3)  # one jump, then at rest
        clear = np.linalg.norm(top[e, -1, :2] - bottom[e, -1, :2])
        assert clear > displace.CLEARANCE - 5e-3, clear
        (x0, x1), (y0, y1) = base.WORKSPACE
        assert x0 <= top[e, -1, 0] <= x1 and y0 <= top[e, -1, 1] <= y1
    assert (held == -1).all()  # the fingers closed on nothing


def test_base_setting_does_not_fire_on_the_approach(first_motions):
    """The base setting fires while the yellow block is carried: not on the first motion,
    where nothing is held, so the orange block stays where it is through it."""
    _, (start, (top, bottom), fires, _, held) = first_motions
    assert not fires.any()
    np.testing.assert_allclose(bottom, np.broadcast_to(bottom[:, :1], bottom.shape), atol=2e-3)
    assert (held == 0).all()  # the yellow block grasped, as undisplaced


def test_settings_a_task_does_not_declare_are_refused_in_one_line():
    assert displace.check(TASK, "target") == 1 and displace.check(TASK, None) == displace.NONE
    for task, setting, want in ((get_task("push_buttons"), "target", "declares no displacement"),
                                (get_task("stack_two_blocks_between_bottles"), "base", "declares no displacement"),
                                (TASK, "sideways", "unknown displacement 'sideways'; known: none, target, base")):
        with pytest.raises(BadInput, match=want) as e:
            displace.check(task, setting)
        assert "\n" not in str(e.value)


def test_a_fallen_bottle_fails_between_the_bottles():
    """The two blocks stacked in the gap succeed (the expert's own episodes are test_tasks');
    the same state with one bottle tipped over does not."""
    task = get_task("stack_two_blocks_between_bottles")
    world = task.world()
    st = jax.jit(lambda k: rollout.reset(world, task, k, jnp.int32(0)))(jax.random.PRNGKey(5))
    # Put the blocks where the expert leaves them (stacked in the gap), then tip bottle 0 over.
    q = st.d.qpos
    mid = st.ep.info.mid
    q = base.free_qpos(world, q, "base", mid, st.ep.info.axis_yaw)
    q = base.free_qpos(world, q, "top", mid + jnp.array([0.0, 0.0, 0.05]), st.ep.info.axis_yaw)
    standing = jax.jit(lambda q: task.success(world, mjx.kinematics(world.mjx_model, st.d.replace(qpos=q)), st.ep))
    assert bool(standing(q))
    adr = int(world.mj_model.jnt_qposadr[world.mj_model.body_jntadr[world.body("bottle0")]])
    tipped = q.at[adr + 3:adr + 7].set(jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]))  # 90 degrees about x
    tipped = tipped.at[adr + 2].set(scene.TABLE_Z + 0.03)
    assert not bool(standing(tipped))
