"""COLOSSEUM's perturbation factors (`cpjax.sim.perturb`): each changes what it names and
nothing else, within COLOSSEUM's ranges; at strength 0 the episode, its frames and its physics
are the unperturbed ones bit for bit; a factor that does not apply is refused, not skipped.

The factors are pure functions of a sampled `Episode`, so most checks run them on one
reach_and_drag episode (the task COLOSSEUM perturbs in every factor) without compiling
any physics; one test steps the physics under every factor at strength 0.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax.errors import BadInput
from cpjax.schema import CAMERA_NAMES
from cpjax.sim import perturb, raycast, rollout
from cpjax.sim.tasks import get_task

TASK = get_task("reach_and_drag")
WORLD = perturb.world(TASK)  # the settings' world: the task's with its distractor slots
PLAIN = TASK.world()
KEYS = [jax.random.PRNGKey(i) for i in range(8)]


@pytest.fixture(scope="module")
def episode():
    """One sampled (not settled) reach_and_drag episode with the model's scene fields."""
    _, ep = jax.jit(lambda k: TASK.sample(WORLD, k, jnp.int32(3)))(jax.random.PRNGKey(7))
    return ep._replace(scene=perturb.default_fields(WORLD))


_APPLY = jax.jit(lambda ep, k, s: perturb.apply(WORLD, TASK, ep, k, s)[0])  # one program: the strengths are its input


def apply(ep, key, factors, strength=1.0):
    return _APPLY(ep, key, perturb.Setting(tuple(factors), strength).strengths(TASK))


def changed(a, b):
    """The leaves of two Episodes that differ, by path, as {path: boolean mask of entries}."""
    out = {}
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        diff = np.asarray(x) != np.asarray(y)
        if diff.any():
            out[jax.tree_util.keystr(path)] = diff
    return out


def geoms_of(body):
    return set(np.flatnonzero(WORLD.mj_model.geom_bodyid == WORLD.body(body)).tolist())


def test_colour_factors_recolour_their_objects_only(episode):
    stick, cube, table = geoms_of("stick"), geoms_of("cube"), {WORLD.geom("table")}
    for factor, want in (("mo_colour", stick), ("ro_colour", cube), ("table_colour", table)):
        hits = set()
        for k in KEYS:
            ch = changed(apply(episode, k, [factor]), episode)
            assert set(ch) <= {".geom_rgba"}, (factor, set(ch))
            if ch:
                mask = ch[".geom_rgba"]
                assert not mask[:, 3].any(), "alpha is kept"
                hits |= set(np.flatnonzero(mask.any(1)).tolist())
        assert hits == want, (factor, hits, want)  # over 8 draws every target changed at least once
    # The table's colour is drawn per channel in [0.25, 1] (COLOSSEUM's color_range).
    rgb = np.stack([np.asarray(apply(episode, k, ["table_colour"]).geom_rgba[WORLD.geom("table"), :3]) for k in KEYS])
    assert rgb.min() >= perturb.TABLE_RGB[0] and rgb.max() <= perturb.TABLE_RGB[1]
    # An object's colour comes from the 20-colour palette.
    c = np.asarray(apply(episode, KEYS[0], ["mo_colour"]).geom_rgba[min(stick), :3])
    assert any(np.allclose(c, p[:3]) for p in perturb.base.COLOUR_RGBA)


def test_texture_and_light_factors_change_the_look_only(episode):
    walls = {WORLD.geom(w) for w in perturb.WALLS}
    for factor, want in (("mo_texture", geoms_of("stick")), ("ro_texture", geoms_of("cube")),
                         ("table_texture", {WORLD.geom("table")}), ("background_texture", walls)):
        for k in KEYS[:3]:
            ep = apply(episode, k, [factor])
            ch = changed(ep, episode)
            assert set(ch) <= {".scene.look.texture", ".scene.look.texture_scale", ".scene.look.texture_dark"}, (factor, set(ch))
            assert set(np.flatnonzero(ch[".scene.look.texture_scale"]).tolist()) == want, factor
            tex = np.asarray(ep.scene.look.texture)[sorted(want)]
            assert set(tex.tolist()) <= {perturb.scene.TEX_CHECKER, perturb.scene.TEX_STRIPES}
            if factor == "background_texture":  # one texture on all four walls
                assert len(set(np.asarray(ep.scene.look.texture_scale)[sorted(walls)].tolist())) == 1
    for k in KEYS:
        ep = apply(episode, k, ["light_colour"])
        assert set(changed(ep, episode)) == {".scene.look.light_diffuse"}
        d = np.asarray(ep.scene.look.light_diffuse)
        assert d.min() >= perturb.LIGHT_RGB[0] and d.max() <= perturb.LIGHT_RGB[1]
        assert np.all(d == d[:1])  # one colour for every light (COLOSSEUM's color_same)


def test_camera_pose_moves_the_three_fixed_cameras_within_range(episode):
    moved = [WORLD.cam_ids[CAMERA_NAMES.index(c)] for c in perturb.CAMERAS]
    wrist = WORLD.cam_ids[CAMERA_NAMES.index("wrist")]
    for k in KEYS:
        ep = apply(episode, k, ["camera_pose"])
        assert set(changed(ep, episode)) == {".scene.cam_pos", ".scene.cam_quat"}
        dpos = np.asarray(ep.scene.cam_pos - episode.scene.cam_pos)
        assert np.all(np.abs(dpos) <= perturb.CAMERA_POS + 1e-6) and np.all(dpos[wrist] == 0)
        assert np.all(np.abs(dpos[moved]) > 0)
        # The turn between the old and the new orientation: at most 0.05 rad about each axis.
        q0, q1 = np.asarray(episode.scene.cam_quat), np.asarray(ep.scene.cam_quat)
        angle = 2 * np.arccos(np.clip(np.abs(np.sum(q0 * q1, -1)), 0, 1))
        assert np.all(angle[moved] <= perturb.CAMERA_ROT * np.sqrt(3) + 1e-4) and angle[wrist] == 0
        assert np.all(angle[moved] > 0)
    # What the policy then sees: the rendered cameras' extrinsics (from the episode's model,
    # as every observation's) moved by the same offsets.
    from mujoco import mjx

    def extrinsics(ep):
        m = rollout.env_model(WORLD, ep)
        d = mjx.camlight(m, mjx.kinematics(m, mjx.make_data(WORLD.mjx_model, impl="jax")))
        return raycast.camera_poses(WORLD, d)[1]

    ep = apply(episode, KEYS[0], ["camera_pose"])
    c0, c1 = (np.asarray(jax.jit(extrinsics)(e)) for e in (episode, ep))
    np.testing.assert_allclose(c1[:, :3, 3] - c0[:, :3, 3], np.asarray(ep.scene.cam_pos - episode.scene.cam_pos)[WORLD.cam_ids],
                               atol=1e-5)
    np.testing.assert_array_equal(c1[3], c0[3])  # the wrist camera rides the hand as before


def test_physical_factors_change_the_named_object_within_range(episode):
    cube = WORLD.body("cube")
    cube_geoms = [g for g in geoms_of("cube") if WORLD.mj_model.geom_contype[g] or WORLD.mj_model.geom_conaffinity[g]]
    for k in KEYS:
        ep = apply(episode, k, ["mass"])
        assert set(changed(ep, episode)) == {".scene.body_mass", ".scene.body_inertia"}
        m = float(ep.scene.body_mass[cube])
        assert perturb.TASK_OBJECTS["reach_and_drag"].mass[0] <= m <= perturb.TASK_OBJECTS["reach_and_drag"].mass[1]
        assert np.flatnonzero(np.asarray(ep.scene.body_mass != episode.scene.body_mass)).tolist() == [cube]
        # The same shape, denser: inertia over mass is kept.
        np.testing.assert_allclose(ep.scene.body_inertia[cube] / m, episode.scene.body_inertia[cube] / episode.scene.body_mass[cube],
                                   rtol=1e-5)
        ep = apply(episode, k, ["friction"])
        ch = changed(ep, episode)
        assert set(ch) == {".scene.geom_friction"} and not ch[".scene.geom_friction"][:, 1:].any()
        rows = set(np.flatnonzero(ch[".scene.geom_friction"][:, 0]).tolist())
        assert rows == set(cube_geoms) | {WORLD.geom(perturb.TABLE_CONTACT)}
        mu = np.asarray(ep.scene.geom_friction[sorted(rows), 0])
        assert np.all(mu == mu[0]) and perturb.FRICTION[0] <= mu[0] <= perturb.FRICTION[1]


def test_strength_scales_and_zero_is_the_identity(episode):
    """At strength 0 every factor returns the episode it was given, bit for bit; at 0.5 the
    camera offsets are half those at 1 (the same draws)."""
    ep0 = apply(episode, KEYS[1], ["all"], 0.0)
    assert changed(ep0, episode) == {}
    full, half = apply(episode, KEYS[1], ["camera_pose"], 1.0), apply(episode, KEYS[1], ["camera_pose"], 0.5)
    np.testing.assert_allclose(half.scene.cam_pos - episode.scene.cam_pos, 0.5 * (full.scene.cam_pos - episode.scene.cam_pos),
                               atol=1e-6)
    # "all" draws each factor as it draws alone.
    both = apply(episode, KEYS[2], ["all"])
    alone = apply(episode, KEYS[2], ["light_colour"])
    np.testing.assert_array_equal(both.scene.look.light_diffuse, alone.scene.look.light_diffuse)


def test_strength_zero_reproduces_the_episode_its_frames_and_physics():
    """Every factor at strength 0, through the path a sweep takes (reset with the setting, the
    render's Look and the model's fields from the episode, physics stepped with the arm
    driven off its home pose so the cube's contacts, friction and mass are in play): the same
    state and frames as no setting at all in the task's own world, bit for bit."""
    from mujoco import mjx

    from cpjax.sim.config import SimConfig

    cfg = SimConfig(record_wrist=False)
    zero = perturb.Setting((perturb.ALL,), 0.0).strengths(TASK)

    def run(world, strengths):
        def f(key):
            st = rollout.reset(world, TASK, key, jnp.int32(3), strengths)
            ob = rollout.observe(world, st, cfg)
            m = rollout.env_model(world, st.ep)
            d = st.d.replace(ctrl=st.d.ctrl.at[:7].add(0.3))
            d = jax.lax.fori_loop(0, 20, lambda i, d: mjx.step(m, d), d)
            return ob, d.qpos, d.qvel, d.xpos[:PLAIN.mj_model.nbody]
        return jax.jit(f)(KEYS[3])

    # In the settings' world (the task's with its distractor slots parked: out of every camera's
    # sight, without contacts) and against the task's own world without a setting.
    for a, b in zip(jax.tree.leaves(run(WORLD, zero)), jax.tree.leaves(run(PLAIN, None))):
        np.testing.assert_array_equal(a, b)


def _plain_episode():
    _, ep = TASK.sample(PLAIN, KEYS[0], jnp.int32(3))
    return (ep._replace(scene=perturb.default_fields(PLAIN)),)


def test_distractors_stand_on_the_table_clear_of_the_objects(episode):
    """The distractor factor changes the distractor slots only (their bodies' positions, their
    geoms' colours and sizes), puts the task's count of them (COLOSSEUM: 2 for reach_and_drag)
    on the table inside the workspace, each resting on it, within its size range, clear of
    every object's bounding sphere and of each other."""
    qpos, _ = jax.jit(lambda k: TASK.sample(WORLD, k, jnp.int32(3)))(jax.random.PRNGKey(7))
    slots = perturb.distractor_slots(WORLD)
    assert len(slots) == perturb.n_distractors(TASK) == 2
    bodies, geoms = [b for b, _, _ in slots], [g for _, g, _ in slots]
    xy_obj, r_obj = perturb._occupied(WORLD, episode, qpos)
    apply_q = jax.jit(lambda ep, k, s: perturb.apply(WORLD, TASK, ep, k, s, qpos)[0])
    (x0, x1), (y0, y1) = perturb.base.WORKSPACE
    for k in KEYS:
        ep = apply_q(episode, k, perturb.Setting(("distractor",)).strengths(TASK))
        ch = changed(ep, episode)
        assert set(ch) <= {".body_pos", ".geom_rgba", ".scene.geom_size"}, set(ch)
        assert set(np.flatnonzero(ch.get(".body_pos", np.zeros((1, 3), bool)).any(-1))) <= set(bodies)
        for path in (".geom_rgba", ".scene.geom_size"):
            assert set(np.flatnonzero(ch.get(path, np.zeros((1, 3), bool)).any(-1))) <= set(geoms)
        feet = []
        for b, g, kind in slots:
            p, size = np.asarray(ep.body_pos[b]), np.asarray(ep.scene.geom_size[g])
            assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1, (kind, p)
            if kind == "box":
                lo, hi = perturb.BOX_HALF_XY, perturb.BOX_HALF_Z
                assert lo[0] <= size[0] <= lo[1] and lo[0] <= size[1] <= lo[1] and hi[0] <= size[2] <= hi[1]
                half_h, foot = size[2], np.hypot(size[0], size[1])
            else:
                assert perturb.CAPSULE_R[0] <= size[0] <= perturb.CAPSULE_R[1]
                assert perturb.CAPSULE_HALF[0] <= size[1] <= perturb.CAPSULE_HALF[1]
                half_h, foot = size[0] + size[1], size[0]
            np.testing.assert_allclose(p[2] - half_h, perturb.scene.TABLE_Z, atol=1e-6)  # resting on the table
            gap = np.linalg.norm(np.asarray(xy_obj) - p[:2], axis=-1) - np.asarray(r_obj) - foot
            assert gap.min() > perturb.DISTRACTOR_CLEAR, gap.min()
            feet.append((p[:2], foot))
        (pa, ra), (pb, rb) = feet
        assert np.linalg.norm(pa - pb) - ra - rb > perturb.DISTRACTOR_CLEAR


def test_size_factors_scale_the_named_objects_and_set_them_back_on_the_table(episode):
    """mo_size scales the stick, ro_size the cube (COLOSSEUM's [0.8, 1.1] and [0.5, 1.0]):
    every geom of the body by one factor in range, sizes, bounding radii and offsets from the
    body's origin alike, and nothing else; the task sets the body back on the table (its
    initial height: radius or half side times the scale), and strength 0.5 is half way."""
    from cpjax.sim.tasks import reach_and_drag as rd

    qpos, _ = jax.jit(lambda k: TASK.sample(WORLD, k, jnp.int32(3)))(jax.random.PRNGKey(7))
    apply_q = jax.jit(lambda ep, k, s: perturb.apply(WORLD, TASK, ep, k, s, qpos))
    objs = perturb.TASK_OBJECTS["reach_and_drag"]
    adr = lambda b: int(WORLD.mj_model.jnt_qposadr[WORLD.mj_model.body_jntadr[WORLD.body(b)]])  # noqa: E731
    for factor, body, (lo, hi), half in (("mo_size", "stick", objs.mo_scale, rd.STICK_R), ("ro_size", "cube", objs.ro_scale, rd.HALF)):
        ids = sorted(geoms_of(body))
        seen = []
        for k in KEYS[:4]:
            ep, q = apply_q(episode, k, perturb.Setting((factor,)).strengths(TASK))
            ch = changed(ep, episode)
            # the plan's record of where the body starts moves with it (Info.stick / Info.cube); the
            # cube's geom sits at its body's origin, so its offset stays 0
            assert set(ch) | {".scene.geom_pos"} == {".scene.geom_size", ".scene.geom_pos", ".scene.geom_rbound",
                                                     ".scene.geom_scale", f".info.{body}"}, set(ch)
            assert set(np.flatnonzero(ch[".scene.geom_scale"]).tolist()) == set(ids)
            scale = np.asarray(ep.scene.geom_scale)[ids]
            assert np.all(scale == scale[0]) and lo <= scale[0] <= hi
            f0, f1 = episode.scene, ep.scene
            np.testing.assert_allclose(np.asarray(f1.geom_size)[ids], scale[0] * np.asarray(f0.geom_size)[ids], rtol=1e-6)
            np.testing.assert_allclose(np.asarray(f1.geom_pos)[ids], scale[0] * np.asarray(f0.geom_pos)[ids], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(np.asarray(f1.geom_rbound)[ids], scale[0] * np.asarray(f0.geom_rbound)[ids], rtol=1e-6)
            z = float(q[adr(body) + 2])
            np.testing.assert_allclose(z, perturb.scene.TABLE_Z + scale[0] * half, atol=1e-6)  # resting on the table
            assert set(np.flatnonzero(np.asarray(q != qpos)).tolist()) <= {adr(body) + 2}  # only its height moved
            seen.append(scale[0])
        assert len(set(seen)) == len(seen)  # each key its own draw
        ep_half, _ = apply_q(episode, KEYS[0], perturb.Setting((factor,), 0.5).strengths(TASK))
        ep_full, _ = apply_q(episode, KEYS[0], perturb.Setting((factor,)).strengths(TASK))
        np.testing.assert_allclose(np.asarray(ep_half.scene.geom_scale)[ids] - 1, 0.5 * (np.asarray(ep_full.scene.geom_scale)[ids] - 1),
                                   rtol=1e-5)


def test_scaled_objects_keep_the_task_solvable():
    """The expert, reading the scales, still succeeds with both of insert_onto_square_peg's
    objects resized (the ring up to 1.5 times, the spokes 0.85-1.15; the smallest task program
    with both size factors): physics only, three episodes. benchmarks/perturb_expert.py runs
    every task and factor over 20 episodes."""
    from cpjax.sim import control
    from cpjax.sim.config import SimConfig

    task = get_task("insert_onto_square_peg")
    world = perturb.world(task)
    cfg = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)
    strengths = perturb.Setting(("mo_size", "ro_size")).strengths(task)
    run = jax.jit(rollout.batched(lambda k, v: rollout.demo(world, task, k, v, cfg, strengths)))
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(3)])
    d = run(keys, jnp.array([0, 7, 19], jnp.int32))
    assert np.asarray(d.success).all() and not np.asarray(d.failed).any(), (np.asarray(d.success), np.asarray(d.reason))
    scales = [np.asarray(jax.jit(lambda k: rollout.reset(world, task, k, jnp.int32(0), strengths).ep.scene.geom_scale)(k))
              for k in keys]
    ring, spoke = world.geom("ring_bar0"), world.geom("spoke0")
    assert all(1.0 < s[ring] <= 1.5 and 0.85 <= s[spoke] <= 1.15 and s[spoke] != 1.0 for s in scales), scales


def test_refusals_name_the_problem():
    with pytest.raises(BadInput, match="unknown factor 'mo_color'"):
        perturb.parse("mo_color")
    with pytest.raises(ValueError, match="0 distractor slots, task reach_and_drag needs 2: build it with cpjax.sim.perturb.world"):
        jax.eval_shape(lambda ep, s: perturb.apply(PLAIN, TASK, ep, KEYS[0], s)[0], *_plain_episode(),
                       perturb.Setting(("distractor",)).strengths(TASK))
    with pytest.raises(BadInput, match=r"strength must be in \[0, 1\]"):
        perturb.parse("camera_pose", 1.5)
    with pytest.raises(BadInput, match="named twice"):
        perturb.parse("camera_pose,camera_pose")
    cups = get_task("stack_cups")
    with pytest.raises(BadInput, match="does not apply to task stack_cups: the cups' colours are the instruction's"):
        perturb.factors_of(cups, perturb.parse("mo_colour"))
    with pytest.raises(BadInput, match="names no manipulated or receiver objects"):
        perturb.factors_of(get_task("push_buttons"), perturb.parse("mo_colour"))
    # "all" is every factor that applies: on stack_cups no object colour, friction or mass.
    assert perturb.factors_of(cups, perturb.parse("all")) == (
        "mo_texture", "light_colour", "table_colour", "table_texture", "background_texture", "camera_pose", "distractor",
        "mo_size")
    assert perturb.factors_of(TASK, perturb.parse("all")) == perturb.FACTOR_NAMES


def test_every_named_object_exists_in_its_task():
    """Each role names bodies or geoms its task's world has (a renamed object fails here, not
    in a sweep)."""
    for name, objs in perturb.TASK_OBJECTS.items():
        world = get_task(name).world()
        for role in ("mo_colour", "ro_colour", "mo_texture", "ro_texture"):
            assert all(len(ids) for ids in perturb._geoms(world, getattr(objs, role))), (name, role)
        assert all(world.body(b) >= 0 for b in objs.physics), name
        assert (objs.mass is not None) == bool(objs.physics), name
        for role in ("mo_size", "ro_size"):  # bodies or box geoms, on a task that can set them back at rest
            assert all(len(ids) for ids, _ in perturb._sized(world, getattr(objs, role))), (name, role)
            assert not getattr(objs, role) or get_task(name).resize is not None, (name, role)
