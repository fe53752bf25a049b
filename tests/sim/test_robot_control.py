"""Kinematics against MuJoCo C, IK round trips, and the keypose executor on the CPU."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cpjax import geometry as geo
from cpjax.sim import control, ik, robot, scene
from cpjax.sim.tasks import base

BLOCK = (f'<body name="block" pos="0.2 0.05 {scene.TABLE_Z + 0.025}"><freejoint/>'
         f'<geom type="box" size="0.025 0.025 0.025" mass="0.05" {scene.OBJECT_CONTACT}/></body>')


@pytest.fixture(scope="module")
def world():
    return scene.build_world(BLOCK, ["block"])


@pytest.fixture(scope="module")
def rb(world):
    return robot.robot_of(world.mjx_model)


@pytest.fixture(scope="module")
def ik_fn(rb):
    return jax.jit(lambda p, q, s: ik.ik_best(rb, p, q, s, control.ControlConfig()))


@pytest.fixture(scope="module")
def exec_fn(world, rb):
    return jax.jit(lambda d, k: control.execute(world.mjx_model, d, k, rb))


@pytest.fixture(scope="module")
def d0(world):
    m = world.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = world.home_qpos
    d.ctrl[:7], d.ctrl[7:9] = robot.Q_HOME, robot.FINGER_MAX
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d, impl="jax")


def test_model_has_published_joint_limits(world):
    # The Panda's FCI limits must be what the compiled model enforces.
    m = world.mj_model
    for i in range(7):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i + 1}")
        np.testing.assert_allclose(m.jnt_range[jid], [robot.Q_MIN[i], robot.Q_MAX[i]], atol=1e-6)
    for s in ("left", "right"):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")
        np.testing.assert_allclose(m.jnt_range[jid], [0.0, 0.04])


def test_fk_matches_mujoco_c(world):
    # Our pure-JAX chain and MuJoCo's compiled model are independent computations of the same
    # DH parameters: the TCP site and every link frame must agree to float32 precision.
    m = world.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    fk = jax.jit(lambda q: robot.fk_frames(q, jnp.asarray(robot.BASE_POS)))
    for _ in range(25):
        q = rng.uniform(robot.Q_MIN, robot.Q_MAX).astype(np.float32)
        d.qpos[world.arm_qadr] = q
        mujoco.mj_forward(m, d)
        fr = fk(q)
        np.testing.assert_allclose(fr.pos[-1], d.site_xpos[world.tcp_site], atol=2e-5)
        np.testing.assert_allclose(fr.rot[-1], d.site_xmat[world.tcp_site].reshape(3, 3), atol=2e-5)
        for i in range(7):
            bid = world.body(f"link{i + 1}")
            np.testing.assert_allclose(fr.pos[i], d.xpos[bid], atol=2e-5)
            np.testing.assert_allclose(fr.rot[i], d.xmat[bid].reshape(3, 3), atol=2e-5)


def test_ik_round_trip(ik_fn):
    # Poses made by FK from random in-limit joints are reachable by construction, so IK must
    # get back to the same tool pose (not necessarily the same joints: the arm is redundant).
    rng = np.random.default_rng(1)
    base_pos = jnp.asarray(robot.BASE_POS)
    hits = 0
    for _ in range(10):
        q_true = np.clip(robot.Q_HOME + rng.normal(0, 0.4, 7), robot.Q_MIN, robot.Q_MAX).astype(np.float32)
        p, r = robot.fk(q_true, base_pos)
        q, pe, re, good = ik_fn(p, geo.mat_to_quat(r), jnp.asarray(robot.Q_HOME))
        p2, r2 = robot.fk(q, base_pos)
        if bool(good):
            hits += 1
            assert float(jnp.linalg.norm(p2 - p)) < 1e-3
            assert float(geo.quat_angle(geo.mat_to_quat(r2), geo.mat_to_quat(r))) < 1e-2
        assert np.all(np.asarray(q) >= robot.Q_MIN - 1e-6) and np.all(np.asarray(q) <= robot.Q_MAX + 1e-6)
    assert hits >= 9  # perturbations of 0.4 rad around home stay in one IK basin


def test_execute_grasp_lift_release(world, exec_fn, d0):
    down = base.top_down_quat(0.0)
    z = scene.TABLE_Z + 0.025
    blk = world.body("block")
    d, info = exec_fn(d0, base.keypose([0.2, 0.05, z], down, 0.0, 0.0))  # approach, close
    assert bool(info.ok) and int(info.grasped) == 0
    np.testing.assert_allclose(d.site_xpos[world.tcp_site], [0.2, 0.05, z], atol=5e-3)
    d, info = exec_fn(d, base.keypose([0.1, -0.1, z + 0.15], down, 0.0, 1.0))  # carry
    assert int(info.grasped) == 0
    # The welded block rides along: it is 15 cm up and 14 cm across, within a centimetre.
    np.testing.assert_allclose(d.xpos[blk], [0.1, -0.1, z + 0.15], atol=0.012)
    d, info = exec_fn(d, base.keypose([0.1, -0.1, z + 0.002], down, 1.0, 0.0))  # put down, open
    assert int(info.grasped) == -1
    d, info = exec_fn(d, base.keypose([0.1, -0.1, z + 0.15], down, 1.0, 1.0))  # leave
    np.testing.assert_allclose(d.xpos[blk], [0.1, -0.1, z], atol=0.012)  # it stayed on the table


@pytest.mark.parametrize("bad", ["far", "nan"])
def test_unreachable_or_nan_pose_fails_cleanly(world, exec_fn, d0, bad):
    kp = base.keypose([2.0, 0.0, 0.8], base.top_down_quat(0.0), 1.0, 0.0)
    if bad == "nan":
        kp = kp.at[1].set(jnp.nan)
    d, info = exec_fn(d0, kp)
    assert not bool(info.ok)
    assert int(info.reason) == (control.UNREACHABLE if bad == "far" else control.BAD_INPUT)
    assert control.REASONS[int(info.reason)]
    assert np.isfinite(np.asarray(d.qpos)).all() and np.isfinite(np.asarray(d.qvel)).all()
    # The arm held still instead of chasing the pose.
    np.testing.assert_allclose(d.qpos[world.arm_qadr], d0.qpos[world.arm_qadr], atol=2e-2)


def test_execute_compiles_once(exec_fn, d0):
    # The first call compiles the executor (or finds it compiled by an earlier test); another
    # keypose of the same shapes compiles nothing more.
    exec_fn(d0, base.keypose([0.2, 0.0, 1.0], base.top_down_quat(0.3), 1.0, 1.0))
    assert exec_fn._cache_size() == 1
    exec_fn(d0, base.keypose([0.3, 0.1, 0.9], base.top_down_quat(-0.2), 0.0, 0.0))
    assert exec_fn._cache_size() == 1


def test_chunked_substeps_are_the_flat_scans_physics(world, exec_fn, d0, monkeypatch):
    # The executor scans its substeps in chunks of control.CHUNK (XLA's CPU backend runs one
    # flat scan of them many times slower: benchmarks/executor_chunks.py). The chunks change
    # the loop, not the physics: one chunk a phase (the flat scan) gives the same state to
    # float32 rounding (XLA fuses the two loops' bodies differently). Measured after this
    # keypose: qpos 2.4e-7 and qvel 8.4e-5 apart at most, where one substep more (settle 11)
    # moves them 9.8e-4 and 4.1e-2.
    kp = base.keypose([0.2, 0.05, scene.TABLE_Z + 0.025], base.top_down_quat(0.0), 0.0, 0.0)
    chunked, _ = exec_fn(d0, kp)
    monkeypatch.setattr(control, "CHUNK", 1 << 30)  # gcd(phase, 2^30) = the phase: one chunk
    flat, _ = jax.jit(lambda d, k: control.execute(world.mjx_model, d, k, robot.robot_of(world.mjx_model)))(d0, kp)
    for name, atol in (("qpos", 1e-5), ("qvel", 1e-3), ("ctrl", 1e-5)):
        np.testing.assert_allclose(getattr(chunked, name), getattr(flat, name), rtol=0, atol=atol)


def test_grasp_candidate_takes_an_origin_first_then_a_part():
    """An object is between the fingers when its origin is in the finger box; where no origin
    is, when one of its collision geoms' centres is: a bar 6 cm from its body's origin (a
    resized ring's, held by one bar) is grasped, but an origin in the box wins over a part."""
    from cpjax.sim import grasp

    bar = (f'<body name="ring" pos="0.2 0.2 {scene.TABLE_Z + 0.01}"><freejoint/>'
           f'<geom type="box" pos="0 0.06 0" size="0.04 0.006 0.01" mass="0.05" {scene.OBJECT_CONTACT}/></body>')
    w = scene.build_world(BLOCK + bar, ["block", "ring"])
    m = w.mj_model
    rb = robot.robot_of(w.mjx_model)
    d = mujoco.MjData(m)
    d.qpos[:] = w.home_qpos
    mujoco.mj_forward(m, d)
    tcp, hand = d.site_xpos[w.tcp_site].copy(), d.xmat[w.hand_body].reshape(3, 3).copy()

    def put(body, pos):
        adr = m.jnt_qposadr[m.body_jntadr[w.body(body)]]
        d.qpos[adr:adr + 3] = pos
        d.qpos[adr + 3:adr + 7] = np.asarray(geo.mat_to_quat(jnp.asarray(hand)))

    pick = jax.jit(lambda dx: grasp.grasp_candidate(dx, rb))

    def candidate():
        mujoco.mj_forward(m, d)
        return int(pick(mjx.put_data(m, d, impl="jax")))

    far = np.array([0.3, -0.2, scene.TABLE_Z + 0.05])
    put("block", far)
    put("ring", tcp - hand @ np.array([0.0, 0.06, 0.0]))  # its bar at the fingers, its origin 6 cm off
    assert candidate() == 1
    put("block", tcp + hand @ np.array([0.0, 0.04, 0.0]))  # the block's origin in the box, 4 cm off
    assert candidate() == 0
    put("ring", far + np.array([0.0, 0.2, 0.0]))
    put("block", far)
    assert candidate() == -1
