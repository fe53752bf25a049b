"""Training: the data pipeline, one compile of the step, checkpoint -> resume bit for bit,
refusals (another config, a corrupt shard), the non-finite guard, and the views of a step.

The demos here are synthetic (four 16x16 depth cameras looking at a tilted plane), written
with the real dataset writer, so these tests need no simulation and stay fast.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax import geometry as geo
from cpjax.nets import policy
from cpjax.schema import PROPRIO, Observation, Sample
from cpjax.sim import dataset
from cpjax.sim.tasks import vocabulary
from cpjax.train import checkpoint, data, inputs, loop, validate
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.state import init_state
from cpjax.train.step import loss_fn, make_train_step, prepare_one

HW = 16
VOCAB = vocabulary()


def tiny_config(**train):
    cfg = cfgmod.preset("cpu_tiny")
    net = dataclasses.replace(cfg.net, image_size=16, patch=4, width=32, heads=2, im_channels=8, head_hidden=16)
    tr = dataclasses.replace(cfg.train, tasks="push_buttons,stack_blocks", episodes=2, val_episodes=0, batch=2, steps=4,
                             warmup=1, log_every=1, ckpt_every=2, lr=1e-3)
    return dataclasses.replace(cfg, net=net, train=dataclasses.replace(tr, **train))


def _episode(rng, n_kf=3, k=4):
    """One synthetic demo: 4 cameras seeing a plane 5 cm above the table through the scene."""
    eyes = np.array([[1.3, 0.0, 1.6], [0.2, 0.9, 1.7], [0.2, -0.9, 1.7], [0.6, 0.0, 1.3]])
    K = geo.intrinsics(60.0, HW, HW)
    c2w = np.stack([geo.look_at(e, (0.25, 0.0, 0.8)) for e in eyes]).astype(np.float32)
    depth = np.zeros((4, HW, HW), np.float32)
    for c in range(4):  # ray-plane intersection with z = 0.80
        u, v = np.meshgrid(np.arange(HW) + 0.5, np.arange(HW) + 0.5)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        world_dir = rays @ c2w[c, :3, :3].T
        t = (0.80 - c2w[c, 2, 3]) / world_dir[..., 2]
        depth[c] = np.where(t > 0, t, 0.0)
    rgb = rng.integers(0, 255, (4, HW, HW, 3), dtype=np.uint8)
    act = np.zeros((k, 9), np.float32)
    act[:, :3] = rng.uniform([0.0, -0.3, 0.8], [0.5, 0.3, 1.1], (k, 3))
    act[:, 3:7] = np.asarray(geo.euler_xyz_to_quat(jnp.asarray(rng.uniform(-3, 3, (k, 3)))))
    act[:, 7] = rng.integers(0, 2, k)
    # Proprioception as schema.PROPRIO: gripper and fingers, index, then the hand at
    # the previous keypose (the first at a fixed home pose), as a real demo records it.
    hand = np.concatenate([[[0.25, 0.0, 1.45, 0.0, 1.0, 0.0, 0.0]], act[:-1, :7]])
    proprio = np.concatenate([rng.uniform(0, 1, (k, 4)), hand], -1).astype(np.float32)
    proprio[:, 3] = np.arange(k)  # the keyframe index (validation groups samples into demos by it)
    return {"rgb": np.broadcast_to(rgb, (k,) + rgb.shape).copy(), "depth": np.broadcast_to(depth, (k,) + depth.shape).copy(),
            "intrinsics": np.broadcast_to(K, (k, 4, 3, 3)).astype(np.float32).copy(),
            "cam2world": np.broadcast_to(c2w, (k, 4, 4, 4)).copy(),
            "proprio": proprio, "action": act,
            "n_keyframes": np.int32(n_kf), "success": np.bool_(True)}


def write_demos(path, nan=False):
    rng = np.random.default_rng(0)
    with dataset.DatasetWriter(path) as w:
        for task, instr in (("push_buttons", "push the red button"), ("stack_blocks", "stack 2 red blocks")):
            eps = [_episode(rng) for _ in range(2)]
            arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
            arrays["instruction"] = np.array([instr] * 2)
            if nan:
                arrays["action"][:, :, 0] = np.nan
            w.add_shard(task, arrays)
    return path


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_demos(tmp_path_factory.mktemp("demos") / "d")


@pytest.fixture(scope="module")
def compiled(demos):
    """One compiled step shared by the tests, and the device-resident data."""
    cfg = tiny_config()
    samples, index = data.load_samples(demos, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, VOCAB)
    mesh = make_mesh()
    state = init_state(cfg)
    step = make_train_step(cfg, mesh, state.params)
    return cfg, step, replicate(samples, mesh), replicate(index, mesh)


def test_samples_drop_padding_keyframes_and_group_by_task(demos):
    samples, index = data.load_samples(demos, ("push_buttons", "stack_blocks"), 16, 1024, VOCAB)
    # 2 tasks x 2 episodes x 3 real keyframes (the 4th is padding).
    assert samples.obs.rgb.shape == (12, 4, HW, HW, 3) and samples.tokens.shape == (12, 16)
    np.testing.assert_array_equal(index.starts, [0, 6])
    np.testing.assert_array_equal(index.counts, [6, 6])
    np.testing.assert_array_equal(samples.task, [0] * 6 + [1] * 6)


def test_demo_success_counts_the_experts_successes(tmp_path):
    # One of stack_blocks' two demos failed: it reads 1/2, push_buttons' two 2/2; a task the
    # dataset lacks is named.
    path = tmp_path / "d"
    rng = np.random.default_rng(1)
    with dataset.DatasetWriter(path) as w:
        for task, ok in (("push_buttons", (True, True)), ("stack_blocks", (True, False))):
            eps = [_episode(rng) | {"success": np.bool_(o)} for o in ok]
            arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
            w.add_shard(task, arrays | {"instruction": np.array(["x"] * 2)})
    assert data.demo_success(path, ("push_buttons", "stack_blocks")) == {"push_buttons": 1.0, "stack_blocks": 0.5}
    with pytest.raises(data.DataError, match="open_drawer"):
        data.demo_success(path, ("open_drawer",))


def test_draw_is_task_uniform():
    # Task 0 has 1 sample, task 1 has 99: each task is still drawn about half the time.
    idx = data.draw(jax.random.PRNGKey(0), data.TaskIndex(jnp.array([0, 1]), jnp.array([1, 99])), 4000)
    frac0 = float(jnp.mean(idx == 0))
    assert 0.45 < frac0 < 0.55 and int(idx.max()) <= 99


def test_demo_key_names_the_simulator_code(monkeypatch):
    """Cached demos are named by what made them: the same settings and code give the same key,
    another config or another version of the simulator's source another key."""
    cfg = cfgmod.preset("cpu_tiny")
    key = lambda sim=cfg.sim: data.demo_key(("push_buttons",), 4, 0, sim)  # noqa: E731
    assert key() == key() and len(key()) == 12
    assert key(dataclasses.replace(cfg.sim, batch=cfg.sim.batch + 1)) != key()
    before = key()
    monkeypatch.setattr(data, "_simulator_fingerprint", lambda: "edited expert")
    assert key() != before


def test_prepared_views_and_targets(demos):
    cfg = tiny_config()
    samples, _ = data.load_samples(demos, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, VOCAB)
    s = jax.tree.map(lambda x: jnp.asarray(x[0]), samples)
    p = prepare_one(jax.random.PRNGKey(1), s, cfg, train=False)
    assert p.views1.shape == p.views2.shape == (3, 16, 16, 10)
    assert p.targets1.shape == (3, 16, 16)
    # Without augmentation or noise stage 2 is centred on the target: its projection is the
    # image centre, 7.5 px, in every zoomed view, and each target sums to 1.
    np.testing.assert_allclose(p.uv2, 7.5, atol=1e-4)
    np.testing.assert_allclose(jnp.sum(p.targets2, (-2, -1)), 1.0, rtol=1e-5)
    assert int(jnp.sum(p.views1[..., 6] >= 0)) > 50  # the plane is drawn (depth >= 0 where hit)


def test_augmented_hand_pose_keeps_a_kept_orientation(demos):
    """A keypose that keeps the hand's orientation (a push, a lift) still keeps it after the
    yaw augmentation and stack_blocks' quarter-turn fold: the prepared hand pose and the
    rotation target fall in the same bins, for every draw."""
    cfg = tiny_config(aug_yaw=45.0, fold_yaw=True)
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, hand_pose=True))
    samples, _ = data.load_samples(demos, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, VOCAB)
    s = jax.tree.map(lambda x: jnp.asarray(x[-1]), samples)  # a stack_blocks sample
    assert int(s.task) == 1
    s = s._replace(obs=s.obs._replace(proprio=s.obs.proprio.at[PROPRIO["hand_quat"]].set(s.action[3:7])))
    preps = jax.vmap(lambda k: prepare_one(k, s, cfg))(jax.random.split(jax.random.PRNGKey(3), 32))
    hand_bins = geo.quat_to_euler_bins(preps.proprio[:, PROPRIO["hand_quat"]], cfg.net.rot_bins)
    np.testing.assert_array_equal(hand_bins, preps.rot_bins)
    assert len(np.unique(np.asarray(preps.rot_bins[:, 2]))) > 4  # the draws turned the scene


def test_train_step_compiles_once_and_lowers_the_loss(compiled):
    """Eight steps on the twelve synthetic samples lower the action loss on all of them,
    measured the same way before and after (no augmentation, no stage-2 noise, the whole set:
    the step's own metrics are of random batches and augmented scenes, which do not compare),
    and the step compiled once."""
    cfg, step, samples, index = compiled
    state = replicate(init_state(cfg), make_mesh())
    prep = jax.vmap(lambda s: prepare_one(jax.random.PRNGKey(0), s, cfg, train=False))(samples)
    full_loss = jax.jit(lambda p: loss_fn(p, samples, prep, cfg)[0])
    before = float(full_loss(state.params))
    for _ in range(8):
        state, m = step(state, samples, index)
        assert bool(m["finite"])
    after = float(full_loss(state.params))
    assert step._cache_size() == 1 and int(state.step) == 8
    assert np.isfinite(before) and after < before - 0.01, (before, after)


def test_views_are_the_same_for_training_and_inference(compiled):
    """A sample's views, bit for bit, through the train step's preparation without
    augmentation and through the inference path (`inputs.infer`, what evaluation sweeps and
    validation run): the policy is fed the views `inputs.infer` built, captured here."""
    cfg, _, samples, _ = compiled
    batch = jax.tree.map(lambda x: jnp.asarray(x[:4]), samples)
    prep = jax.vmap(lambda s: prepare_one(jax.random.PRNGKey(0), s, cfg, train=False))(batch)
    seen = {}

    def capture(params, views, proprio, tokens, mask, net, frames=None, glc_params=None, spec=None):
        seen["views"], seen["proprio"] = views, proprio
        return policy.Inference(jnp.zeros((4, 9)), jnp.zeros((4, 3)))

    real = policy.infer
    policy.infer = capture
    try:
        inputs.infer(None, batch.obs, batch.tokens, batch.token_mask, cfg)
    finally:
        policy.infer = real
    np.testing.assert_array_equal(np.asarray(seen["views"].images), np.asarray(prep.views1))
    np.testing.assert_array_equal(np.asarray(seen["proprio"]), np.asarray(prep.proprio))
    assert int(jnp.sum(prep.views1[..., 6] >= 0)) > 200  # the views hold the scene, not a blank


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_checkpoint_resume_is_bit_exact(compiled, tmp_path):
    cfg, step, samples, index = compiled
    mesh = make_mesh()
    state = replicate(init_state(cfg), mesh)
    state, _ = step(state, samples, index)
    checkpoint.save(tmp_path / "ck", state, cfg)
    straight, _ = step(state, samples, index)
    restored = replicate(checkpoint.restore(tmp_path / "ck", init_state(cfg), cfg), mesh)
    assert int(restored.step) == 1
    resumed, _ = step(restored, samples, index)
    assert _leaves_equal(straight, resumed)


def test_checkpoint_from_another_config_is_refused(compiled, tmp_path):
    cfg, *_ = compiled
    checkpoint.save(tmp_path / "ck", init_state(cfg), cfg)
    other = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, width=64))
    with pytest.raises(checkpoint.CheckpointError, match="net.width=32.*net.width=64"):
        checkpoint.restore(tmp_path / "ck", init_state(other), other)
    with pytest.raises(checkpoint.CheckpointError, match="not a checkpoint"):
        checkpoint.restore(tmp_path / "nothing", init_state(cfg), cfg)


def _without(ck, *fields):
    """Edit a checkpoint's meta.json as if it had been written before `fields` existed."""
    meta_file = ck / "meta.json"
    meta = json.loads(meta_file.read_text())
    for f in fields:
        del meta["config"][f]
    meta_file.write_text(json.dumps(meta))


def test_checkpoint_predating_a_field_reads_as_the_code_before_it(compiled, tmp_path):
    """A checkpoint written before a field existed reads as what the code did then
    (checkpoint.ADDED_FIELDS). Before train.fold_yaw, augmented labels were not folded, so such
    a checkpoint is not resumed under today's fold (training would change under it) but its
    network still evaluates (net.* fields only). Before net.hand_pose, the network read no hand
    pose: such a checkpoint resumes and evaluates as one made with hand_pose off. A field
    missing from the checkpoint and not listed matches no config."""
    cfg, *_ = compiled
    assert cfg.train.fold_yaw and not cfg.net.hand_pose
    checkpoint.save(tmp_path / "ck", init_state(cfg), cfg)
    _without(tmp_path / "ck", "train.fold_yaw", "net.hand_pose")
    with pytest.raises(checkpoint.CheckpointError, match="train.fold_yaw=False, this config has train.fold_yaw=True"):
        checkpoint.restore(tmp_path / "ck", init_state(cfg), cfg)
    params = checkpoint.restore(tmp_path / "ck", init_state(cfg), cfg, only="net.").params
    assert _leaves_equal(params, init_state(cfg).params)
    back = checkpoint.config_of(tmp_path / "ck")
    assert back.net == cfg.net and not back.train.fold_yaw

    unfolded = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, fold_yaw=False))
    assert int(checkpoint.restore(tmp_path / "ck", init_state(unfolded), unfolded).step) == 0

    _without(tmp_path / "ck", "net.width")
    with pytest.raises(checkpoint.CheckpointError, match="net.width=None"):
        checkpoint.restore(tmp_path / "ck", init_state(cfg), cfg, only="net.")


def test_loop_logs_checkpoints_and_resumes(demos, tmp_path):
    cfg = tiny_config(steps=2)
    res = loop.train(cfg, demos, tmp_path, progress=False)
    assert res.steps == 2
    lines = [json.loads(x) for x in (tmp_path / loop.METRICS_NAME).read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2] and all(np.isfinite(x["total"]) for x in lines)
    with pytest.raises(checkpoint.CheckpointError, match="--resume"):
        loop.train(cfg, demos, tmp_path, progress=False)
    # A run killed after logging step 3 but before checkpointing it: the resumed run trains
    # step 3 again, and the log keeps one line for it.
    with open(tmp_path / loop.METRICS_NAME, "a") as f:
        f.write(json.dumps({"step": 3, "time": 0.0, "total": 1.0}) + "\n")
    three = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=3))
    more = loop.train(three, demos, tmp_path, resume=True, progress=False)
    assert more.steps == 1 and int(more.state.step) == 3
    lines = [json.loads(x) for x in (tmp_path / loop.METRICS_NAME).read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3] and lines[-1]["time"] > 0.0
    # Resuming with fewer steps than the checkpoint holds is refused, not run "-1 steps".
    with pytest.raises(checkpoint.CheckpointError, match="at step 3, past train.steps=2"):
        loop.train(cfg, demos, tmp_path, resume=True, progress=False)


def test_non_finite_loss_stops_and_keeps_the_last_checkpoint(demos, tmp_path):
    # A learning rate of 1e30 (constant after one warm-up step) overflows the weights in step
    # 2 (LAMB moves each leaf by lr * ||w||): the guard refuses that update (its new parameters
    # are not finite), keeps step 1's state, and the loop stops.
    cfg = tiny_config(steps=4, lr=1e30, ckpt_every=1)
    with pytest.raises(loop.TrainError, match="non-finite training step"):
        loop.train(cfg, demos, tmp_path / "run", progress=False)
    meta = checkpoint.read_meta(tmp_path / "run" / loop.CKPT_NAME)
    good = checkpoint.restore(tmp_path / "run" / loop.CKPT_NAME, init_state(cfg), cfg)
    assert meta["step"] == int(good.step) >= 1
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(good.params))


def test_training_on_more_demos_than_the_dataset_holds_is_refused(demos, tmp_path):
    with pytest.raises(data.DataError, match="'push_buttons' has 2 demos, fewer than the 3 asked for"):
        loop.train(tiny_config(episodes=3), demos, tmp_path, progress=False)
    assert not (tmp_path / loop.METRICS_NAME).exists()


def test_non_finite_demos_are_refused(tmp_path):
    bad = write_demos(tmp_path / "nan", nan=True)
    with pytest.raises(data.DataError, match="non-finite values in 'action'"):
        data.load_samples(bad, ("push_buttons", "stack_blocks"), 16, 1024, VOCAB)


def test_corrupt_or_missing_demos_are_named(demos, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(demos, broken)
    shard = next((broken / "stack_blocks").glob("*.npz"))
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(data.DataError, match="stack_blocks"):
        data.load_samples(broken, ("push_buttons", "stack_blocks"), 16, 1024, VOCAB)
    with pytest.raises(data.DataError, match="open_drawer"):
        data.load_samples(demos, ("open_drawer",), 16, 1024, VOCAB)


def test_samples_take_a_range_of_demos(demos):
    # Demo 1 of each task alone: its 3 real keyframes, the same arrays as in the full load.
    full, _ = data.load_samples(demos, ("push_buttons", "stack_blocks"), 16, 1024, VOCAB)
    part, index = data.load_samples(demos, ("push_buttons", "stack_blocks"), 16, 1024, VOCAB, episodes=(1, 2))
    np.testing.assert_array_equal(index.counts, [3, 3])
    np.testing.assert_array_equal(part.action, full.action[[3, 4, 5, 9, 10, 11]])
    with pytest.raises(data.DataError, match="'push_buttons' has 2 demos, fewer than the 3 asked for"):
        data.load_samples(demos, ("push_buttons",), 16, 1024, VOCAB, episodes=(0, 3))


def test_rotation_error_is_up_to_the_yaw_symmetry():
    q = lambda *deg: np.asarray(geo.euler_xyz_to_quat(jnp.radians(jnp.asarray(deg, jnp.float32))))  # noqa: E731
    true = np.stack([q(180, 0, 10)] * 3)
    pred = np.stack([q(180, 0, 100), q(180, 0, 190), q(180, 0, 25)])
    # A quarter turn is no error under 4-fold symmetry, a half turn none under 2-fold; the
    # third is 15 degrees off whatever the symmetry.
    np.testing.assert_allclose(validate.rotation_error_deg(pred, true, 1), [90, 180, 15], atol=0.05)
    np.testing.assert_allclose(validate.rotation_error_deg(pred, true, 2), [90, 0, 15], atol=0.05)
    np.testing.assert_allclose(validate.rotation_error_deg(pred, true, 4), [0, 0, 15], atol=0.05)


def test_summary_counts_planted_errors(demos):
    # Keyframes 0, 1, 2 of both demos of push_buttons; predictions off by 3 mm, 8 mm and 3 cm
    # along x (stage 1 by 5 cm), the rotation exact, the gripper wrong on keyframe 2 only.
    samples, _ = data.load_samples(demos, ("push_buttons",), 16, 1024, VOCAB)
    proprio = samples.obs.proprio.copy()
    proprio[:, PROPRIO["keyframe"]] = np.array([0, 1, 2, 0, 1, 2])[:, None]
    samples = samples._replace(obs=samples.obs._replace(proprio=proprio))
    act = samples.action.copy()
    off = np.array([0.003, 0.008, 0.03] * 2)
    act[:, 0] += off
    act[[2, 5], 7] = 1.0 - act[[2, 5], 7]
    p1 = samples.action[:, :3] + [0.05, 0.0, 0.0]
    r = validate.summarise(policy.Inference(act, p1), samples, symmetry=4, demos=2)
    assert r["samples"] == 6 and r["demos"] == 2
    assert r["translation_mm_median"] == pytest.approx(8.0, abs=0.01)
    third = lambda k: pytest.approx(k / 3, abs=1e-4)  # noqa: E731  (fractions are rounded to 4 places)
    assert (r["within_5mm"], r["within_10mm"], r["within_20mm"]) == (third(1), third(2), third(2))
    assert r["stage1_mm_median"] == pytest.approx(50.0, abs=0.01)
    assert r["rotation_deg_median"] < 0.1 and r["rotation_within_10deg"] == 1.0
    assert r["gripper_accuracy"] == third(2) and r["collision_accuracy"] == 1.0
    assert sorted(r["per_keyframe"]) == [0, 1, 2]
    assert r["per_keyframe"][2]["gripper_accuracy"] == 0.0 and r["per_keyframe"][2]["samples"] == 2
    assert r["per_keyframe"][0]["translation_mm_median"] == pytest.approx(3.0, abs=0.01)


def test_summary_scores_the_nearest_accepted_keypose():
    # Two stack_blocks demos stacking 2 and 3 blocks (samples 0-7 and 8-19), keyframe i's
    # point at x = 0.1 i m. Predictions are the expert's keyposes except: both first grasps
    # take the demo's last target block (samples 4 and 16), a right answer (any unstacked
    # block of the colour will do), so no error; demo 2's second grasp is 1 cm off its own
    # block; demo 1's first lift goes to the second block's grasp point (a lift is not
    # interchangeable): 30 cm off.
    from cpjax.sim.tasks import get_task

    task = get_task("stack_blocks")
    assert task.interchangeable(0, 12) == (0, 4, 8) and task.interchangeable(4, 8) == (4,)
    assert task.interchangeable(5, 12) == (5,)
    act = np.zeros((20, 9), np.float32)
    act[:, 0], act[:, 3] = 0.1 * np.arange(20), 1.0
    proprio = np.zeros((20, 11), np.float32)
    proprio[:, PROPRIO["keyframe"]] = np.array(list(range(8)) + list(range(12)))[:, None]
    samples = Sample(Observation(None, None, None, None, proprio), act, None, None, None)
    pred = act.copy()
    pred[0], pred[8] = act[4], act[16]
    pred[12, 0] += 0.01
    pred[1, :3] = act[4, :3]
    r = validate.summarise(policy.Inference(pred, pred[:, :3]), samples, 4, 2, task.interchangeable)
    k0, k1, k4 = (r["per_keyframe"][i] for i in (0, 1, 4))
    assert k0["translation_mm_median"] == 0.0 and k0["other_accepted"] == 1.0
    assert k4["translation_mm_median"] == pytest.approx(5.0, abs=0.01) and k4["other_accepted"] == 0.0
    assert k1["translation_mm_median"] == pytest.approx(150.0, abs=0.01)
    assert r["other_accepted"] == pytest.approx(0.1, abs=1e-4)
    # Against the expert's keyposes alone the first grasps are 40 and 80 cm off.
    strict = validate.summarise(policy.Inference(pred, pred[:, :3]), samples, 4, 2)
    assert strict["per_keyframe"][0]["translation_mm_median"] == pytest.approx(600.0, abs=0.01)
    assert strict["other_accepted"] == 0.0


def test_validate_reads_the_held_out_demos(compiled, demos):
    # The untrained tiny policy on demo 1 of each task: 3 keyframes each, every figure finite
    # and in range, and a row a task in the table.
    cfg, *_ = compiled
    val = validate.validate(init_state(cfg).params, cfg, demos, cfg.train.task_list, first=1, count=1, vocab=VOCAB)
    assert set(val) == {"push_buttons", "stack_blocks"}
    for r in val.values():
        assert r["samples"] == 3 and r["demos"] == 1
        assert np.isfinite(r["translation_mm_median"]) and 0 <= r["within_10mm"] <= 1
        assert 0 <= r["rotation_deg_median"] <= 180 and 0 <= r["gripper_accuracy"] <= 1
    table = validate.markdown_table(val)
    assert table.count("\n| push_buttons (3) |") == 1 and table.count("\n| stack_blocks (3) |") == 1
