"""Variant B: L_cgc in the train step.

The keypoints' features are the 3x3 conv's output sampled bilinearly (checked against a conv
that copies its input), the term's gradient reaches the conv and the encoder of the stage it
is on and nothing else, a batch without keypoints contributes 0 with finite gradients, the B
step compiles once and logs the term's parts, A and B start from the same parameters, and a
B checkpoint evaluates through the programs of an A one. The demos are test_train's synthetic
ones (a plane seen by four 16x16 cameras).
"""

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.nets import layers, policy
from cpjax.render import keypoints as kplib
from cpjax.train import checkpoint, data, retrieval, validate
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.state import init_state
from cpjax.train.step import cgc_term, keypoint_config, loss_fn, make_train_step, prepare_one

sys.path.insert(0, str(Path(__file__).parent))
from test_train import VOCAB, tiny_config, write_demos


def b_config(**train):
    return dataclasses.replace(tiny_config(**train), variant="B")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_demos(tmp_path_factory.mktemp("demos") / "d")


@pytest.fixture(scope="module")
def samples(demos):
    cfg = b_config()
    return data.load_samples(demos, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, VOCAB)


def test_keypoint_features_sample_the_conv_output_bilinearly():
    """With a conv that copies its input (centre tap the identity, bias 0), the features are
    the encoder map read bilinearly at the keypoints' token-grid positions: a pixel at a
    token's centre ((i + 0.5) patch - 0.5) reads that token, one halfway between two tokens
    their mean, one past the border the border token."""
    g, d, patch = 4, 3, 4
    enc = jax.random.normal(jax.random.PRNGKey(0), (1, 1, g, g, d))
    w = jnp.zeros((3, 3, d, d)).at[1, 1].set(jnp.eye(d))
    conv = layers.Conv(w, jnp.zeros((d,)))
    centre = lambda i: (i + 0.5) * patch - 0.5
    uv = jnp.array([[[[centre(2), centre(1)], [(centre(0) + centre(1)) / 2, centre(3)], [-5.0, centre(0)]]]])
    f = policy.keypoint_features(conv, enc, uv, patch)
    assert f.shape == (1, 1, 3, d) and f.dtype == jnp.float32
    e = np.asarray(enc[0, 0])
    np.testing.assert_allclose(f[0, 0, 0], e[1, 2], rtol=1e-5)  # (column 2, row 1)
    np.testing.assert_allclose(f[0, 0, 1], (e[3, 0] + e[3, 1]) / 2, rtol=1e-5)
    np.testing.assert_allclose(f[0, 0, 2], e[0, 0], rtol=1e-5)


def test_variants_a_and_b_start_from_the_same_parameters():
    """B adds the feature conv and nothing else: the same seed gives A's parameters bit for
    bit, and what inference reads of B (`for_inference`) has A's tree, so evaluation runs the
    same programs for both."""
    a, b = init_state(tiny_config()).params, init_state(b_config()).params
    assert a.cgc1 is None and a.cgc2 is None and b.cgc2 is None
    assert b.cgc1.w.shape == (3, 3, 32, 32)  # width -> width
    bi = policy.for_inference(b)
    assert jax.tree.structure(bi) == jax.tree.structure(a)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(bi)))
    b12 = init_state(b_config(cgc_stage2=True)).params
    assert b12.cgc2.w.shape == (3, 3, 32, 32) and not np.array_equal(b12.cgc1.w, b12.cgc2.w)


def _batch(samples, cfg, n=4):
    s = jax.tree.map(lambda x: jnp.asarray(x[:n]), samples[0])
    prep = jax.jit(jax.vmap(lambda k, x: prepare_one(k, x, cfg)))(jax.random.split(jax.random.PRNGKey(5), n), s)
    return s, prep


def test_cgc_gradient_reaches_the_conv_and_encoder_of_its_stages(samples):
    """d L_cgc / d params with both stages' terms: nonzero and finite on both feature convs and
    on both stages' encoders (the patch embedding and the transformer blocks), zero on the
    action heads and on the decoders (the upsampling convs), which L_cgc never reads; the
    keypoints exist (some valid in two views) so the term is not trivially 0."""
    cfg = b_config(cgc_stage2=True)
    params = init_state(cfg).params
    s, prep = _batch(samples, cfg)
    assert float(jnp.mean(jnp.sum(prep.kp1.valid[:, 0] & prep.kp1.valid[:, 1], -1))) > 1
    grads, metrics = jax.jit(jax.grad(lambda p: (lambda m: (m["cgc"], m))(loss_fn(p, s, prep, cfg)[1]), has_aux=True))(params)
    assert 0 < float(metrics["cgc"]) < 1
    np.testing.assert_allclose(metrics["cgc"], (metrics["cgc1"] + metrics["cgc2"]) / 2, rtol=1e-6)
    np.testing.assert_allclose(metrics["total"], metrics["action"] + cfg.train.cgc_weight * metrics["cgc"], rtol=1e-6)
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(grads))
    norm = lambda t: float(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(t))) ** 0.5
    for name in ("cgc1", "cgc2"):
        assert norm(getattr(grads, name)) > 0, name
    for st in (grads.stage1, grads.stage2):
        assert norm(st.patch) > 0 and norm(st.view_blocks) > 0 and norm(st.joint_blocks) > 0
        assert norm((st.heat1, st.heat2, st.mask1, st.mask2, st.feat)) == 0
    assert norm(grads.heads) == 0


def test_a_batch_without_keypoints_adds_zero(samples):
    """A batch whose keypoints are all invalid (an empty cloud gives none) has L_cgc = 0,
    keypoint counts 0 and every metric and gradient finite, never NaN."""
    cfg = b_config()
    feats = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 7, 5))
    none = kplib.Keypoints(jnp.zeros((2, 7, 3)), jnp.zeros((2, 3, 7, 2)), jnp.zeros((2, 3, 7), bool), jnp.zeros((2,), jnp.int32))
    (loss, m), g = jax.jit(jax.value_and_grad(lambda f: cgc_term(f, none, 1.0, cfg, "cgc1"), has_aux=True))(feats)
    assert float(loss) == 0 and float(m["cgc1_keypoints"]) == 0 and float(m["cgc1_covisible"]) == 0
    assert all(np.isfinite(float(v)) for v in m.values())
    assert bool(jnp.all(g == 0))


@pytest.fixture(scope="module")
def b_step(samples):
    cfg = b_config()
    mesh = make_mesh()
    state = replicate(init_state(cfg), mesh)
    return cfg, make_train_step(cfg, mesh, state.params), state, replicate(samples, mesh)


def test_b_step_compiles_once_and_logs_the_term(b_step):
    """Three B steps: one compile, every step finite, and the metrics carry L_cgc, each view
    pair's AP (in (0, 1]) and the keypoint counts, with total = L_action + lambda L_cgc."""
    cfg, step, state, (samples, index) = b_step
    for _ in range(3):
        state, m = step(state, samples, index)
        assert bool(m["finite"])
    assert step._cache_size() == 1
    m = {k: float(v) for k, v in m.items()}
    assert {"cgc", "cgc1", "cgc1_ap12", "cgc1_ap23", "cgc1_ap31", "cgc1_keypoints", "cgc1_covisible"} <= set(m)
    assert 0 <= m["cgc"] < 1 and m["cgc1_keypoints"] > 0
    assert all(0 <= m[f"cgc1_{p}"] <= 1 for p in ("ap12", "ap23", "ap31"))
    np.testing.assert_allclose(m["total"], m["action"] + m["cgc"], rtol=1e-5)


def test_b_checkpoint_records_the_variant_and_evaluates_without_keypoints(b_step, tmp_path):
    """A B checkpoint says variant B; restored from its own config it holds the conv, and its
    held-out predictions (`validate.predict`, the inference path evaluation runs) are those of
    the same parameters without the conv: inference needs no keypoints."""
    cfg, step, _, (samples, index) = b_step
    state, _ = step(replicate(init_state(cfg), make_mesh()), samples, index)
    checkpoint.save(tmp_path / "ck", state, cfg)
    back = checkpoint.config_of(tmp_path / "ck")
    assert back.variant == "B" and cfgmod.cgc_stages(back) == (True, False)
    restored = checkpoint.restore(tmp_path / "ck", init_state(back), back)
    assert restored.params.cgc1 is not None
    few = jax.tree.map(lambda x: np.asarray(x[:4]), samples)
    with_conv = validate.predict(restored.params, few, back, batch=4)
    without = validate.predict(policy.for_inference(restored.params), few, back, batch=4)
    np.testing.assert_array_equal(with_conv.action, without.action)
    assert np.isfinite(with_conv.action).all()


def test_pair_retrieval_counts_hits_and_ranks():
    """Four keypoints on a line 1 apart (zeta 0.5: each other one a negative). Identical
    features in both views: every query finds itself (top-1 1, AP 1). The gallery's features
    shifted by one (query i's best match is keypoint i + 1): top-1 0, and AP 1/2 where one
    negative outranks the match. A query invalid in the pair is not counted; a keypoint absent
    from the gallery's view is never a match."""
    pts = jnp.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    f = jnp.eye(4)
    ones = jnp.ones(4, bool)
    np.testing.assert_allclose(retrieval.pair_retrieval(f, f, pts, ones, ones, 0.5), [4, 4, 4, 4])
    shifted = jnp.roll(f, 1, axis=0)  # gallery j carries query j - 1's feature
    q, hits, near, ap = np.asarray(retrieval.pair_retrieval(f, shifted, pts, ones, ones, 0.5))
    assert (q, hits, near) == (4, 0, 0)
    # Query i's own gallery feature is e_(i-1): cosine 0, tied with the others but outranked by
    # gallery i + 1 (cosine 1): AP 1/2 for each.
    np.testing.assert_allclose(ap, 4 * 0.5)
    some = jnp.array([True, True, False, True])
    q, hits, _, _ = np.asarray(retrieval.pair_retrieval(f, f, pts, some, some, 0.5))
    assert (q, hits) == (3, 3)
    # Within zeta: a match one keypoint off counts when zeta covers the gap.
    _, _, near, _ = np.asarray(retrieval.pair_retrieval(f, shifted, pts, ones, ones, 1.5))
    assert near == 3  # query 3's best is gallery 0, three apart


def test_retrieval_of_a_b_checkpoint(b_step, demos, tmp_path, capsys):
    """`python -m cpjax.train.retrieval` on a B checkpoint: both feature sets, every figure in
    [0, 1], queries counted; a bad --count is one line, exit 2."""
    cfg, step, _, (samples, index) = b_step
    state, _ = step(replicate(init_state(cfg), make_mesh()), samples, index)
    checkpoint.save(tmp_path / "run" / "checkpoint", state, cfg, vocab=VOCAB)
    args = ["--ckpt", str(tmp_path / "run"), "--data", str(demos), "--first", "0", "--count", "2"]
    assert retrieval.main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["variant"] == "B" and out["samples"] == 12 and set(out) >= {"encoder", "conv"}
    for fs in ("encoder", "conv"):
        assert all(0 <= out[fs][k] <= 1 for k in ("top1", "top1_within_zeta", "ap"))
        assert sum(p["queries"] for p in out[fs]["pairs"].values()) > 0
    assert retrieval.main(args[:-1] + ["0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--count must be >= 1" in err, err


def test_keypoint_config_follows_the_train_fields():
    """The step's keypoints: M, NMS radius and mode from train.cgc_*, candidates co-visible in
    view 1 and at least one other view (L_cgc ranks each pair's shared keypoints)."""
    k = keypoint_config(b_config(cgc_keypoints=50, cgc_nms_radius=6, cgc_noisy=True))
    assert (k.num, k.nms_radius, k.mode, k.require_all) == (50, 6, "noisy", False)
    assert keypoint_config(b_config()).mode == "exact"


def test_a_checkpoint_older_than_the_cgc_fields_still_resumes(tmp_path):
    """A variant A checkpoint written before the train.cgc_* fields existed (its meta.json
    lacks them) reads them as their defaults (checkpoint.ADDED_FIELDS): it restores under
    today's config, for resuming as well as for evaluation."""
    cfg = tiny_config()
    checkpoint.save(tmp_path / "ck", init_state(cfg), cfg)
    meta_file = tmp_path / "ck" / "meta.json"
    meta = json.loads(meta_file.read_text())
    cgc_fields = [k for k in meta["config"] if k.startswith("train.cgc_")]
    assert len(cgc_fields) == 7
    for k in cgc_fields:
        del meta["config"][k]
    meta_file.write_text(json.dumps(meta))
    assert checkpoint.config_of(tmp_path / "ck") == cfg
    assert int(checkpoint.restore(tmp_path / "ck", init_state(cfg), cfg).step) == 0
