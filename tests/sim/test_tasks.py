"""Each task on the CPU: deterministic sampling, success false at reset and true after the
expert, and an instruction for every variation."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax.schema import action_parts, proprio_parts
from cpjax.sim import control, rollout
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import ALIASES, REAL_TASKS, TASKS, get_task, get_tasks
from cpjax.sim.tasks.base import free_qpos as base_free_qpos

CFG = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)
SEEDS = 3


EVERY_TASK = {**TASKS, **REAL_TASKS}


@pytest.fixture(scope="module", params=list(EVERY_TASK))
def task_env(request):
    """A task, its world, its jitted `sample`, and one compiled run of SEEDS episodes (keys
    fold_in(11, i), variations 0, n // 2 and n - 1): success at reset and the expert's demo.
    One MJX program a task keeps the suite's compile time down."""
    task = EVERY_TASK[request.param]
    world = task.world()
    sample = jax.jit(lambda k, v: task.sample(world, k, v))

    def one(k, v):
        st = rollout.reset(world, task, k, v)
        return task.success(world, st.d, st.ep), rollout.demo(world, task, k, v, CFG)

    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(11), i))(jnp.arange(SEEDS))
    variations = jnp.array([0, task.n_variations // 2, task.n_variations - 1], jnp.int32)
    at_reset, demo = jax.jit(rollout.batched(one))(keys, variations)
    return task, world, sample, np.asarray(at_reset), demo


# RLBench's 18-task suite: name -> (paper short name, variations), in registration order (the
# paper's Table 6; the order is append-only because the instruction vocabulary follows it).
RLBENCH_18 = {
    "push_buttons": ("push buttons", 50), "slide_block_to_color_target": ("slide block", 4),
    "stack_blocks": ("stack blocks", 60), "open_drawer": ("open drawer", 3), "turn_tap": ("turn tap", 2),
    "close_jar": ("close jar", 20), "reach_and_drag": ("drag stick", 20), "insert_onto_square_peg": ("insert peg", 20),
    "meat_off_grill": ("meat off grill", 2), "place_cups": ("place cups", 3),
    "place_wine_at_rack_location": ("place wine", 3), "put_groceries_in_cupboard": ("put in cupboard", 9),
    "put_item_in_drawer": ("put in drawer", 3), "put_money_in_safe": ("put in safe", 3),
    "light_bulb_in": ("screw bulb", 20), "place_shape_in_shape_sorter": ("sort shape", 5),
    "stack_cups": ("stack cups", 20), "sweep_to_dustpan_of_size": ("sweep to dustpan", 2),
}


def test_registry_names_order_and_aliases():
    names = tuple(TASKS)
    assert names == tuple(n for n in RLBENCH_18 if n in TASKS)  # RLBench names, in the fixed order
    assert names[:5] == tuple(RLBENCH_18)[:5]
    for name in names:
        short, _ = RLBENCH_18[name]
        assert ALIASES[short] == name and get_task(short) is TASKS[name]
        assert get_task(short.upper().replace(" ", "-")) is TASKS[name]
    assert set(ALIASES.values()) <= set(EVERY_TASK)
    # The paper's real-world tasks, simulated, are found by name and alias but are not RLBench's "all".
    assert get_task("stack 2 blocks") is REAL_TASKS["stack_two_blocks"]
    assert get_task("Stack 2 blocks in between the bottles") is REAL_TASKS["stack_two_blocks_between_bottles"]
    assert [t.name for t in get_tasks("all")] == list(TASKS) and not set(REAL_TASKS) & set(TASKS)
    known = ", ".join(sorted(EVERY_TASK))
    with pytest.raises(ValueError, match=re.escape(f"unknown task 'open_fridge'; known tasks: {known}")):
        get_task("open_fridge")


def test_variation_counts_match_rlbench():
    assert {n: t.n_variations for n, t in TASKS.items()} == {n: RLBENCH_18[n][1] for n in TASKS}


def test_sample_is_deterministic_per_seed(task_env):
    task, world, sample, _, _ = task_env
    a = sample(jax.random.PRNGKey(5), jnp.int32(1))
    b = sample(jax.random.PRNGKey(5), jnp.int32(1))
    c = sample(jax.random.PRNGKey(6), jnp.int32(1))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    (qa, ea), (qc, ec) = a, c
    moved = np.abs(np.asarray(qa) - np.asarray(qc)).max() + np.abs(np.asarray(ea.body_pos) - np.asarray(ec.body_pos)).max()
    assert moved > 0.01  # another seed places things elsewhere


def test_success_false_at_reset(task_env):
    _, _, _, at_reset, _ = task_env
    assert at_reset.shape == (SEEDS,) and not at_reset.any(), at_reset


def test_expert_succeeds(task_env):
    task, _, _, _, demo = task_env
    assert np.asarray(demo.success).all(), (np.asarray(demo.success), np.asarray(demo.reason))
    assert not np.asarray(demo.failed).any()
    assert np.isfinite(np.asarray(demo.action)).all()
    n = np.asarray(demo.n_keyframes)
    assert ((n >= 1) & (n <= task.max_keyframes)).all()


def test_proprio_holds_the_hand_at_the_previous_keypose(task_env):
    """Proprioception's hand pose (schema.PROPRIO) before keyframe k is where the
    executor took the hand, keypose k - 1 (the executor's IK reaches it to well under a
    millimetre and a degree in these demos: 5 mm and 2 degrees leave room for contact)."""
    _, _, _, _, demo = task_env
    p = proprio_parts(np.asarray(demo.obs.proprio))
    a, n = action_parts(np.asarray(demo.action)), np.asarray(demo.n_keyframes)
    for e in range(SEEDS):
        pos = np.linalg.norm(p.hand_pos[e, 1:n[e]] - a.translation[e, :n[e] - 1], axis=-1)
        cos_half = np.abs(np.sum(p.hand_quat[e, 1:n[e]] * a.quat[e, :n[e] - 1], -1))
        deg = np.degrees(2 * np.arccos(np.clip(cos_half, 0.0, 1.0)))
        assert (pos < 5e-3).all() and (deg < 2.0).all(), (e, pos, deg)


def _template_regex(template: str) -> str:
    # "push the {c1} button[, then ...]" -> optional groups for [...], a word for {field}.
    rx = re.escape(template).replace(r"\[", "(?:").replace(r"\]", ")?")
    return "^" + re.sub(r"\\\{\w+\\\}", r"[a-z0-9 ]+?", rx) + "$"


def test_every_variation_has_its_instruction():
    for task in EVERY_TASK.values():
        texts = [task.instruction(v) for v in range(task.n_variations)]
        rx = _template_regex(task.template)
        for t in texts:
            assert re.match(rx, t), (task.name, t, rx)
        with pytest.raises(ValueError, match="out of range"):
            task.instruction(task.n_variations)
        with pytest.raises(ValueError, match="out of range"):
            task.instruction(-1)
    # Variations that differ in what is asked differ in the text.
    stack = TASKS["stack_blocks"]
    assert len({stack.instruction(v) for v in range(60)}) == 60
    assert stack.instruction(0) == "stack 2 red blocks" and stack.instruction(59) == "stack 4 white blocks"
    slide = TASKS["slide_block_to_color_target"]
    assert [slide.instruction(v) for v in range(4)] == [
        f"slide the block to {c} target" for c in ("green", "blue", "pink", "yellow")]
    push = TASKS["push_buttons"]
    assert [push.instruction(v).count("button") for v in range(3)] == [1, 2, 3]  # n = 1 + v % 3


def test_push_buttons_colours_only_the_named_buttons_by_variation():
    """The n buttons a variation names keep its colours; the others take two distinct palette
    colours outside those n, which change from episode to episode (RLBench), so the scene's
    colours do not give away the variation."""
    from cpjax.sim.tasks import push_buttons as pb

    draw = jax.jit(jax.vmap(pb.button_colours, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    for v in (0, 1, 2, 49):
        n = 1 + v % 3
        cs = np.asarray(draw(keys, jnp.int32(v)))
        assert (cs[:, :n] == pb.VARIATION_COLOURS[v][:n]).all()
        assert all(len(set(row)) == 3 for row in cs.tolist())  # three distinct colours
        others = {tuple(row) for row in cs[:, n:].tolist()}
        assert (len(others) == 1) if n == 3 else (len(others) > 8)  # of 18 (n = 2) or 306 (n = 1) choices


def test_pair_cap_keeps_the_touching_pairs():
    """stack_blocks collides only its 14 closest box-box pairs (Task.max_geom_pairs): fewer
    contact slots, and on a state where blocks touch (one stacked on another, a third pressed
    to its side) the same penetrating contacts as the world that collides all 52 pairs."""
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    from cpjax.sim import scene

    task = TASKS["stack_blocks"]
    capped = task.world()
    full = task.world(capped=False)
    assert collision_driver.make_condim(full.mj_model).shape[0] == 32 + 4 * 52  # 8 block-table + 52 box-box pairs
    assert collision_driver.make_condim(capped.mj_model).shape[0] == 32 + 4 * task.max_geom_pairs
    q = jnp.asarray(capped.home_qpos)
    z = scene.TABLE_Z + 0.025
    for i, pos in enumerate([(0.2, 0.0, z), (0.2, 0.0, z + 0.0495), (0.2, 0.0499, z), (0.0, 0.3, z), (0.0, -0.3, z), (0.35, 0.3, z), (0.35, -0.3, z), (0.45, 0.0, z)]):
        q = base_free_qpos(capped, q, f"block{i}", pos)

    def touching(world):
        d = mjx.make_data(world.mjx_model, impl="jax").replace(qpos=q)
        c = jax.jit(lambda d: mjx.collision(world.mjx_model, mjx.kinematics(world.mjx_model, d)))(d)._impl.contact
        dist, g1, g2 = (np.asarray(x) for x in (c.dist, c.geom1, c.geom2))
        on = dist < 0
        return sorted(zip(g1[on].tolist(), g2[on].tolist(), np.round(dist[on], 6).tolist()))

    got, want = touching(capped), touching(full)
    too_few = scene.build_world(task.objects_xml(), task.graspable, capped.cfg, task.textures(), max_geom_pairs=2)
    assert len({(a, b) for a, b, _ in want if a != b and capped.mj_model.geom_type[a] == capped.mj_model.geom_type[b]}) == 3  # 0-1, 0-2, 1 over 2's edge
    assert got == want
    assert touching(too_few) != want  # a cap under the touching pairs does lose contacts


def test_slide_block_layout_is_reachable():
    """slide_block places one rigid layout (block and targets) anywhere in REGION at any yaw in
    [-YAW_RANGE, YAW_RANGE): the executor's IK must reach every keypose of every variation's
    pushes there. Reach fails first at the region's edges (benchmarks/slide_block_reach.py maps
    it), so the corners and edge midpoints are checked at 12 yaws, with all four variations."""
    from cpjax.sim.tasks import slide_block as sb

    world = TASKS["slide_block_to_color_target"].world()
    (x0, x1), (y0, y1) = sb.REGION
    pts = [(x, y) for x in (x0, (x0 + x1) / 2, x1) for y in (y0, (y0 + y1) / 2, y1) if (x, y) != ((x0 + x1) / 2, (y0 + y1) / 2)]
    yaws = np.linspace(-sb.YAW_RANGE, sb.YAW_RANGE, 12, endpoint=False)
    o, a, v = (np.asarray(g).reshape(-1) for g in np.meshgrid(np.arange(len(pts)), yaws, np.arange(4), indexing="ij"))
    origin = jnp.asarray(np.array(pts, np.float32)[o])
    ok = jax.jit(jax.vmap(lambda o, a, v: sb.path_reachable(world, o, a, v)))(
        origin, jnp.asarray(a, jnp.float32), jnp.asarray(v, jnp.int32))
    assert bool(jnp.all(ok)), [(pts[i], float(y), int(k)) for i, y, k, good in zip(o, a, v, np.asarray(ok)) if not good][:5]
    # The layout is rigid: each target sits at its fixed offset in the block's frame.
    t = np.asarray(sb.layout_targets(jnp.array([0.2, 0.1]), jnp.float32(0.7)))
    c, s = math.cos(0.7), math.sin(0.7)
    local = (t - [0.2, 0.1]) @ np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(local, sb.LAYOUT, atol=1e-6)
