"""GLC (the dynamic-view stream's gaze network): shapes at every size, the Global-Local
Correlation mask against GLC's definition, pooling attention's grids, a jitted training step
at cpu_tiny, and the paper size's parameter count derived by hand."""

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax.losses import saliency_kl
from cpjax.nets import glc as G
from cpjax.nets import layers

KEY = jax.random.PRNGKey(0)
TINY = G.GLC_SIZES["cpu_tiny"]


def _abstract_params(cfg):
    return jax.eval_shape(lambda k: G.init_glc(k, cfg), KEY)


def _count(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


@pytest.mark.parametrize("name", list(G.GLC_SIZES))
@pytest.mark.parametrize("channels", [3, 4])  # RGB (GLC's) and RGB-D (the wrist videos here)
def test_output_shapes_at_every_size(name, channels):
    # eval_shape only: nothing is computed, so the paper size costs a trace.
    cfg = dataclasses.replace(G.GLC_SIZES[name], in_channels=channels)
    clip = jax.ShapeDtypeStruct((2, cfg.frames, cfg.image_size, cfg.image_size, channels), jnp.float32)
    out = jax.eval_shape(lambda p, x: G.glc(p, x, cfg), _abstract_params(cfg), clip)
    n, d = cfg.tokens, cfg.width
    assert out.saliency.shape == (2, *cfg.saliency_shape) and out.saliency.dtype == jnp.float32
    assert out.f_sa.shape == out.f_glc.shape == (2, n, d)
    assert out.encoded.shape == (2, n, 2 * d)
    assert math.prod(cfg.token_grid) == n


def test_paper_size_is_the_papers():
    # Cortical Policy, "Dynamic-view stream": F^SA and F^GLC are [B, P*P, D] with P = 16,
    # D = 768. GLC's MViT-B gets there from 8 frames of 256 x 256: cube stride (2, 4, 4) ->
    # 4 x 64 x 64, three 2x spatial poolings -> 4 x 8 x 8 = 256 tokens, width 96 * 2^3.
    cfg = G.GLC_SIZES["paper"]
    assert cfg.token_grid == (4, 8, 8) and cfg.tokens == 256 and cfg.width == 768
    assert cfg.widths == (96, 192, 384, 768) and sum(cfg.depths) == 16
    # Keys and values are pooled to one grid, 4 x 8 x 8, in every stage (POOL_KV_STRIDE_ADAPTIVE).
    kv = [tuple(g // s for g, s in zip(grid, st)) for grid, st in zip(cfg.stage_grids, cfg.kv_strides)]
    assert kv == [(4, 8, 8)] * 4
    # The saliency maps are GLC's targets' size: every frame at a quarter of the side.
    assert cfg.saliency_shape == (8, 64, 64)
    clip = jax.ShapeDtypeStruct((2, 8, 256, 256, 3), jnp.float32)
    out = jax.eval_shape(lambda p, x: G.glc(p, x, cfg), _abstract_params(cfg), clip)
    assert out.f_sa.shape == out.f_glc.shape == (2, 256, 768)
    assert out.saliency.shape == (2, 8, 64, 64)
    bf = dataclasses.replace(cfg, bf16=True)
    out = jax.eval_shape(lambda p, x: G.glc(p, x, bf), _abstract_params(bf), clip)
    assert out.f_sa.dtype == jnp.bfloat16 and out.saliency.dtype == jnp.float32


def _block_params(d, d_out, hidden, heads, pool_q):
    """One block's parameter count, from MultiScaleBlock's layers: two layer norms of d (2 d
    each), q, k, v and the output projection (d x d + d each), depthwise (3, 3, 3) convs of
    the head's hd = d / heads channels without bias, each with a layer norm (27 hd + 2 hd)
    for k and v and, where queries are pooled, q; the MLP (d x hidden + hidden, hidden x
    d_out + d_out); `proj` (d x d_out + d_out) where the width changes."""
    hd = d // heads
    return (4 * d + 4 * (d * d + d) + (2 + pool_q) * 29 * hd + d * hidden + hidden + hidden * d_out + d_out
            + (d * d_out + d_out if d != d_out else 0))


def test_paper_parameter_count_by_hand():
    """70,181,857 parameters at the paper's size (GLC's MViT-B, 16 blocks), derived block by
    block from GLC's layer table below (typed from GLC_Gaze, not from `encoder_plan`):

    - cube embedding: 3 x 7 x 7 x 3 x 96 + 96 = 42,432
    - position tables: 64 * 64 * 96 + 4 * 96 = 393,600
    - global token: three norms of 96 (576), three (3, 3, 3) 96 -> 96 convs (746,784), a
      linear layer from 4 * 8 * 8 * 96 to 96 (2,359,392): 3,106,752
    - encoder: 35,957,088 (blocks 96->192 | 192 pooled | 192->384 | 384 pooled | 9 x 384 |
      384->768 | 768 pooled | 768), heads 1, 2, 2, 4, 4, 4, 8, 8
    - GLC module: 7,096,224 (a 768 block, 8 heads, q, k and v convs)
    - final norm over 1536: 3,072
    - decoder: 23,582,592 (1536 -> 768, 768 -> 384, 384 -> 192, 192 -> 96, heads 8, 4, 4, 2,
      MLP hidden 4 x the output width, q convs in every block)
    - classifier 96 -> 1: 97
    MViT-B alone (embedding, encoder, a 768 norm and 400-way head) comes to 36.70M with this
    rule, against Fan et al.'s 36.6M for MViT-B 16x4."""
    blk = _block_params
    encoder = (blk(96, 192, 384, 1, 0) + blk(192, 192, 768, 2, 1) + blk(192, 384, 768, 2, 0)
               + blk(384, 384, 1536, 4, 1) + 9 * blk(384, 384, 1536, 4, 0) + blk(384, 768, 1536, 4, 0)
               + blk(768, 768, 3072, 8, 1) + blk(768, 768, 3072, 8, 0))
    assert encoder == 35_957_088
    glc_module = blk(768, 768, 3072, 8, 1)
    decoder = (blk(1536, 768, 3072, 8, 1) + blk(768, 384, 1536, 4, 1) + blk(384, 192, 768, 4, 1)
               + blk(192, 96, 384, 2, 1))
    embedding = (3 * 7 * 7 * 3 * 96 + 96) + (64 * 64 * 96 + 4 * 96) + (3 * 192 + 3 * (27 * 96 * 96 + 96)
                                                                      + 4 * 8 * 8 * 96 * 96 + 96)
    total = embedding + encoder + glc_module + 2 * 1536 + decoder + 97
    assert total == 70_181_857
    p = _abstract_params(G.GLC_SIZES["paper"])
    assert _count(p) == total
    assert _count(p.encoder) == encoder and _count(p.glc) == glc_module and _count(p.decoder) == decoder


def test_parameter_counts_of_the_smaller_sizes():
    # Recorded to catch silent size changes (the paper's is derived above).
    assert _count(_abstract_params(TINY)) == 118_209
    assert _count(_abstract_params(G.GLC_SIZES["gpu_small"])) == 14_449_969


def test_check_glc_and_check_config():
    params = _abstract_params(TINY)
    G.check_glc(params, TINY)
    # LAMB's per-layer flags: True exactly on the stacked encoder groups' leaves.
    flags = G.glc_stacked_flags(params)
    assert jax.tree.structure(flags) == jax.tree.structure(params)
    assert all(jax.tree.leaves(flags.encoder)) and not any(jax.tree.leaves(flags._replace(encoder=())))
    with pytest.raises(ValueError, match="shapes differ"):
        G.check_glc(_abstract_params(dataclasses.replace(TINY, in_channels=4)), TINY)
    with pytest.raises(ValueError, match="tree"):
        G.check_glc(_abstract_params(dataclasses.replace(TINY, depths=(1, 2, 3))), TINY)
    # 72 px: a stage-0 grid of 18 halves to 9, which does not halve back onto the decoder's grid.
    with pytest.raises(ValueError, match="halve"):
        G.init_glc(KEY, dataclasses.replace(TINY, image_size=72))
    with pytest.raises(ValueError, match="one entry a stage"):
        G.init_glc(KEY, dataclasses.replace(TINY, decoder_heads=(4, 2)))


def test_glc_mask_is_glcs_offset_matrix():
    # GlobalLocalAttention: offset = 1e8 - (eye * 1e8 with rows >= 1 of column 0 also 1e8);
    # scores - offset keep exactly the zero-offset entries: the diagonal and, for the local
    # rows, the global column.
    n_local = 4
    offset = np.full((5, 5), 1e8) - np.eye(5) * 1e8
    offset[1:, 0] = 0.0
    np.testing.assert_array_equal(np.asarray(G.glc_mask(n_local)), offset == 0)
    m = np.asarray(G.glc_mask(n_local))
    assert m[0].tolist() == [True, False, False, False, False]  # the global token: itself only
    assert m[3].tolist() == [True, False, False, True, False]  # a local token: the global one and itself


GRID = (2, 3, 3)  # the GLC module's tests: 1 + 18 tokens of 16, 2 heads


def _glc_module(key):
    spec = G.BlockSpec(dim_in=16, dim_out=16, hidden=32, heads=2, grid=GRID, q_stride=(1, 1, 1), kv_stride=(1, 1, 1),
                       pool_q=True, upsample=False)
    return G.init_block(key, spec, (3, 3, 3)).attn


def test_glc_attention_is_a_two_way_softmax_over_self_and_global():
    # With centre-tap (identity) convs, the GLC module's attention is, per head, for a local
    # token i: softmax([q_i.k_i, q_i.k_g] / sqrt(hd)) . [v_i, v_g], and for the global token
    # v_g (it attends only to itself): GLC's definition, computed here without a mask.
    p = _glc_module(KEY)
    centre = jnp.zeros((3, 3, 3, 1, 8)).at[1, 1, 1].set(1.0)
    p = p._replace(pool_q=p.pool_q._replace(w=centre), pool_k=p.pool_k._replace(w=centre),
                   pool_v=p.pool_v._replace(w=centre))
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 1 + math.prod(GRID), 16))
    mask = G.glc_mask(math.prod(GRID))[None, None]

    @jax.jit  # one program rather than a compile an eager op
    def both(x):
        y = G.pool_attention(p, x, GRID, 2, (1, 1, 1), (1, 1, 1), mask=mask)[0]

        def heads_of(lin):
            z = layers.linear(lin, x).reshape(2, -1, 2, 8)
            return layers.layer_norm(p.pool_k.norm, z, 1e-5)  # the three norms are all (1, 0) at init

        q, k, v = heads_of(p.q), heads_of(p.k), heads_of(p.v)  # [B, N, heads, hd]
        s_self = jnp.sum(q * k, -1) / jnp.sqrt(8.0)  # [B, N, heads]
        s_glob = jnp.einsum("bnhc,bhc->bnh", q, k[:, 0]) / jnp.sqrt(8.0)
        a = jax.nn.softmax(jnp.stack([s_self, s_glob], -1), -1)  # [B, N, heads, 2]
        o = a[..., :1] * v + a[..., 1:] * v[:, :1]  # [B, N, heads, hd]
        o = o.at[:, 0].set(v[:, 0])  # the global row: itself only
        return y, layers.linear(p.out, o.reshape(2, -1, 16))

    y, want = both(x)
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)


def test_glc_mask_planted_tokens():
    # With GLC's (3, 3, 3) stride-1 convs on q, k and v, local output i reads the inputs of
    # its 3 x 3 x 3 neighbourhood N(i) (through its own q, k, v) and the global token's (k_g,
    # v_g, which skip the convs), nothing else. So changing local token j changes exactly the
    # outputs i with j in N(i), and not the global token's; changing the global token changes
    # every output. Without the mask, changing j changes every output.
    p = _glc_module(jax.random.PRNGKey(3))
    n = math.prod(GRID)
    mask = G.glc_mask(n)[None, None]
    f = jax.jit(lambda x: G.pool_attention(p, x, GRID, 2, (1, 1, 1), (1, 1, 1), mask=mask)[0])
    f_full = jax.jit(lambda x: G.pool_attention(p, x, GRID, 2, (1, 1, 1), (1, 1, 1))[0])
    x = jax.random.normal(jax.random.PRNGKey(4), (1, 1 + n, 16))
    cells = list(itertools.product(*map(range, GRID)))  # raster order (t, h, w)
    j = cells.index((0, 0, 1))
    xj = x.at[0, 1 + j].add(3.0 * jax.random.normal(jax.random.PRNGKey(5), (16,)))
    changed = np.max(np.abs(np.asarray(f(xj) - f(x))), axis=-1)[0]  # [1 + n]
    near = np.array([max(abs(a - b) for a, b in zip(c, cells[j])) <= 1 for c in cells])
    assert changed[0] == 0.0  # the global token sees only itself
    assert np.all(changed[1:][~near] == 0.0)  # masked: no mixing beyond the convs' reach
    assert np.all(changed[1:][near] > 1e-4)
    assert not near.all()  # (the test has tokens out of reach)
    changed_full = np.max(np.abs(np.asarray(f_full(xj) - f_full(x))), axis=-1)[0]
    assert np.all(changed_full > 1e-4)  # the same attention unmasked mixes every token
    # A distinctive global token reaches every local token.
    xg = x.at[0, 0].set(10.0)
    changed_g = np.max(np.abs(np.asarray(f(xg) - f(x))), axis=-1)[0]
    assert np.all(changed_g > 1e-3)


def test_pool_attention_reduces_the_grid_as_configured():
    # Shapes by eval_shape (no compiling); the one computed check is jitted whole.
    cfg = TINY
    spec = G.encoder_plan(cfg)[1]  # stage 1's first block: queries pooled (1, 2, 2)
    assert spec.q_stride == (1, 2, 2) and spec.grid == (4, 16, 16)
    p = G.init_block(KEY, spec, cfg.pool_kernel)
    x = jax.ShapeDtypeStruct((2, 1 + 4 * 16 * 16, spec.dim_in), jnp.float32)
    grids = {}

    def attend(x, q_stride, kv_stride):
        y, grids[q_stride, kv_stride] = G.pool_attention(p.attn, x, spec.grid, spec.heads, q_stride, kv_stride)
        return y

    y = jax.eval_shape(lambda x: attend(x, spec.q_stride, spec.kv_stride), x)
    assert grids[spec.q_stride, spec.kv_stride] == (4, 8, 8) and y.shape == (2, 1 + 4 * 8 * 8, spec.dim_in)
    y = jax.eval_shape(lambda x: attend(x, (1, 4, 4), (1, 4, 4)), x)
    assert grids[(1, 4, 4), (1, 4, 4)] == (4, 4, 4) and y.shape == (2, 1 + 4 * 4 * 4, spec.dim_in)
    # The block's residual is max-pooled to the same grid, and its MLP widens to dim_out.
    assert jax.eval_shape(lambda x: G.block(p, x, spec), x).shape == (2, 1 + 4 * 8 * 8, spec.dim_out)
    # Keys and values: a (1, 2, 2) stride on 4 x 16 x 16 leaves 4 x 8 x 8, and (1, 4, 4) 4 x 4 x 4.
    hd = spec.dim_in // spec.heads
    xh = jax.ShapeDtypeStruct((2, 1 + 4 * 16 * 16, spec.heads, hd), jnp.float32)
    for stride, grid in [(spec.kv_stride, (4, 8, 8)), ((1, 4, 4), (4, 4, 4)), ((1, 1, 1), (4, 16, 16))]:
        kv = jax.eval_shape(lambda xh, s=stride: G.pool_heads(p.attn.pool_k, xh, spec.grid, s)[0], xh)
        assert kv.shape == (2, 1 + math.prod(grid), spec.heads, hd)
    # A centre-tap kernel makes the strided conv a subsampling: the pooled tokens are the
    # inputs at even rows and columns (then layer-normed); the global token passes.
    centre = G.Pool(jnp.zeros((3, 3, 3, 1, hd)).at[1, 1, 1].set(1.0), layers.init_norm(hd))
    xh = jax.random.normal(KEY, xh.shape)

    @jax.jit
    def pooled_and_subsampled(xh):
        pooled, _ = G.pool_heads(centre, xh, spec.grid, (1, 2, 2))
        sub = xh[:, 1:].reshape(2, 4, 16, 16, spec.heads, hd)[:, :, ::2, ::2].reshape(2, -1, spec.heads, hd)
        return pooled, layers.layer_norm(centre.norm, jnp.concatenate([xh[:, :1], sub], 1), 1e-5)

    pooled, want = pooled_and_subsampled(xh)
    np.testing.assert_allclose(pooled, want, rtol=1e-5, atol=1e-5)
    # The decoder's transposed conv upsamples queries (1, 2, 2): 4 x 4 x 4 -> 4 x 8 x 8, and
    # the last decoder block time (2, 1, 1): 4 x 16 x 16 -> 8 x 16 x 16.
    for dspec, grid in zip(G.decoder_plan(cfg)[::2], [(4, 8, 8), (8, 16, 16)]):
        dp = jax.eval_shape(lambda k, s=dspec: G.init_block(k, s, cfg.pool_kernel), KEY)
        xd = jax.ShapeDtypeStruct((2, 1 + math.prod(dspec.grid), dspec.dim_in), jnp.float32)
        out = {}

        def up(dp, xd, s=dspec, out=out):
            y, out["grid"] = G.pool_attention(dp.attn, xd, s.grid, s.heads, s.q_stride, s.kv_stride, upsample_q=True)
            return y

        yd = jax.eval_shape(up, dp, xd)
        assert out["grid"] == grid and yd.shape == (2, 1 + math.prod(grid), dspec.dim_in)


def test_forward_backward_jitted_at_cpu_tiny():
    # RGB-D clips, as the wrist videos here; stochastic depth on (a key), GLC's loss form.
    cfg = dataclasses.replace(TINY, in_channels=4)
    params = G.init_glc(KEY, cfg)
    G.check_glc(params, cfg)
    clip = jax.random.uniform(jax.random.PRNGKey(1), (2, cfg.frames, cfg.image_size, cfg.image_size, 4))
    target = jnp.zeros((2, *cfg.saliency_shape)).at[:, :, 5, 9].set(1.0)

    @jax.jit
    def step(p, clip, key):
        def loss(p):
            out = G.glc(p, clip, cfg, key=key)
            return saliency_kl(out.saliency / G.SALIENCY_TEMPERATURE, target), out

        (value, out), grads = jax.value_and_grad(loss, has_aux=True)(p)
        return value, out, grads

    value, out, grads = step(params, clip, jax.random.PRNGKey(2))
    value2, _, _ = step(params, clip[::-1], jax.random.PRNGKey(3))
    assert step._cache_size() == 1  # the second call, same shapes, compiled nothing
    assert np.isfinite(float(value)) and np.isfinite(float(value2)) and float(value) > 0
    assert out.saliency.shape == (2, 8, 16, 16) and out.f_sa.shape == out.f_glc.shape == (2, 64, 32)
    grads = jax.device_get(grads)  # checked in NumPy: an eager JAX op a leaf would compile ~100 programs
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))

    def norm(tree):
        return float(np.sqrt(sum(np.sum(np.square(g)) for g in jax.tree.leaves(tree))))

    # The gradient reaches every part: cube embedding, global token, each encoder group
    # (each layer of the scanned pair), the GLC module, every decoder block, the classifier.
    assert norm(grads.patch) > 0 and norm(grads.global_embed) > 0 and norm(grads.pos_space) > 0
    for group in grads.encoder:
        assert all(norm(jax.tree.map(lambda a, i=i: a[i], group)) > 0 for i in range(group.norm1.scale.shape[0]))
    assert norm(grads.glc) > 0 and norm(grads.glc.attn.pool_q) > 0
    assert all(norm(d) > 0 for d in grads.decoder) and norm(grads.head) > 0


@pytest.mark.parametrize("shape,stride,transpose", [
    ((2, 4, 8, 8, 6), (1, 1, 1), False),  # a key/value pool at stride 1
    ((2, 4, 8, 8, 6), (1, 2, 2), False),  # the query pool of a stage change
    ((2, 3, 4, 5, 6), (1, 2, 2), True),  # the decoder's upsampling
    ((1, 3, 5, 7, 4), (2, 2, 2), True),  # odd sizes, stride in time too
])
def test_depthwise_shifts_equal_the_grouped_conv(shape, stride, transpose):
    # The CPU's default impl ("shifts") must compute the same sums as XLA's grouped convolution,
    # values and gradients, forward and transposed, or the CPU and GPU models would differ.
    x = jax.random.normal(KEY, shape)
    w = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 3, 1, 2))

    def loss(impl):
        return lambda w, x: jnp.sum(jnp.sin(G._depthwise(w, x, stride, transpose, impl)))

    y = {i: G._depthwise(w, x, stride, transpose, i) for i in ("conv", "shifts")}
    assert y["conv"].shape == y["shifts"].shape
    expect = tuple(n * s if transpose else -(-n // s) for n, s in zip(shape[1:4], stride))
    assert y["shifts"].shape == (shape[0], *expect, shape[4])
    np.testing.assert_allclose(y["shifts"], y["conv"], atol=1e-5)
    for a, b in zip(jax.grad(loss("conv"), (0, 1))(w, x), jax.grad(loss("shifts"), (0, 1))(w, x)):
        np.testing.assert_allclose(b, a, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="unknown depthwise impl"):
        G._depthwise(w, x, stride, transpose, "fft")
