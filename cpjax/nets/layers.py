"""Functional layers: linear, conv, norms, GEGLU MLP, attention, pre-norm transformer blocks
stacked for `lax.scan`, and convex upsampling.

Every module is a pair `init_x(key, ...) -> XParams` and `x(params, inputs, ...) -> out`.
Parameters are float32; `cast(params, dtype)` gives the compute copy (bf16 under mixed
precision) and every function computes in its inputs' dtype.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Linear(NamedTuple):
    w: jax.Array  # [D_in, D_out]
    b: jax.Array  # [D_out]


class Conv(NamedTuple):
    w: jax.Array  # [k, k, C_in, C_out] (HWIO)
    b: jax.Array  # [C_out]


class Norm(NamedTuple):
    scale: jax.Array  # [D]
    bias: jax.Array  # [D]


class MLP(NamedTuple):
    """GEGLU feed-forward: x -> W2 ((x W1a) * gelu(x W1b)), W1 = [W1a | W1b]."""

    w1: Linear  # [D, 2 H]
    w2: Linear  # [H, D]


class Attention(NamedTuple):
    qkv: Linear  # [D, 3 * heads * head_dim]
    out: Linear  # [heads * head_dim, D]


class Block(NamedTuple):
    """Pre-norm transformer block; stacked blocks have a leading layer axis on every leaf."""

    norm1: Norm
    attn: Attention
    norm2: Norm
    mlp: MLP


def cast(tree, dtype):
    """Floating leaves of `tree` as `dtype` (the compute copy of float32 parameters)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def init_linear(key: jax.Array, d_in: int, d_out: int, scale: float = 1.0) -> Linear:
    """Lecun-normal weights (variance scale / d_in), zero bias."""
    w = jax.random.normal(key, (d_in, d_out), jnp.float32) * jnp.sqrt(scale / d_in)
    return Linear(w, jnp.zeros((d_out,), jnp.float32))


def linear(p: Linear, x: jax.Array) -> jax.Array:
    """[..., D_in] -> [..., D_out]."""
    return x @ p.w.astype(x.dtype) + p.b.astype(x.dtype)


def init_conv(key: jax.Array, k: int, c_in: int, c_out: int) -> Conv:
    w = jax.random.normal(key, (k, k, c_in, c_out), jnp.float32) * jnp.sqrt(1.0 / (k * k * c_in))
    return Conv(w, jnp.zeros((c_out,), jnp.float32))


def conv(p: Conv, x: jax.Array, stride: int = 1, padding: str = "SAME") -> jax.Array:
    """2D convolution, channel-last: [B, H, W, C_in] -> [B, H', W', C_out]."""
    y = jax.lax.conv_general_dilated(
        x, p.w.astype(x.dtype), (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return y + p.b.astype(x.dtype)


def init_norm(d: int) -> Norm:
    return Norm(jnp.ones((d,), jnp.float32), jnp.zeros((d,), jnp.float32))


def layer_norm(p: Norm, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """Normalise over the last axis (statistics in float32, output in x's dtype)."""
    x32 = x.astype(jnp.float32)
    mu = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mu), axis=-1, keepdims=True)
    y = (x32 - mu) * jax.lax.rsqrt(var + eps) * p.scale + p.bias
    return y.astype(x.dtype)


def group_norm(p: Norm, x: jax.Array, groups: int, eps: float = 1e-5) -> jax.Array:
    """Group norm over [H, W, C/groups] of channel-last images [B, H, W, C]."""
    b, h, w, c = x.shape
    x32 = x.astype(jnp.float32).reshape(b, h, w, groups, c // groups)
    mu = jnp.mean(x32, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(x32 - mu), axis=(1, 2, 4), keepdims=True)
    y = ((x32 - mu) * jax.lax.rsqrt(var + eps)).reshape(b, h, w, c) * p.scale + p.bias
    return y.astype(x.dtype)


def pointwise_group_norm(pc: Conv, pn: Norm, x: jax.Array, groups: int, eps: float = 1e-5) -> jax.Array:
    """`group_norm(pn, conv(pc, x), groups)` for a 1x1 convolution `pc`, [B, H, W, C_in] ->
    [B, H, W, C], computed without the convolution's full-size output.

    A 1x1 convolution is affine in each pixel, so each output channel's mean and variance over
    an image follow from the input channels' mean and covariance (C_in x C_in, cheap for
    few input channels) through the weights, and the convolution and the normalisation fold
    into one affine map an image: x - mean(x) through per-image weights and bias. Where C_in
    is much smaller than C (the stem's 10 view channels into 64) no C-channel tensor is
    written and reread for the statistics, forward or backward: XLA counts half the bytes
    for the stem's gradient on the CPU (benchmarks/stem_traffic.py). Statistics in float32;
    the output in x's dtype. The same function to float rounding (tests/nets)."""
    b, h, w, ci = x.shape
    c = pc.w.shape[-1]
    x32 = x.astype(jnp.float32).reshape(b, h * w, ci)
    m = jnp.mean(x32, axis=1)  # [B, C_in]
    xc = x32 - m[:, None]
    cov = jnp.einsum("bpi,bpj->bij", xc, xc) / (h * w)  # [B, C_in, C_in]
    wt = pc.w.reshape(ci, c).astype(jnp.float32)
    mean_c = m @ wt + pc.b.astype(jnp.float32)  # [B, C]: each output channel's mean
    var_c = jnp.einsum("bij,ic,jc->bc", cov, wt, wt)  # and its variance about that mean
    mg = mean_c.reshape(b, groups, c // groups)
    mu = jnp.mean(mg, axis=-1, keepdims=True)  # a group's mean, then its variance (total variance)
    var = jnp.mean(var_c.reshape(b, groups, c // groups) + jnp.square(mg - mu), axis=-1, keepdims=True)
    inv = jnp.broadcast_to(jax.lax.rsqrt(var + eps), mg.shape).reshape(b, c) * pn.scale.astype(jnp.float32)  # [B, C]
    w_img = wt[None] * inv[:, None, :]  # [B, C_in, C]
    b_img = (mg - mu).reshape(b, c) * inv + pn.bias.astype(jnp.float32)  # [B, C]
    y = jnp.einsum("bpi,bic->bpc", xc.astype(x.dtype), w_img.astype(x.dtype)) + b_img[:, None].astype(x.dtype)
    return y.reshape(b, h, w, c)


def init_mlp(key: jax.Array, d: int, hidden: int) -> MLP:
    k1, k2 = jax.random.split(key)
    return MLP(init_linear(k1, d, 2 * hidden), init_linear(k2, hidden, d))


def mlp(p: MLP, x: jax.Array) -> jax.Array:
    """GEGLU MLP, [..., D] -> [..., D].

    The two halves of W1 are two matmuls rather than one split after the matmul: the backward
    of a split concatenates the halves' cotangents into one [..., 2 H] buffer before the input
    gradient's matmul (at the paper's sizes a 411 MB copy a layer at batch 64), where two
    matmuls add their input gradients instead: 1.03x to 1.04x the paper-size train step on an
    H200 (README, "Benchmarks")."""
    h = p.w2.w.shape[0]
    a = linear(Linear(p.w1.w[:, :h], p.w1.b[:h]), x)
    gate = linear(Linear(p.w1.w[:, h:], p.w1.b[h:]), x)
    return linear(p.w2, a * jax.nn.gelu(gate))


def init_attention(key: jax.Array, d: int, heads: int, head_dim: int) -> Attention:
    k1, k2 = jax.random.split(key)
    return Attention(init_linear(k1, d, 3 * heads * head_dim), init_linear(k2, heads * head_dim, d))


ATTENTION_IMPLS = ("auto", "xla", "cudnn")


def attention_impl(choice: str, dtype, head_dim: int) -> str:
    """The `jax.nn.dot_product_attention` implementation for `choice` ("xla", "cudnn" or
    "auto"): "auto" takes cuDNN's fused (flash) attention where it applies, on a GPU in
    bf16 or fp16 with a head size a multiple of 8 up to 128, and XLA's otherwise (the CPU,
    float32). XLA's materialises every [T, T] score matrix in float32 in device memory."""
    if choice not in ATTENTION_IMPLS:
        raise ValueError(f"attention implementation must be auto, xla or cudnn, got {choice!r}")
    if choice != "auto":
        return choice
    fits = jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16) and head_dim % 8 == 0 and head_dim <= 128
    return "cudnn" if fits and jax.default_backend() == "gpu" else "xla"


def attention(p: Attention, x: jax.Array, heads: int, mask: jax.Array | None = None,
              kv_len: jax.Array | None = None, impl: str = "xla") -> jax.Array:
    """Multi-head self-attention, [B, T, D] -> [B, T, D].

    mask: optional bool [B, T] of keys that may be attended to (padding is False; XLA only).
    kv_len: optional int32 [B]: only the first kv_len[b] keys may be attended to (padding at
    the end; both implementations). impl: "xla", "cudnn" or "auto" (see `attention_impl`).
    """
    b, t, _ = x.shape
    # q, k and v are three matmuls over thirds of the [D, 3 N H] weight, for the reason
    # `mlp`'s W1 is two: slicing one [B, T, 3, N, H] product makes its backward pad each
    # cotangent back to the full width (three [B, T, 3, N, H] buffers a layer) before the
    # input gradient's matmul, where three matmuls add their input gradients.
    nh = p.out.w.shape[0]
    q, k, v = (linear(Linear(p.qkv.w[:, i * nh:(i + 1) * nh], p.qkv.b[i * nh:(i + 1) * nh]), x).reshape(b, t, heads, -1)
               for i in range(3))
    impl = attention_impl(impl, x.dtype, q.shape[-1])
    if mask is not None and impl == "cudnn":
        raise ValueError("cuDNN attention takes padding as kv_len (a prefix of valid keys), not a mask")
    m = None if mask is None else mask[:, None, None, :]  # [B, 1, 1, T], broadcast over heads, queries
    y = jax.nn.dot_product_attention(q, k, v, mask=m, key_value_seq_lengths=kv_len, implementation=impl)
    return linear(p.out, y.reshape(b, t, -1))


def init_blocks(key: jax.Array, n: int, d: int, heads: int, head_dim: int, mlp_ratio: int = 4) -> Block:
    """n pre-norm blocks stacked along a leading axis (for `blocks`' scan)."""

    def one(k):
        k1, k2 = jax.random.split(k)
        return Block(init_norm(d), init_attention(k1, d, heads, head_dim), init_norm(d),
                     init_mlp(k2, d, mlp_ratio * d))

    return jax.vmap(one)(jax.random.split(key, n))


# What a recomputed block keeps (jax.checkpoint's policy): "nothing" but its input, or also
# the outputs of its matmuls without batch dimensions (q, k, v, the attention's output
# projection and the MLP's three), so the backward recomputes only norms, activations and
# attention.
REMAT_POLICIES = {"nothing": None, "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable}


def blocks(p: Block, x: jax.Array, heads: int, mask: jax.Array | None = None, remat: bool = False,
           kv_len: jax.Array | None = None, impl: str = "xla", scan: bool = True,
           remat_policy: str = "nothing") -> jax.Array:
    """Apply stacked blocks in sequence, [B, T, D] -> [B, T, D]. mask, kv_len, impl: as
    `attention`'s. remat: recompute each block's activations in the backward pass (only the
    block inputs are stored; remat_policy "dots" also stores the matmuls' outputs, see
    `REMAT_POLICIES`). scan: one `lax.scan` over the layer axis (compile time flat in
    depth); False unrolls it into a Python loop over the layers, the same function, whose
    stored activations (without remat) are buffers of their own rather than slices of
    scan's stacked outputs."""

    def body(x, bp):
        x = x + attention(bp.attn, layer_norm(bp.norm1, x), heads, mask, kv_len, impl)
        x = x + mlp(bp.mlp, layer_norm(bp.norm2, x))
        return x, None

    if remat_policy not in REMAT_POLICIES:
        raise ValueError(f"remat_policy must be one of {', '.join(REMAT_POLICIES)}, got {remat_policy!r}")
    body = jax.checkpoint(body, policy=REMAT_POLICIES[remat_policy]) if remat else body
    if scan:
        return jax.lax.scan(body, x, p)[0]
    for i in range(jax.tree.leaves(p)[0].shape[0]):
        x = body(x, jax.tree.map(lambda a, i=i: a[i], p))[0]
    return x


def convex_upsample(values: jax.Array, mask_logits: jax.Array, ratio: int) -> jax.Array:
    """Convex upsampling (RAFT): every fine pixel is a softmax-weighted mix of the 3x3 coarse
    neighbours of its coarse cell.

    values: [B, h, w, C] coarse values; mask_logits: [B, h, w, 9 * ratio^2] weights, the 9
    neighbours fastest. Returns [B, h * ratio, w * ratio, C].
    """
    b, h, w, c = values.shape
    pad = jnp.pad(values, ((0, 0), (1, 1), (1, 1), (0, 0)))
    nbrs = jnp.stack([pad[:, i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=3)  # [B, h, w, 9, C]
    wts = jax.nn.softmax(mask_logits.reshape(b, h, w, ratio, ratio, 9).astype(jnp.float32), axis=-1)
    fine = jnp.einsum("bhwijn,bhwnc->bhiwjc", wts.astype(values.dtype), nbrs)  # [B, h, r, w, r, C]
    return fine.reshape(b, h * ratio, w * ratio, c)


def stacked_flags(tree):
    """The params' tree with True on every leaf of a `Block` (stacked along axis 0) and False
    elsewhere: LAMB's `stacked` argument, for per-layer trust ratios. None (an absent
    subtree, e.g. a variant's missing L_cgc conv) stays None."""
    if tree is None:
        return None
    if isinstance(tree, Block):
        return jax.tree.map(lambda _: True, tree)
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree)(*[stacked_flags(x) for x in tree])
    if isinstance(tree, (tuple, list)):
        return type(tree)(stacked_flags(x) for x in tree)
    if isinstance(tree, dict):
        return {k: stacked_flags(v) for k, v in tree.items()}
    return False
