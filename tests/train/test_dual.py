"""The dual-stream variants C-F: what each variant computes and trains, the clips of training
and of the evaluation's ring buffer, the four-view search, and the refusal of another
variant's parameters.

Demos are test_train's synthetic ones (four 16 x 16 cameras on a plane) with motion frames
added (each frame's index written into one pixel, the wrist camera moving along x), so clip
order is readable; GLC and the dynamic camera are shrunk to 32 px through dynamic.gaze_set.
"""

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax import geometry as geo
from cpjax.errors import BadInput
from cpjax.nets import glc as glclib
from cpjax.nets import policy
from cpjax.render import cameras as camlib
from cpjax.render import egocentric as eg
from cpjax.render import heatmap as hmlib
from cpjax.sim import dataset
from cpjax.train import checkpoint, data, gaze_presets, ring
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.evaluate import evaluate
from cpjax.train.state import init_state
from cpjax.train.step import make_train_step, prepare_one

sys.path.insert(0, str(Path(__file__).parent))
from test_train import VOCAB, _episode, tiny_config

T_MOTION = 5  # frames a motion: cpu_tiny's 125 substeps recorded every 25
GAZE_SET = "ego.size=32;gaze.glc.image_size=32"  # GLC's cpu_tiny at 32 px: a 2 x 2 token grid, 8 x 8 saliency


def dual_config(variant, **train):
    cfg = tiny_config(**train)
    return dataclasses.replace(cfg, variant=variant, dynamic=dataclasses.replace(cfg.dynamic, gaze_set=GAZE_SET))


def _dual_episode(rng, n_kf=3, k=4):
    """test_train's synthetic demo with every camera along each motion: the keyframe's images,
    frame f of the demo (motion k's frame t is f = k T + t + 1; the first observation is 0)
    written into camera 0's pixel (0, 0), the wrist camera 1 mm further along x each frame."""
    ep = _episode(rng, n_kf, k)
    f = 1 + np.arange(k * T_MOTION).reshape(k, T_MOTION)
    rgb = np.broadcast_to(ep["rgb"][:, None], (k, T_MOTION) + ep["rgb"].shape[1:]).copy()
    rgb[:, :, 0, 0, 0, 0] = f
    ep["rgb"][:, 0, 0, 0, 0] = 0
    c2w = np.broadcast_to(ep["cam2world"][:, None], (k, T_MOTION, 4, 4, 4)).copy()
    c2w[:, :, eg.WRIST, 0, 3] += 0.001 * f
    ep.update(motion_rgb=rgb, motion_depth=np.broadcast_to(ep["depth"][:, None], (k, T_MOTION) + ep["depth"].shape[1:]).copy(),
              motion_intrinsics=np.broadcast_to(ep["intrinsics"][:, None], (k, T_MOTION, 4, 3, 3)).copy(),
              motion_cam2world=c2w, motion_proprio=np.broadcast_to(ep["proprio"][:, None], (k, T_MOTION, 11)).copy(),
              ee_pos=np.zeros((k, T_MOTION, 3), np.float32))
    return ep


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("dual") / "demos"
    with dataset.DatasetWriter(path) as w:
        for task, instr in (("push_buttons", "push the red button"), ("stack_blocks", "stack 2 red blocks")):
            eps = [_dual_episode(rng) for _ in range(2)]
            arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
            arrays["instruction"] = np.array([instr] * 2)
            arrays["episode"] = np.arange(2, dtype=np.int32)
            w.add_shard(task, arrays)
    return path


def test_variants_are_the_papers_rows():
    """Table 2: C trains GLC with the policy and uses its heatmap; D freezes a pretrained GLC
    and reads its features only; E adds the heatmap; F adds L_cgc to E. A and B have no
    dynamic view; B and F train L_cgc."""
    specs = {v: gaze_presets.dynamic_spec(dual_config(v)) for v in cfgmod.VARIANTS}
    assert specs["A"] is None and specs["B"] is None
    assert (specs["C"].trainable, specs["C"].heatmap) == (True, True)
    assert (specs["D"].trainable, specs["D"].heatmap) == (False, False)
    assert (specs["E"].trainable, specs["E"].heatmap) == (False, True)
    assert specs["F"] == specs["E"]
    assert [v for v in cfgmod.VARIANTS if cfgmod.cgc_stages(dual_config(v))[0]] == ["B", "F"]
    assert specs["E"].size == 32 and specs["E"].grid == 2 and specs["E"].glc.frames == 8


def test_clips_of_training_samples_are_the_frames_before_each_keyframe(demos):
    """The clip of the observation before keyframe k is the 8 instants up to it: keyframe 0's
    is the first observation 8 times, keyframe 1's the first observation 3 times and motion
    0's 5 frames, keyframe 2's motion 0's last 3 and motion 1's 5 (frame indices read back
    from the pixel each frame carries)."""
    cfg = dual_config("E")
    spec = gaze_presets.dynamic_spec(cfg)
    samples, _, frames = data.load_training(demos, cfg, VOCAB)
    assert samples.clip.shape == (len(samples.action), 8)
    seen = frames.rgb[samples.clip][:, :, 0, 0, 0, 0]  # [N, 8] frame indices
    np.testing.assert_array_equal(seen[:3], [[0] * 8, [0, 0, 0, 1, 2, 3, 4, 5], [3, 4, 5, 6, 7, 8, 9, 10]])
    assert frames.virtual.shape == (len(frames.rgb), 4, 4)
    # The virtual camera follows the wrist with the lag along the demo's frames.
    wrist = frames.cam2world[:11, eg.WRIST]
    want = eg.virtual_poses(jnp.asarray(wrist), cfg.sim.control.record_every, spec.ego, eg.video_key(jnp.int32(0)))
    np.testing.assert_allclose(frames.virtual[:11], want, atol=1e-6)


def test_ring_buffer_holds_the_last_frames_in_order_across_keyframes(demos):
    """The evaluation's ring gives the policy what training gave it: rolled through one demo's
    motions it holds, before each keyframe, the training sample's clip frame for frame
    (images and cameras bit for bit, the virtual camera's positions to float rounding; its
    look offset is drawn from another key at evaluation)."""
    cfg = dual_config("E")
    spec = gaze_presets.dynamic_spec(cfg)
    every = cfg.sim.control.record_every
    samples, _, frames = data.load_training(demos, cfg, VOCAB)
    d = dataset.load_task(demos, "push_buttons")
    key = jax.random.PRNGKey(3)
    r = ring.ring_start(d["rgb"][0, 0], d["depth"][0, 0], d["intrinsics"][0, 0], d["cam2world"][0, 0], key, 8, spec.ego, every)
    for k in range(3):  # demo 0 has 3 keyframes: samples 0, 1, 2
        want = jax.tree.map(lambda x: x[samples.clip[k]], frames)
        np.testing.assert_array_equal(r.rgb[:, 0, 0, 0, 0], want.rgb[:, 0, 0, 0, 0])
        for name in ("rgb", "depth", "intrinsics", "cam2world"):
            np.testing.assert_array_equal(getattr(r, name), getattr(want, name))
        np.testing.assert_allclose(r.virtual[:, :3, 3], want.virtual[:, :3, 3], atol=1e-6)
        r = ring.ring_push(r, d["motion_rgb"][0, k], d["motion_depth"][0, k], d["motion_intrinsics"][0, k],
                           d["motion_cam2world"][0, k], key, spec.ego, every)
    assert r.rgb.shape[0] == 8 and list(np.asarray(r.rgb[:, 0, 0, 0, 0])) == [8, 9, 10, 11, 12, 13, 14, 15]


@pytest.fixture(scope="module")
def frozen():
    return glclib.init_glc(jax.random.PRNGKey(7), gaze_presets.dynamic_spec(dual_config("E")).glc)


@pytest.mark.parametrize("variant", ["C", "D", "E", "F"])
def test_each_variants_step_compiles_once_and_only_c_updates_glc(demos, frozen, variant):
    """Three steps: one compile; D-F's frozen GLC comes back bit for bit (it has no optimizer
    state: the state's LAMB moments hold no GLC leaf) while the dynamic view's projection
    trains; C's own GLC, among its parameters, changes."""
    cfg = dual_config(variant, steps=3)
    spec = gaze_presets.dynamic_spec(cfg)
    samples, index, frames = data.load_training(demos, cfg, VOCAB)
    mesh = make_mesh()
    state = init_state(cfg, None if spec.trainable else frozen)
    before = jax.tree.map(np.asarray, state)
    step = make_train_step(cfg, mesh, state.params)
    state = replicate(state, mesh)
    samples, index, frames = replicate(samples, mesh), replicate(index, mesh), replicate(frames, mesh)
    for _ in range(3):
        state, m = step(state, samples, index, frames)
        assert bool(m["finite"])
    assert step._cache_size() == 1
    changed = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    assert changed(before.params.dyn, state.params.dyn)
    if variant == "C":
        assert state.frozen is None and changed(before.params.glc, state.params.glc)
    else:
        assert state.params.glc is None
        assert not changed(before.frozen, state.frozen) and not changed(frozen, state.frozen)
        # LAMB keeps two moments a parameter leaf and a step count, and no more: nothing of GLC's.
        extra = lambda st: len(jax.tree.leaves(st.opt_state)) - 2 * len(jax.tree.leaves(st.params))  # noqa: E731
        assert extra(state) == extra(init_state(dual_config("A")))
    assert ("dyn1" in m) == spec.heatmap


def test_variant_d_computes_no_heatmap(demos, frozen, monkeypatch):
    """D reads GLC's encoder only: its forward pass traces with GLC's decoder (the saliency,
    H_4's source) made to fail, has no heat conv and gives no dynamic heatmap, while E's
    needs the decoder. Traced abstractly (jax.eval_shape): what runs is decided at trace time,
    and nothing need compile."""
    outs = {}
    for v in ("D", "E"):
        cfg = dual_config(v)
        samples, _, frames = data.load_training(demos, cfg, VOCAB)
        b = jax.tree.map(lambda x: x[:2], samples)
        clips = jax.tree.map(lambda x: x[b.clip], frames)
        prep = jax.eval_shape(jax.vmap(lambda k, s, f: prepare_one(k, s, cfg, frames=f)),
                              jax.random.split(jax.random.PRNGKey(0), 2), b, clips)
        params = jax.eval_shape(lambda: init_state(cfg, frozen).params)
        fwd = lambda: jax.eval_shape(lambda p, pr: policy.forward_train(  # noqa: E731
            p, pr.views1, pr.views2, pr.proprio, b.tokens, b.token_mask, pr.uv2, pr.rot_bins, cfg.net, dyn=pr.dyn,
            glc_params=frozen, spec=gaze_presets.dynamic_spec(cfg)), params, prep)
        with monkeypatch.context() as mp:
            mp.setattr(glclib, "decoder_plan", lambda c: (_ for _ in ()).throw(AssertionError("decoder ran")))
            if v == "D":
                outs[v] = fwd()
            else:
                with pytest.raises(AssertionError, match="decoder ran"):
                    fwd()
        if v == "D":
            assert params.dyn.heat is None and prep.dyn.clip1 is None and prep.dtarget is None
    assert outs["D"].dheat1 is None and outs["D"].dheat2 is None


def test_four_view_search_picks_a_planted_peak_in_the_dynamic_view():
    """Two points P and Q peak in every static view, Q slightly higher: the three views pick
    Q. A dynamic view that sees both apart and peaks at P's pixel turns the search to P."""
    s = 16
    cams = camlib.static_cameras(s)
    g = np.asarray(hmlib.candidate_grid(cams, s))  # [3, G] candidate coordinates a cube axis
    p, q = g[[0, 1, 2], [3, 4, 5]], g[[0, 1, 2], [10, 11, 12]]
    heat = np.zeros((3, s, s), np.float32)
    for pt, logit in ((p, 5.0), (q, 5.05)):
        uv = np.asarray(hmlib.project_point(cams, jnp.asarray(pt))[0])
        for v in range(3):
            heat[v, int(round(uv[v, 1])), int(round(uv[v, 0]))] = logit
    c2w = np.asarray(geo.look_at(np.array([0.2, -1.4, 1.6]), np.array([0.2, 0.0, 1.0])), np.float32)  # world metres
    dcam = camlib.dynamic_camera(jnp.asarray(c2w), 90.0, 32)
    (uv_p,), _ = hmlib.project_point(dcam, jnp.asarray(p))
    (uv_q,), _ = hmlib.project_point(dcam, jnp.asarray(q))
    assert np.linalg.norm(np.asarray(uv_p - uv_q)) > 4  # the dynamic view sees them apart
    dheat = np.zeros((32, 32), np.float32)
    r, c = int(round(float(uv_p[1]))), int(round(float(uv_p[0])))
    dheat[r - 1:r + 2, c - 1:c + 2] = 8.0
    np.testing.assert_allclose(policy._point(cams, jnp.asarray(heat)), q, atol=1e-6)
    np.testing.assert_allclose(policy._point(cams, jnp.asarray(heat), dcam, jnp.asarray(dheat)), p, atol=1e-6)


def test_another_variants_checkpoint_is_refused_in_one_line(tmp_path, frozen):
    """An A checkpoint does not restore as E (the config's variant differs), and A's
    parameters given to E's evaluation are refused before anything compiles, each in one
    line."""
    a, e = dual_config("A"), dual_config("E")
    checkpoint.save(tmp_path / "ck", init_state(a), a)
    with pytest.raises(checkpoint.CheckpointError) as err:
        checkpoint.restore(tmp_path / "ck", init_state(e, frozen), e)
    assert "variant" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(BadInput) as err:
        evaluate(init_state(a).params, e, ("push_buttons",), 1, 1, glc_params=frozen)
    assert "variant E" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(BadInput, match="frozen GLC"):
        evaluate(init_state(e, frozen).params, e, ("push_buttons",), 1, 1)
