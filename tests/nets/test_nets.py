"""Networks: output shapes of every module, the tokenizer over the task vocabulary, convex
upsampling's definition, the heatmap head following a planted target, overfitting a handful of
samples, bf16 compute."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import optim
from cpjax.losses import soft_cross_entropy
from cpjax.nets import heads, layers, mvt, policy, text
from cpjax.schema import PROPRIO, words
from cpjax.sim.tasks import REAL_TASKS, TASKS, vocabulary

CFG = mvt.NetConfig(image_size=16, patch=4, width=32, heads=2, depth_view=1, depth_joint=1, im_channels=8,
                    text_len=8, text_depth=1, head_hidden=16)
KEY = jax.random.PRNGKey(0)


def test_layer_shapes():
    k1, k2, k3 = jax.random.split(KEY, 3)
    x = jax.random.normal(k1, (2, 5, 32))
    assert layers.linear(layers.init_linear(k2, 32, 7), x).shape == (2, 5, 7)
    assert layers.mlp(layers.init_mlp(k2, 32, 64), x).shape == (2, 5, 32)
    assert layers.attention(layers.init_attention(k2, 32, 4, 8), x, 4).shape == (2, 5, 32)
    st = layers.init_blocks(k3, 3, 32, 4, 8)
    assert st.attn.qkv.w.shape == (3, 32, 96)  # stacked: a leading layer axis
    assert layers.blocks(st, x, 4, jnp.ones((2, 5), bool)).shape == (2, 5, 32)
    img = jax.random.normal(k1, (2, 8, 8, 3))
    assert layers.conv(layers.init_conv(k2, 3, 3, 6), img).shape == (2, 8, 8, 6)
    assert layers.conv(layers.init_conv(k2, 4, 3, 6), img, stride=4, padding="VALID").shape == (2, 2, 2, 6)
    assert layers.group_norm(layers.init_norm(3), img, groups=1).shape == img.shape


def test_layer_norm_and_group_norm_normalise():
    # Layer norm: each row has mean 0 and standard deviation 1 (biased, as it divides by the
    # variance over the row; eps = 1e-5 against a variance of 9 moves it by under 1e-5).
    x = jax.random.normal(KEY, (4, 16)) * 3 + 5
    y = layers.layer_norm(layers.init_norm(16), x)
    np.testing.assert_allclose(jnp.mean(y, -1), 0, atol=1e-5)
    np.testing.assert_allclose(jnp.std(y, -1), 1, atol=1e-3)
    # Group norm over [H, W, C/groups]: with 4 groups of 3 channels, each group of each image
    # has mean 0 and std 1, whatever the group's own offset and scale; a single channel of a
    # group does not (its share of the group's spread is its own), so the statistics are the
    # group's, not the channel's nor the whole image's.
    scale = jnp.repeat(jnp.array([1.0, 4.0, 0.5, 10.0]), 3)
    offset = jnp.repeat(jnp.array([-3.0, 0.0, 7.0, 100.0]), 3)
    noise = jax.random.normal(KEY, (2, 5, 6, 12)).at[..., 0].multiply(3.0)  # channel 0 spreads 3x its group-mates
    img = noise * scale + offset
    g = layers.group_norm(layers.init_norm(12), img, groups=4).reshape(2, 5, 6, 4, 3)
    np.testing.assert_allclose(jnp.mean(g, (1, 2, 4)), 0, atol=1e-5)
    np.testing.assert_allclose(jnp.std(g, (1, 2, 4)), 1, atol=1e-3)
    # Group 0's variance is (9 + 1 + 1) / 3 of its channels' spreads: channel 0 leaves with
    # a standard deviation of 3 / sqrt(11 / 3) = 1.57, the other two with 0.52.
    np.testing.assert_allclose(jnp.std(g[..., 0, 0]), 3 / np.sqrt(11 / 3), rtol=0.1)
    # The learnt scale and bias apply per channel after the normalisation.
    p = layers.Norm(jnp.full(12, 2.0), jnp.arange(12.0))
    g2 = layers.group_norm(p, img, groups=4)
    np.testing.assert_allclose(g2, 2.0 * g.reshape(2, 5, 6, 12) + jnp.arange(12.0), rtol=1e-5, atol=1e-4)


def test_attention_mask_hides_padding():
    # Changing a masked-out token must not change any output.
    p = layers.init_attention(KEY, 16, 2, 8)
    x = jax.random.normal(KEY, (1, 4, 16))
    mask = jnp.array([[True, True, True, False]])
    y1 = layers.attention(p, x, 2, mask)
    y2 = layers.attention(p, x.at[0, 3].set(100.0), 2, mask)
    np.testing.assert_allclose(y1[0, :3], y2[0, :3], atol=1e-5)


def test_convex_upsample_of_a_constant_is_the_constant():
    # Every fine pixel is a convex combination of coarse neighbours: a constant map stays
    # constant (up to the zero padding at the border, so check the interior).
    vals = jnp.full((1, 4, 4, 2), 3.0)
    wts = jax.random.normal(KEY, (1, 4, 4, 9 * 4 * 4))
    up = layers.convex_upsample(vals, wts, 4)
    assert up.shape == (1, 16, 16, 2)
    np.testing.assert_allclose(up[0, 4:12, 4:12], 3.0, rtol=1e-6)
    # With all weight on the centre neighbour it is nearest-neighbour upsampling.
    centre = jnp.zeros((1, 4, 4, 4, 4, 9)).at[..., 4].set(1e4).reshape(1, 4, 4, -1)
    v = jax.random.normal(KEY, (1, 4, 4, 1))
    np.testing.assert_allclose(layers.convex_upsample(v, centre, 4)[0, :, :, 0],
                               jnp.repeat(jnp.repeat(v[0, :, :, 0], 4, 0), 4, 1), rtol=1e-5)


def test_tokenizer_gives_every_task_word_its_own_id():
    every = {w for t in (*TASKS.values(), *REAL_TASKS.values()) for v in range(t.n_variations)
             for w in words(t.instruction(v))}
    vocab = vocabulary()
    assert set(vocab) == every and len(vocab) == len(every)
    # The real-world tasks' words come after RLBench's: registering them changed no earlier id.
    rlbench = {w for t in TASKS.values() for v in range(t.n_variations) for w in words(t.instruction(v))}
    assert set(vocab[:len(rlbench)]) == rlbench
    tok, mask = text.tokenize(["Push the maroon button, then the blue button", "unheard"], 8, CFG.text_vocab, vocab)
    assert tok.shape == (2, 8) and mask[0].sum() == 8 and mask[1].sum() == 1
    assert tok[0, 0] == vocab.index("push") + 2 and tok[0, 1] == tok[0, 5]  # "the" twice, one id
    assert tok[1, 0] == text.UNKNOWN
    with pytest.raises(ValueError, match="text_len=3"):
        text.tokenize(["push the maroon button"], 3, CFG.text_vocab, vocab)
    with pytest.raises(ValueError, match="text_vocab=8"):
        text.tokenize(["push"], 3, 8, vocab)


def test_text_encoder_shapes_and_padding_invariance():
    p = text.init_text(KEY, CFG.text_vocab, 8, 32, 1, 2)
    tok, mask = text.tokenize(["push the red button"], 8, CFG.text_vocab, vocabulary())
    y = text.encode_text(p, jnp.asarray(tok), jnp.asarray(mask), 2)
    assert y.shape == (1, 8, 32)
    tok2 = tok.copy()
    tok2[0, 6] = 77  # a padding position's id changes but it stays masked out
    y2 = text.encode_text(p, jnp.asarray(tok2), jnp.asarray(mask), 2)
    np.testing.assert_allclose(y[0, :4], y2[0, :4], atol=1e-5)


def _inputs(b=2):
    k1, k2 = jax.random.split(KEY)
    views = jax.random.normal(k1, (b, 3, 16, 16, 10))
    tok, mask = text.tokenize(["push the red button"] * b, CFG.text_len, CFG.text_vocab, vocabulary())
    return views, jnp.ones((b, 4)), jnp.asarray(tok), jnp.asarray(mask)


def test_mvt_heads_and_policy_shapes():
    params = policy.init_policy(KEY, CFG)
    views, proprio, tok, mask = _inputs()
    lang = policy.encode(params, tok, mask, CFG)
    o = mvt.mvt(params.stage1, views, proprio, lang, mask, CFG)
    assert o.heatmap.shape == (2, 3, 16, 16) and o.feats.shape == (2, 3, 4, 4, 8)
    pooled = heads.pool_features(o.feats, o.heatmap, jnp.full((2, 3, 2), 7.5), CFG.patch)
    assert pooled.shape == (2, 3 * 3 * 8)
    h = heads.heads(params.heads, pooled, CFG)
    assert h.rot.shape == (2, 3, 72) and h.gripper.shape == (2, 2) and h.collision.shape == (2, 2)
    out = policy.forward_train(params, views, views, proprio, tok, mask, jnp.zeros((2, 3, 2)),
                               jnp.zeros((2, 3), jnp.int32), CFG)
    assert out.heat1.shape == out.heat2.shape == (2, 3, 16, 16)
    with pytest.raises(ValueError, match="views must be"):
        mvt.mvt(params.stage1, views[:, :, :8, :8], proprio, lang, mask, CFG)
    # The joint layers see the language padding (a suffix of the sequence) as absent: changing
    # a padded position's features changes no heatmap.
    lang2 = lang.at[:, -1].set(50.0)
    o2 = mvt.mvt(params.stage1, views, proprio, lang2, mask, CFG)
    np.testing.assert_allclose(o2.heatmap, o.heatmap, atol=1e-5)


def test_hand_pose_reaches_the_network_only_when_asked():
    """With net.hand_pose the hand's pose (schema.PROPRIO's hand_pos and hand_quat) changes the heatmaps; without it,
    RVT-2's four entries are all the network reads. A proprioception without the pose, or of
    the wrong width, is refused by name."""
    views, p4, tok, mask = _inputs()
    pose = jnp.array([[0.3, 0.1, 0.9, 0.0, 1.0, 0.0, 0.0], [0.2, -0.2, 1.0, 0.0, 0.9239, 0.3827, 0.0]])
    p11 = jnp.concatenate([p4, pose], -1)
    p11b = p11.at[:, PROPRIO["hand_pos"]].add(jnp.array([0.1, 0.0, 0.0]))
    p11b = p11b.at[:, PROPRIO["hand_quat"]].set(jnp.array([0.0, 0.0, 1.0, 0.0]))
    for hand in (False, True):
        cfg = dataclasses.replace(CFG, hand_pose=hand)
        params = policy.init_policy(KEY, cfg)

        def heat(pr, cfg=cfg, params=params):
            lang = policy.encode(params, tok, mask, cfg)
            return mvt.mvt(params.stage1, views, policy.proprio_input(pr, cfg), lang, mask, cfg).heatmap

        assert policy.proprio_input(p11, cfg).shape == (2, cfg.proprio_size)
        moved = float(jnp.max(jnp.abs(heat(p11) - heat(p11b))))
        assert (moved > 1e-4) == hand, moved
    with pytest.raises(ValueError, match="proprioception has 4 values, the layout has 11"):
        policy.proprio_input(p4, cfg)
    with pytest.raises(ValueError, match="proprio must be"):
        mvt.mvt(params.stage1, views, p4, policy.encode(params, tok, mask, cfg), mask, cfg)


def test_pointwise_group_norm_is_the_conv_then_the_norm():
    # The stem's 1x1 conv + group norm from the input's moments is the conv followed by the
    # norm: equal in float32 (values, and gradients for the weights and the norm), and in
    # bf16 no farther from the float32 result than the two-step form in bf16 is.
    k = jax.random.split(KEY, 4)
    pc = layers.Conv(layers.init_conv(k[0], 1, 10, 64).w, jax.random.normal(k[3], (64,)))
    pn = layers.Norm(1 + 0.1 * jax.random.normal(k[1], (64,)), 0.1 * jax.random.normal(k[2], (64,)))
    x = jax.random.uniform(k[2], (3, 16, 16, 10)) * jnp.arange(1, 11) + 2.0  # channels of unlike scales, off zero

    def two_step(pc, pn, x):
        return layers.group_norm(pn, layers.conv(pc, x), groups=4)

    def folded(pc, pn, x):
        return layers.pointwise_group_norm(pc, pn, x, groups=4)

    ref = two_step(pc, pn, x)
    np.testing.assert_allclose(folded(pc, pn, x), ref, atol=1e-5)
    tgt = jax.random.normal(k[0], ref.shape)
    g_ref, g_new = (jax.grad(lambda a, b, f=f: jnp.sum(jnp.sin(f(a, b, x)) * tgt), argnums=(0, 1))(pc, pn)
                    for f in (two_step, folded))
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_new)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * np.abs(a).max())
    lo = [layers.cast(t, jnp.bfloat16) for t in (pc, pn, x)]
    err_two, err_new = (float(jnp.max(jnp.abs(f(*lo).astype(jnp.float32) - ref))) for f in (two_step, folded))
    assert err_new <= 1.1 * err_two, (err_new, err_two)


def test_remat_and_unrolled_blocks_change_memory_not_gradients():
    # Recomputing the stem and the blocks in the backward pass, the stem alone, the blocks
    # but their matmuls, or running the blocks as a Python loop instead of a scan is the same
    # function: the same gradients to
    # float rounding, while XLA stores fewer activations the more is recomputed.
    cfg = dataclasses.replace(CFG, depth_view=2, depth_joint=2)
    params = policy.init_policy(KEY, cfg)
    views, proprio, tok, mask = _inputs()
    lang = policy.encode(params, tok, mask, cfg)
    variants = {"none": {"remat": False}, "all": {"remat": True}, "stem": {"remat": True, "remat_blocks": False},
                "all_loop": {"remat": True, "scan_blocks": False}, "dots": {"remat": True, "remat_policy": "dots"}}

    def loss(p, name):
        return jnp.sum(mvt.mvt(p, views, proprio, lang, mask, dataclasses.replace(cfg, **variants[name])).heatmap ** 2)

    # The residuals a backward pass keeps are the leaves of the vjp closure (shapes only).
    saved = {r: sum(x.size for x in jax.eval_shape(lambda p, r=r: jax.tree.leaves(jax.vjp(lambda q: loss(q, r), p)[1]),
                                                   params.stage1)) for r in variants}
    grads = {r: jax.jit(jax.grad(lambda p, r=r: loss(p, r)))(params.stage1) for r in variants}
    for r in variants:
        for a, b in zip(jax.tree.leaves(grads["none"]), jax.tree.leaves(grads[r])):
            a, b = np.asarray(a), np.asarray(b)
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * np.abs(a).max(), err_msg=r)
    assert saved["all"] < 0.5 * saved["none"] and saved["all"] < saved["stem"] < saved["none"], saved
    assert saved["all_loop"] == saved["all"], saved
    # Keeping the blocks' matmul outputs stores more than recomputing them, less than
    # recomputing only the stem (which stores every activation of the blocks).
    assert saved["all"] < saved["dots"] < saved["stem"], saved
    with pytest.raises(ValueError, match="remat_policy"):
        mvt.mvt(params.stage1, views, proprio, lang, mask, dataclasses.replace(cfg, remat=True, remat_policy="most"))


def test_geglu_is_the_split_matmul_and_its_backward_concatenates_nothing():
    # Two matmuls on W1's halves are the one matmul split, and their backward adds the two
    # input gradients where a split's backward would first concatenate the halves'
    # cotangents into a [..., 2 H] buffer (at the paper's sizes 411 MB a layer at batch 64).
    p = layers.init_mlp(KEY, 16, 32)
    x = jax.random.normal(jax.random.PRNGKey(1), (4, 8, 16))
    a, gate = jnp.split(layers.linear(p.w1, x), 2, axis=-1)
    np.testing.assert_allclose(layers.mlp(p, x), layers.linear(p.w2, a * jax.nn.gelu(gate)), rtol=1e-5, atol=1e-6)
    grad_x = jax.jit(jax.grad(lambda x: jnp.sum(layers.mlp(p, x) ** 2)))
    hlo = grad_x.lower(x).compile().as_text()
    assert not [ln for ln in hlo.splitlines() if "concatenate(" in ln and "[4,8,64]" in ln], hlo


def test_attention_qkv_is_the_split_projection_and_its_backward_pads_no_activation():
    # Three matmuls on thirds of the qkv weight are the one [B, T, 3, N, H] projection sliced,
    # and the input gradient's backward pads no activation-sized cotangent back to 3 N H (the
    # sliced form pads each of dq, dk and dv to [B, T, 3, N, H]); only the weight's and bias's
    # gradients are padded, which are parameter-sized.
    b, t, d, n, h = 2, 6, 16, 2, 8
    p = layers.init_attention(KEY, d, n, h)
    x = jax.random.normal(jax.random.PRNGKey(1), (b, t, d))
    qkv = layers.linear(p.qkv, x).reshape(b, t, 3, n, h)
    y = jax.nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2])
    np.testing.assert_allclose(layers.attention(p, x, n), layers.linear(p.out, y.reshape(b, t, -1)),
                               rtol=1e-5, atol=1e-6)
    grad = jax.jit(jax.grad(lambda p, x: jnp.sum(layers.attention(p, x, n) ** 2), argnums=(0, 1)))
    hlo = grad.lower(p, x).compile().as_text()
    pads = [ln for ln in hlo.splitlines() if " pad(" in ln]
    assert pads and not [ln for ln in pads if f"[{b},{t}," in ln], pads


def test_rotation_heads_are_autoregressive():
    # y's logits depend on x's bin, z's on x's and y's: teacher forcing with other bins
    # changes y and z but never x.
    p = heads.init_heads(KEY, CFG)
    pooled = jax.random.normal(KEY, (1, 72))
    a = heads.heads(p, pooled, CFG, jnp.array([[1, 2, 3]]))
    b = heads.heads(p, pooled, CFG, jnp.array([[40, 2, 3]]))
    np.testing.assert_array_equal(a.rot[:, 0], b.rot[:, 0])
    assert not np.allclose(a.rot[:, 1], b.rot[:, 1]) and not np.allclose(a.rot[:, 2], b.rot[:, 2])


def test_decay_mask_skips_biases_and_norms():
    params = policy.init_policy(KEY, CFG)
    mask = policy.decay_mask(params)
    assert mask.stage1.to_width.w and not mask.stage1.to_width.b
    assert mask.stage1.view_blocks.attn.qkv.w and not mask.stage1.view_blocks.norm1.scale  # stacked [L, D]
    assert layers.stacked_flags(params).stage1.view_blocks.mlp.w1.w and not layers.stacked_flags(params).heads.rot_x.w


def _fit(cfg, targets_uv, steps=150):
    """Fit stage 1 alone on two fixed random inputs whose targets sit at `targets_uv`."""
    from cpjax.losses import gaussian_heatmap

    p = mvt.init_mvt(KEY, cfg)
    tp = text.init_text(KEY, cfg.text_vocab, cfg.text_len, cfg.width, 1, cfg.heads)
    views, proprio, tok, mask = _inputs()
    tgt = gaussian_heatmap(jnp.asarray(targets_uv, jnp.float32), 16, 16)  # [2, 3, 16, 16]

    def loss(p):
        lang = text.encode_text(tp, tok, mask, cfg.heads, cfg.dtype)
        h = mvt.mvt(p, views, proprio, lang, mask, cfg).heatmap
        return jnp.mean(soft_cross_entropy(h.reshape(2, 3, -1), tgt.reshape(2, 3, -1))), h

    # Cosine decay to zero: the fit settles into its minimum instead of ending on a step of a
    # constant-rate walk, so the end state does not hang on float-level details of the net.
    opt = optim.lamb(optim.warmup_cosine(2e-2, 0, steps), stacked=layers.stacked_flags(p))

    @jax.jit
    def step(p, s):
        (l, h), g = jax.value_and_grad(loss, has_aux=True)(p)
        u, s = opt.update(g, s, p)
        return optim.apply_updates(p, u), s, l, h

    s = opt.init(p)
    for _ in range(steps):
        p, s, l, h = step(p, s)
    entropy = jnp.mean(-jnp.sum(jnp.where(tgt > 0, tgt * jnp.log(jnp.where(tgt > 0, tgt, 1.0)), 0.0), axis=(-2, -1)))
    return float(l), float(entropy), np.asarray(h)


@pytest.mark.parametrize("bf16", [False, True])
def test_heatmap_peak_follows_a_planted_target_and_overfits(bf16):
    # Two samples, targets at different pixels in every view: after fitting, each view's
    # predicted distribution is centred on its own target (its mean within 0.5 px, its argmax
    # within one pixel: the Gaussian's neighbours are within 20% of its peak), so the peak moves
    # with the target rather than sitting at a learnt bias.
    # The soft cross-entropy against a Gaussian target cannot go below the target's own
    # entropy (~3.5 nats for sigma 1.5 px with the 3-sigma cut-off), so "near zero" means the
    # excess, a KL divergence, near 0.
    cfg = dataclasses.replace(CFG, bf16=bf16)
    uv = np.array([[[3, 4], [12, 2], [8, 8]], [[11, 13], [2, 9], [5, 1]]])
    loss, entropy, h = _fit(cfg, uv)
    prob = jax.nn.softmax(h.reshape(2, 3, -1), -1).reshape(2, 3, 16, 16)
    rows, cols = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    mean_uv = np.stack([np.sum(prob * cols, (-2, -1)), np.sum(prob * rows, (-2, -1))], -1)
    np.testing.assert_array_less(np.abs(mean_uv - uv), 0.5)
    peak = np.stack(np.unravel_index(np.argmax(h.reshape(2, 3, -1), -1), (16, 16))[::-1], -1)
    np.testing.assert_array_less(np.abs(peak - uv), 1.5)
    assert loss - entropy < (0.1 if bf16 else 0.05), (loss, entropy)


def test_attention_key_length_equals_the_mask_and_auto_picks_xla_on_the_cpu():
    """kv_len (padding as a suffix, which cuDNN's fused attention takes) gives the same output
    as the equivalent mask; "auto" falls back to XLA's attention off the GPU and in float32."""
    p = layers.init_attention(KEY, 16, 2, 8)
    x = jax.random.normal(KEY, (3, 6, 16))
    kv_len = jnp.array([6, 4, 1], jnp.int32)
    mask = jnp.arange(6)[None] < kv_len[:, None]
    np.testing.assert_allclose(layers.attention(p, x, 2, kv_len=kv_len, impl="auto"), layers.attention(p, x, 2, mask),
                               atol=1e-6)
    assert layers.attention_impl("auto", jnp.float32, 64) == "xla"
    assert layers.attention_impl("auto", jnp.bfloat16, 64) == ("cudnn" if jax.default_backend() == "gpu" else "xla")
    with pytest.raises(ValueError, match="attention implementation"):
        layers.attention_impl("flash", jnp.bfloat16, 64)


def test_heat_conv_is_the_3d_convolution_it_replaces():
    """H_4's conv is computed as shifted sums (XLA's one-channel CPU convolution is ~180x
    slower); it must give conv3d's values and gradients, for weight, bias and input, on maps
    that are not symmetric (a wrong tap order or padding side would show)."""
    from cpjax.nets import dynamic, glc

    k1, k2, k3 = jax.random.split(KEY, 3)
    p = glc.Conv3D(jax.random.normal(k1, (4, 3, 3, 1, 1)), jnp.array([0.3]))
    sal = jax.random.normal(k2, (2, 4, 7, 9))
    ref = lambda p, x: glc.conv3d(p, x[..., None], (1, 1, 1), (0, 1, 1))[:, 0, :, :, 0]  # noqa: E731
    np.testing.assert_allclose(dynamic.heat_conv(p, sal), ref(p, sal), atol=1e-5)
    g = jax.random.normal(k3, (2, 7, 9))
    loss = lambda f: lambda p, x: jnp.sum(f(p, x) * g)  # noqa: E731
    for a, b in zip(jax.tree.leaves(jax.grad(loss(dynamic.heat_conv), (0, 1))(p, sal)),
                    jax.tree.leaves(jax.grad(loss(ref), (0, 1))(p, sal))):
        np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(ValueError, match="does not fit"):
        dynamic.heat_conv(p, sal[:, :3])
