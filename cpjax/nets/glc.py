"""GLC, the dynamic-view stream's egocentric gaze network (Lai et al., "In the Eye of
Transformer: Global-Local Correlation for Egocentric Gaze Estimation", BMVC 2022 / IJCV 2024),
as pure functions.

A clip [B, T, H, W, C] goes through
- a cube embedding (a strided 3D conv) to tokens on a (t0, h0, w0) grid, separable space and
  time position embeddings, and one *global token* made from the embedded grid by a cascade of
  strided 3D convs and a linear layer, prepended to the local tokens;
- an MViT encoder (Fan et al. 2021): stages of pooling-attention blocks; the first block of
  every stage after the first pools the queries (and the residual) 2x in space, the last block
  of every stage but the last doubles the width (in its MLP); keys and values are pooled in
  every block down to a fixed grid;
- the Global-Local Correlation module: one more block whose attention lets every local token
  see only itself and the global token, and the global token only itself (`glc_mask`);
- a Transformer decoder: blocks whose queries are upsampled by a transposed depthwise conv,
  each followed by the encoder's tokens of that resolution (additive skips); the last block
  upsamples time 2x, the embedding's tokens are added, and a linear layer gives one saliency
  logit a token.

The constants are GLC's (github.com/BolinLai/GLC, Ego4D config): `configs/Ego4d/
MVIT_B_16x4_CONV.yaml` (MVIT section) for the encoder, `slowfast/models/
custom_video_model_builder.py` (class GLC_Gaze) for the global token, the GLC module's
placement and the decoder, `slowfast/models/attention.py` (MultiScaleAttention,
MultiScaleBlock, MultiScaleDecoderAttention/Block) for the blocks, `slowfast/models/
global_attention.py` (GlobalLocalAttention) for the mask, `slowfast/models/stem_helper.py`
(PatchEmbed, CasGlobalEmbed) for the embeddings. At the paper's size (`GLC_SIZES["paper"]`):
8 frames of 256 x 256 -> cube embedding (3, 7, 7) stride (2, 4, 4) -> 4 x 64 x 64 tokens of
96 -> three 2x spatial poolings -> 4 x 8 x 8 = 256 tokens of 96 * 2^3 = 768: Cortical Policy's
F^SA and F^GLC, [B, P*P = 256, D = 768]. Saliency comes out at 8 x 64 x 64 (the frames, a
quarter of the image side): [B, 8, 64, 64] logits.

As GLC (MViT v1, MODE "conv"): queries, keys and values are pooled by depthwise 3D convs
(kernel 3, no bias) shared by the heads, each followed by a layer norm; the residual of a
query-pooling block by a max pool (kernel 3, stride 2 in space); positions are absolute,
separable space + time tables (SEP_POS_EMBED: True), no relative positions (MViT v2's);
GELU is the exact (erf) form; stochastic depth 0.2 linear in depth (0.4 in the GLC module).

Departures from GLC's code (why, in each place): batch norms in the global-token cascade are
layer norms over channels (no batch statistics to carry in a pure function); linear layers
start Lecun-normal (`layers.init_linear`'s law) rather than truncated-normal(0.02), as the
rest of cpjax; q, k and v are three weight matrices, not one fused qkv (STYLE.md); the global
token's linear layer reads its conv output channel-last, (t, h, w, C), where GLC flattens
(C, t, h, w); in_channels is a field (4 for RGB-D). GLC's Ego4D weights cannot be downloaded
here: every parameter starts from `init_glc`. To load a GLC checkpoint, split its qkv into
thirds, transpose linear weights, permute conv weights from PyTorch's (C_out, C_in / groups,
t, h, w) to (t, h, w, C_in / groups, C_out), the decoder's ConvTranspose3d weights (hd, 1, t,
h, w) the same way and unflipped (`_depthwise` flips them), and reorder the global linear's
input as above.

Cortical Policy's text gives its saliency maps as B x 1 x 2 x 128 x 128 "via 2 x 2 x 2
downsampling"; GLC's code, at the same 8 x 256 x 256 input, predicts B x 8 x 64 x 64 (its
targets' size, ego4d_gaze.py: frames x H/4 x W/4). This file follows the code.
"""

from __future__ import annotations

import dataclasses
import math
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.nets import layers

# GLC's training applies softmax(logits / 2) over each frame before the KL loss
# (tools/train_gaze_net.py: `frame_softmax(preds, temperature=2)`). `glc` returns the raw
# logits; divide by this before `cpjax.losses.saliency.saliency_kl` to train as GLC does.
SALIENCY_TEMPERATURE = 2.0
_BLOCK_EPS = 1e-6  # GLC_Gaze: norm_layer = partial(nn.LayerNorm, eps=1e-6) for block and final norms
_POOL_EPS = 1e-5  # MultiScaleAttention's norm_q/k/v are nn.LayerNorm with its default eps
N_GLOBAL = 1  # GLC_Gaze.global_embed_num: one global token, first in the sequence


@dataclasses.dataclass(frozen=True)
class GLCConfig:
    """Sizes of GLC. Defaults are GLC's Ego4D model (MViT-B 16 blocks, 8 frames of 256 x 256;
    `configs/Ego4d/MVIT_B_16x4_CONV.yaml`, quoted at each field)."""

    frames: int = 8  # DATA.NUM_FRAMES: 8
    image_size: int = 256  # DATA.TRAIN_CROP_SIZE: 256 (the paper resizes its 224 videos to 256)
    in_channels: int = 3  # DATA.INPUT_CHANNEL_NUM: [3]; 4 for the RGB-D wrist videos here
    patch_kernel: tuple[int, int, int] = (3, 7, 7)  # MVIT.PATCH_KERNEL (t, h, w)
    patch_stride: tuple[int, int, int] = (2, 4, 4)  # MVIT.PATCH_STRIDE
    patch_padding: tuple[int, int, int] = (1, 3, 3)  # MVIT.PATCH_PADDING
    embed_dim: int = 96  # MVIT.EMBED_DIM; doubles at every stage (DIM_MUL 2.0 at blocks 1, 3, 14)
    heads: int = 1  # MVIT.NUM_HEADS; doubles at every stage (HEAD_MUL 2.0 at blocks 1, 3, 14)
    # Blocks a stage. GLC's DEPTH 16 with POOL_Q_STRIDE at blocks 1, 3 and 14 makes stages of
    # blocks [0], [1, 2], [3..13], [14, 15]: 1, 2, 11, 2.
    depths: tuple[int, ...] = (1, 2, 11, 2)
    mlp_ratio: int = 4  # MVIT.MLP_RATIO: 4.0
    pool_kernel: tuple[int, int, int] = (3, 3, 3)  # MVIT.POOL_KVQ_KERNEL, also the GLC module's and decoder's kernels
    pool_q_stride: tuple[int, int, int] = (1, 2, 2)  # MVIT.POOL_Q_STRIDE at each stage's first block
    # MVIT.POOL_KV_STRIDE_ADAPTIVE: stage 0's key/value stride, divided by the query stride at
    # every stage (so keys and values stay on one grid: 8 x 8 at 256 x 256 input).
    pool_kv_stride: tuple[int, int, int] = (1, 8, 8)
    global_convs: int = 3  # CasGlobalEmbed: three (3, 3, 3) convs of stride (1, 2, 2)
    # GLC_Gaze's TransDecoder: decode_num_heads [8, 4, 4, 2], decode_stride_kv [1, 2, 2] ...
    # [1, 16, 16] (spatial strides here; their temporal stride is 1), one entry a decoder
    # block: one a stage (the first len(depths) - 1 undo the spatial poolings, the last
    # upsamples time by decoder_t_stride: decode_stride_q [2, 1, 1]).
    decoder_heads: tuple[int, ...] = (8, 4, 4, 2)
    decoder_kv_stride: tuple[int, ...] = (2, 4, 8, 16)
    decoder_t_stride: int = 2
    drop_path: float = 0.2  # MVIT.DROPPATH_RATE, linear in depth from 0 (stochastic depth; with a key only)
    glc_drop_path: float = 0.4  # GLC_Gaze.global_fuse: drop_path=0.4
    bf16: bool = False  # compute in bfloat16 (parameters stay float32)
    remat: bool = False  # recompute every block's activations in the backward pass
    # "xla", "cudnn" or "auto" (layers.attention_impl; the GLC module's mask always runs on
    # XLA). XLA by default: cuDNN's fused attention has not been run here with these query and
    # key lengths (16385 queries on 257 keys in stage 0 at the paper's size).
    attention: str = "xla"

    @property
    def dtype(self):
        return jnp.bfloat16 if self.bf16 else jnp.float32

    @property
    def stages(self) -> int:
        return len(self.depths)

    @property
    def widths(self) -> tuple[int, ...]:
        """Each stage's token width: embed_dim * 2^s (96, 192, 384, 768 at the paper's size)."""
        return tuple(self.embed_dim * 2 ** s for s in range(self.stages))

    @property
    def stage_heads(self) -> tuple[int, ...]:
        return tuple(self.heads * 2 ** s for s in range(self.stages))

    @property
    def width(self) -> int:
        """D: the width of f_sa and f_glc (768 at the paper's size)."""
        return self.widths[-1]

    @property
    def stage_grids(self) -> tuple[tuple[int, int, int], ...]:
        """Each stage's local-token grid (t, h, w); stage 0's is the cube embedding's."""
        g = tuple(_conv_len(n, k, s, p) for n, k, s, p in zip(
            (self.frames, self.image_size, self.image_size), self.patch_kernel, self.patch_stride, self.patch_padding))
        grids = [g]
        for _ in range(1, self.stages):
            g = tuple(_conv_len(n, k, s, k // 2) for n, k, s in zip(g, self.pool_kernel, self.pool_q_stride))
            grids.append(g)
        return tuple(grids)

    @property
    def kv_strides(self) -> tuple[tuple[int, int, int], ...]:
        """Each stage's key/value pooling stride (GLC_Gaze's POOL_KV_STRIDE_ADAPTIVE rule)."""
        kv, out = self.pool_kv_stride, []
        for s in range(self.stages):
            if s > 0:
                kv = tuple(max(a // q, 1) for a, q in zip(kv, self.pool_q_stride))
            out.append(kv)
        return tuple(out)

    @property
    def token_grid(self) -> tuple[int, int, int]:
        """(t, h, w) of f_sa / f_glc's N = t * h * w tokens: (4, 8, 8) at the paper's size."""
        return self.stage_grids[-1]

    @property
    def tokens(self) -> int:
        return math.prod(self.token_grid)

    @property
    def saliency_shape(self) -> tuple[int, int, int]:
        """(T_out, H_out, W_out) of the saliency logits: stage 0's grid with time upsampled by
        decoder_t_stride, (8, 64, 64) at the paper's size (T frames at a quarter of the side)."""
        t, h, w = self.stage_grids[0]
        return (t * self.decoder_t_stride, h, w)


class Conv3D(NamedTuple):
    w: jax.Array  # [kt, kh, kw, C_in, C_out] (DHWIO)
    b: jax.Array  # [C_out]


class Pool(NamedTuple):
    """A depthwise 3D conv over one head's channels, shared by the heads (GLC: groups=head_dim,
    no bias, applied to [B * heads, hd, t, h, w]), then a layer norm over the head's channels."""

    w: jax.Array  # [kt, kh, kw, 1, hd]
    norm: layers.Norm  # [hd]


class PoolAttention(NamedTuple):
    """MViT's pooling attention. In a decoder block pool_q is the transposed (upsampling)
    conv; it is None where queries are not pooled (GLC's blocks without a query stride)."""

    q: layers.Linear  # [D, D]
    k: layers.Linear  # [D, D]
    v: layers.Linear  # [D, D]
    out: layers.Linear  # [D, D]
    pool_q: Pool | None
    pool_k: Pool
    pool_v: Pool


class GeluMLP(NamedTuple):
    """GLC's Mlp: fc2(gelu(fc1(x))) (cpjax's `layers.MLP` is GEGLU, a different function)."""

    fc1: layers.Linear  # [D_in, hidden]
    fc2: layers.Linear  # [hidden, D_out]


class MViTBlock(NamedTuple):
    """A pooling-attention block; in the encoder, stacked with a leading layer axis a group."""

    norm1: layers.Norm  # [D_in]
    attn: PoolAttention
    norm2: layers.Norm  # [D_in]
    mlp: GeluMLP
    proj: layers.Linear | None  # [D_in, D_out] where the block changes width, else None


class GlobalEmbed(NamedTuple):
    """CasGlobalEmbed: norm, relu, then (conv, norm, relu) ..., a last conv, flatten, linear."""

    norms: tuple[layers.Norm, ...]  # global_convs of them, [D0]: before each conv
    convs: tuple[Conv3D, ...]  # global_convs of them, (3, 3, 3) stride (1, 2, 2), D0 -> D0
    linear: layers.Linear  # [t0 * h' * w' * D0, D0]


class GLCParams(NamedTuple):
    patch: Conv3D  # cube embedding, C -> D0
    pos_space: jax.Array  # [h0 * w0, D0]
    pos_time: jax.Array  # [t0, D0]
    global_embed: GlobalEmbed
    encoder: tuple[MViTBlock, ...]  # one stacked group a run of identical blocks (`encoder_plan`)
    glc: MViTBlock  # the Global-Local Correlation module
    norm: layers.Norm  # [2 D] over [f_sa, f_glc]
    decoder: tuple[MViTBlock, ...]  # one a stage (`decoder_plan`)
    head: layers.Linear  # [D0, 1]: GLC's classifier, a 1x1x1 conv


class GLCOut(NamedTuple):
    saliency: jax.Array | None  # [B, T_out, H_out, W_out] float32 logits (cfg.saliency_shape); None undecoded
    f_sa: jax.Array  # [B, N, D] the last encoder block's local tokens (N = cfg.tokens), cfg.dtype
    f_glc: jax.Array  # [B, N, D] the GLC module's local tokens, cfg.dtype
    encoded: jax.Array  # [B, N, 2 D] layer_norm([f_sa, f_glc]): what the decoder reads, cfg.dtype


class BlockSpec(NamedTuple):
    """The static shape of one block (or of a group of identical encoder blocks)."""

    dim_in: int
    dim_out: int
    hidden: int  # the MLP's hidden width
    heads: int
    grid: tuple[int, int, int]  # the input's local-token grid (t, h, w)
    q_stride: tuple[int, int, int]  # queries (and residual) pooled, or upsampled where `upsample`
    kv_stride: tuple[int, int, int]
    pool_q: bool  # queries go through a conv (pooling blocks, the GLC module, the decoder)
    upsample: bool  # decoder: transposed conv on queries, trilinear residual
    count: int = 1  # blocks in an encoder group
    first: int = 0  # depth index of the group's first block (its stochastic-depth rate)
    skip: bool = False  # the group's output is a decoder skip (each stage's end but the last's)


def _conv_len(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def encoder_plan(cfg: GLCConfig) -> tuple[BlockSpec, ...]:
    """The encoder's blocks as groups of identical consecutive blocks (each group one scan).
    At the paper's size: [0] 96->192, [1] pool, [2] 192->384, [3] pool, [4..12] 384 (nine
    blocks, one scan), [13] 384->768, [14] pool, [15] 768: GLC_Gaze's DIM_MUL / HEAD_MUL /
    POOL_Q_STRIDE indices, where a width changes in the block *before* the pooling one
    (MultiScaleBlock's dim_out, through the MLP and `proj`)."""
    w, hs, grids, kvs = cfg.widths, cfg.stage_heads, cfg.stage_grids, cfg.kv_strides
    one = (1, 1, 1)
    specs: list[BlockSpec] = []
    i = 0
    for s, depth in enumerate(cfg.depths):
        for j in range(depth):
            pool = s > 0 and j == 0
            last = j == depth - 1 and s < cfg.stages - 1
            spec = BlockSpec(dim_in=w[s], dim_out=w[s + 1] if last else w[s], hidden=cfg.mlp_ratio * w[s],
                             heads=hs[s], grid=grids[s - 1] if pool else grids[s],
                             q_stride=cfg.pool_q_stride if pool else one, kv_stride=kvs[s], pool_q=pool,
                             upsample=False, count=1, first=i, skip=last)
            prev = specs[-1] if specs else None
            if prev is not None and prev._replace(count=1, first=i) == spec:
                specs[-1] = prev._replace(count=prev.count + 1)
            else:
                specs.append(spec)
            i += 1
    return tuple(specs)


def glc_spec(cfg: GLCConfig) -> BlockSpec:
    """The GLC module: GLC_Gaze.global_fuse, a block at the last stage's width and heads with
    (3, 3, 3) stride-1 convs on q, k and v, no residual pooling."""
    d = cfg.width
    return BlockSpec(dim_in=d, dim_out=d, hidden=cfg.mlp_ratio * d, heads=cfg.stage_heads[-1], grid=cfg.token_grid,
                     q_stride=(1, 1, 1), kv_stride=(1, 1, 1), pool_q=True, upsample=False)


def decoder_plan(cfg: GLCConfig) -> tuple[BlockSpec, ...]:
    """GLC_Gaze's TransDecoder, one block a stage: block j reads stage S-1-j's grid and writes
    stage S-2-j's (queries upsampled by the query pooling stride), at stage S-1-j's width (the
    skip it is added to); the last upsamples time. In widths at the paper's size: 1536 -> 768,
    768 -> 384, 384 -> 192, 192 -> 96; MLP hidden = mlp_ratio * D_out (MultiScaleDecoderBlock)."""
    w, grids, n = cfg.widths, cfg.stage_grids, cfg.stages
    specs = []
    for j in range(n):
        if j < n - 1:
            grid, stride = grids[n - 1 - j], cfg.pool_q_stride
        else:
            grid, stride = grids[0], (cfg.decoder_t_stride, 1, 1)
        d_in = 2 * w[-1] if j == 0 else w[n - j]
        d_out = w[n - 1 - j] if j < n - 1 else w[0]
        kv = (1, cfg.decoder_kv_stride[j], cfg.decoder_kv_stride[j])
        specs.append(BlockSpec(dim_in=d_in, dim_out=d_out, hidden=cfg.mlp_ratio * d_out, heads=cfg.decoder_heads[j],
                               grid=grid, q_stride=stride, kv_stride=kv, pool_q=True, upsample=True))
    return tuple(specs)


def check_config(cfg: GLCConfig) -> None:
    """Raise ValueError where the sizes do not fit together (widths and heads, grids that the
    decoder's 2x upsampling must map back onto the encoder's, the per-stage tuples' lengths)."""
    n = cfg.stages
    if len(cfg.decoder_heads) != n or len(cfg.decoder_kv_stride) != n:
        raise ValueError(f"decoder_heads and decoder_kv_stride need one entry a stage ({n}), got "
                         f"{cfg.decoder_heads} and {cfg.decoder_kv_stride}")
    if cfg.embed_dim % cfg.heads:
        raise ValueError(f"embed_dim {cfg.embed_dim} is not a multiple of heads {cfg.heads}")
    for spec in decoder_plan(cfg):
        if spec.dim_in % spec.heads:
            raise ValueError(f"decoder width {spec.dim_in} is not a multiple of its heads {spec.heads}")
    grids = cfg.stage_grids
    for s in range(1, n):
        up = tuple(a * q for a, q in zip(grids[s], cfg.pool_q_stride))
        skip = tuple(_conv_len(a, q + 1 if q > 1 else 1, q, (q + 1) // 2 if q > 1 else 0)
                     for a, q in zip(grids[s - 1], cfg.pool_q_stride))
        if up != grids[s - 1] or skip != grids[s]:
            raise ValueError(f"stage grids {grids} do not halve exactly: image_size {cfg.image_size} and frames "
                             f"{cfg.frames} must give a stage-0 grid divisible by the poolings")
    if min(min(g) for g in grids) < 1:
        raise ValueError(f"the token grid vanishes: {grids}")


# ----------------------------------------------------------------------------- init
#
# Initialisation is laid out first, then drawn at once: each random leaf is a `_Normal`
# (shape, std) and each constant one a `_Const`, and `init_glc` fills all `_Normal` leaves
# from one standard-normal vector. XLA compiles a threefry program for every random call and
# shape (0.3 s each on the 2-core CPU, ~100 of them: 12 s for cpu_tiny's init, eager or
# jitted); one draw takes one. The distributions are cpjax's (`layers.init_linear`: Lecun
# normal weights, zero biases; `layers.init_norm`), GLC's for the position tables.


class _Normal(NamedTuple):
    shape: tuple[int, ...]
    std: float
    clip: float = 0.0  # > 0: the standard normal clipped to [-clip, clip] (a truncated normal's support)


class _Const(NamedTuple):
    shape: tuple[int, ...]
    value: float


def _is_marker(x) -> bool:
    return isinstance(x, (_Normal, _Const))


def _linear(d_in: int, d_out: int) -> layers.Linear:
    return layers.Linear(_Normal((d_in, d_out), math.sqrt(1.0 / d_in)), _Const((d_out,), 0.0))


def _norm(d: int) -> layers.Norm:
    return layers.Norm(_Const((d,), 1.0), _Const((d,), 0.0))


def _conv3d_layout(kernel: tuple[int, int, int], c_in: int, c_out: int) -> Conv3D:
    return Conv3D(_Normal((*kernel, c_in, c_out), math.sqrt(1.0 / (math.prod(kernel) * c_in))), _Const((c_out,), 0.0))


def _pool_layout(kernel: tuple[int, int, int], hd: int) -> Pool:
    return Pool(_Normal((*kernel, 1, hd), math.sqrt(1.0 / math.prod(kernel))), _norm(hd))


def _block_layout(spec: BlockSpec, kernel: tuple[int, int, int]) -> MViTBlock:
    d, hd = spec.dim_in, spec.dim_in // spec.heads
    attn = PoolAttention(q=_linear(d, d), k=_linear(d, d), v=_linear(d, d), out=_linear(d, d),
                         pool_q=_pool_layout(kernel, hd) if spec.pool_q else None,
                         pool_k=_pool_layout(kernel, hd), pool_v=_pool_layout(kernel, hd))
    return MViTBlock(_norm(d), attn, _norm(d), GeluMLP(_linear(d, spec.hidden), _linear(spec.hidden, spec.dim_out)),
                     _linear(d, spec.dim_out) if spec.dim_out != d else None)


def _stacked(tree, n: int):
    """A layout with a leading layer axis of n on every leaf (an encoder group)."""
    return jax.tree.map(lambda m: m._replace(shape=(n, *m.shape)), tree, is_leaf=_is_marker)


def _glc_layout(cfg: GLCConfig) -> GLCParams:
    d0 = cfg.embed_dim
    t0, h0, w0 = cfg.stage_grids[0]
    hg, wg = h0, w0
    for _ in range(cfg.global_convs):
        hg, wg = _conv_len(hg, 3, 2, 1), _conv_len(wg, 3, 2, 1)
    return GLCParams(
        patch=_conv3d_layout(cfg.patch_kernel, cfg.in_channels, d0),
        # trunc_normal_(std=0.02) on both position tables (GLC_Gaze.__init__).
        pos_space=_Normal((h0 * w0, d0), 0.02, clip=2.0), pos_time=_Normal((t0, d0), 0.02, clip=2.0),
        global_embed=GlobalEmbed(norms=tuple(_norm(d0) for _ in range(cfg.global_convs)),
                                 convs=tuple(_conv3d_layout((3, 3, 3), d0, d0) for _ in range(cfg.global_convs)),
                                 linear=_linear(t0 * hg * wg * d0, d0)),
        encoder=tuple(_stacked(_block_layout(s, cfg.pool_kernel), s.count) for s in encoder_plan(cfg)),
        glc=_block_layout(glc_spec(cfg), cfg.pool_kernel),
        norm=_norm(2 * cfg.width),
        decoder=tuple(_block_layout(s, cfg.pool_kernel) for s in decoder_plan(cfg)),
        head=_linear(d0, 1))


def _fill(key: jax.Array, layout):
    """The layout's arrays: every `_Normal` leaf a slice of one standard-normal draw, scaled."""
    leaves, tree = jax.tree.flatten(layout, is_leaf=_is_marker)
    total = sum(math.prod(m.shape) for m in leaves if isinstance(m, _Normal))
    z = jax.random.normal(key, (total,), jnp.float32)
    out, at = [], 0
    for m in leaves:
        if isinstance(m, _Const):
            out.append(jnp.full(m.shape, m.value, jnp.float32))
            continue
        n = math.prod(m.shape)
        x = z[at:at + n].reshape(m.shape)
        at += n
        out.append(m.std * (jnp.clip(x, -m.clip, m.clip) if m.clip > 0 else x))
    return tree.unflatten(out)


# One program an init (jitted here: eagerly, every slice and scale would compile on its own).
_fill_jit = jax.jit(_fill, static_argnums=1)


def init_block(key: jax.Array, spec: BlockSpec, kernel: tuple[int, int, int]) -> MViTBlock:
    """One block's parameters for `spec` (count ignored), float32; kernel: the q/k/v convs'."""
    return _fill_jit(key, _block_layout(spec, kernel))


def init_glc(key: jax.Array, cfg: GLCConfig) -> GLCParams:
    """Parameters of GLC at `cfg`'s sizes, float32: Lecun-normal weights, zero biases, unit
    norms, position tables N(0, 0.02^2) clipped at 2 std (GLC's truncated normal)."""
    check_config(cfg)
    return _fill_jit(key, _glc_layout(cfg))


def check_glc(params: GLCParams, cfg: GLCConfig) -> None:
    """Raise ValueError unless `params` has `init_glc(_, cfg)`'s tree and every leaf's shape."""
    want = jax.eval_shape(lambda k: init_glc(k, cfg), jax.random.PRNGKey(0))
    got_paths = jax.tree_util.tree_flatten_with_path(params)[0]
    want_paths = jax.tree_util.tree_flatten_with_path(want)[0]
    if jax.tree.structure(params) != jax.tree.structure(want):
        raise ValueError("GLC parameters do not have init_glc's tree for this config")
    bad = [f"{jax.tree_util.keystr(p)}: {tuple(g.shape)} != {tuple(w.shape)}"
           for (p, g), (_, w) in zip(got_paths, want_paths) if tuple(g.shape) != tuple(w.shape)]
    if bad:
        raise ValueError("GLC parameter shapes differ from the config's: " + "; ".join(bad[:5]))


def glc_stacked_flags(params: GLCParams) -> GLCParams:
    """The params' tree with True on the encoder groups' leaves (stacked along axis 0) and
    False elsewhere: LAMB's `stacked` argument (`layers.stacked_flags` knows only `Block`)."""
    flags = jax.tree.map(lambda _: False, params)
    return flags._replace(encoder=jax.tree.map(lambda _: True, params.encoder))


# ----------------------------------------------------------------------------- apply


def conv3d(p: Conv3D, x: jax.Array, stride: tuple[int, int, int], padding: tuple[int, int, int]) -> jax.Array:
    """3D convolution, channel-last: [B, T, H, W, C_in] -> [B, T', H', W', C_out]."""
    y = jax.lax.conv_general_dilated(x, p.w.astype(x.dtype), stride, [(q, q) for q in padding],
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    return y + p.b.astype(x.dtype)


def _depthwise(w: jax.Array, x: jax.Array, stride: tuple[int, int, int], transpose: bool, impl: str | None = None) -> jax.Array:
    """The head-shared depthwise conv of a `Pool`: x [B, t, h, w, heads * hd] with w [k, k, k,
    1, hd] -> [B, t', h', w', heads * hd]. Channel heads * hd + c is head `head`'s channel c
    (GLC's reshape of D into [heads, hd]), so tiling w over the heads applies one kernel to
    every head without moving heads into the batch. transpose: PyTorch's ConvTranspose3d
    with padding k // 2 and output_padding stride - 1 (output = input * stride), i.e. the
    flipped kernel over the input dilated by the stride.

    impl: "conv" (one grouped lax.conv_general_dilated) or "shifts" (the sum over the k^3
    kernel taps of a strided slice of the padded input times that tap's weights); None picks
    "shifts" on the CPU, where XLA's grouped 3D convolution runs ~50x slower than the shifted
    sums (measured: 89 ms for a [8, 4, 16, 16, 8] input, 390 ms transposed), and "conv"
    elsewhere. Both compute the same sums (a test checks values and gradients)."""
    c = x.shape[-1]
    wt = jnp.tile(w.astype(x.dtype), (1, 1, 1, 1, c // w.shape[-1]))  # [k, k, k, 1, heads * hd]
    ks = w.shape[:3]
    if transpose:
        wt, pad = wt[::-1, ::-1, ::-1], [(k - 1 - k // 2, k - 1 - k // 2 + s - 1) for k, s in zip(ks, stride)]
        dilate, stride = stride, (1, 1, 1)
    else:
        pad, dilate = [(k // 2, k // 2) for k in ks], (1, 1, 1)
    impl = impl or ("shifts" if jax.default_backend() == "cpu" else "conv")
    if impl == "conv":
        return jax.lax.conv_general_dilated(x, wt, stride, pad, lhs_dilation=dilate,
                                            dimension_numbers=("NDHWC", "DHWIO", "NDHWC"), feature_group_count=c)
    if impl != "shifts":
        raise ValueError(f"unknown depthwise impl {impl!r}; one of conv, shifts")
    zero = jnp.zeros((), x.dtype)
    xp = jax.lax.pad(x, zero, [(0, 0, 0), *((lo, hi, d - 1) for (lo, hi), d in zip(pad, dilate)), (0, 0, 0)])
    out = [(xp.shape[1 + i] - ks[i]) // stride[i] + 1 for i in range(3)]
    acc = None
    for a in range(ks[0]):
        for b in range(ks[1]):
            for e in range(ks[2]):
                start = (0, a, b, e, 0)
                limit = (xp.shape[0], a + (out[0] - 1) * stride[0] + 1, b + (out[1] - 1) * stride[1] + 1,
                         e + (out[2] - 1) * stride[2] + 1, c)
                term = jax.lax.slice(xp, start, limit, (1, *stride, 1)) * wt[a, b, e, 0]
                acc = term if acc is None else acc + term
    return acc


def _split(x: jax.Array, grid: tuple[int, int, int]) -> tuple[jax.Array, jax.Array]:
    """[B, 1 + L, ...] -> the global token [B, 1, ...] and the local tokens [B, t, h, w, ...]."""
    return x[:, :N_GLOBAL], x[:, N_GLOBAL:].reshape(x.shape[0], *grid, *x.shape[2:])


def _join(g: jax.Array, loc: jax.Array) -> jax.Array:
    """Inverse of `_split`: [B, 1, ...], [B, t, h, w, ...] -> [B, 1 + t h w, ...]."""
    b = loc.shape[0]
    return jnp.concatenate([g, loc.reshape(b, -1, *g.shape[2:])], axis=1)


def pool_heads(p: Pool, x: jax.Array, grid: tuple[int, int, int], stride: tuple[int, int, int],
                transpose: bool = False) -> tuple[jax.Array, tuple[int, int, int]]:
    """GLC's attention_pool in "conv" mode: x [B, 1 + L, heads, hd] -> [B, 1 + L', heads, hd]
    and the new grid. The global token skips the conv; the norm is over every token after."""
    b, _, heads, hd = x.shape
    g, loc = _split(x, grid)  # [B, 1, heads, hd], [B, t, h, w, heads, hd]
    y = _depthwise(p.w, loc.reshape(b, *grid, heads * hd), stride, transpose)  # [B, t', h', w', heads * hd]
    new_grid = tuple(y.shape[1:4])
    y = _join(g, y.reshape(b, *new_grid, heads, hd))
    return layers.layer_norm(p.norm, y, _POOL_EPS), new_grid


def glc_mask(n_local: int) -> jax.Array:
    """GLC's Global-Local Correlation mask, bool [1 + n_local, 1 + n_local], True where query
    i may attend to key j, the global token at index 0. GlobalLocalAttention subtracts 1e8
    from every score but the diagonal and, for local queries (rows >= 1), the global
    columns: a local token attends to itself and to the global token only, the global token
    to itself only."""
    n = N_GLOBAL + n_local
    i = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    return jnp.asarray((i == j) | ((i >= N_GLOBAL) & (j < N_GLOBAL)))


def pool_attention(p: PoolAttention, x: jax.Array, grid: tuple[int, int, int], heads: int,
                   q_stride: tuple[int, int, int], kv_stride: tuple[int, int, int], *, upsample_q: bool = False,
                   mask: jax.Array | None = None, impl: str = "xla") -> tuple[jax.Array, tuple[int, int, int]]:
    """MViT's pooling attention (MultiScaleAttention, mode "conv"): x [B, 1 + L, D], a global
    token then L = t * h * w local tokens in (t, h, w) raster order on `grid`. q, k and v are
    linear maps of x; where p.pool_q is set the queries go through a depthwise conv of stride
    q_stride (transposed, i.e. upsampling, with upsample_q), keys and values through theirs of
    stride kv_stride, each conv followed by a layer norm over the head's channels. Returns
    [B, 1 + L_q, D] on the queries' grid, and that grid. mask: optional bool broadcastable to
    [B, heads, 1 + L_q, 1 + L_kv] (True: may attend; on XLA). impl: as `layers.attention`'s."""
    b, n, d = x.shape
    hd = d // heads
    q, k, v = (layers.linear(w, x).reshape(b, n, heads, hd) for w in (p.q, p.k, p.v))  # [B, 1 + L, heads, hd]
    grid_q = grid
    if p.pool_q is not None:
        q, grid_q = pool_heads(p.pool_q, q, grid, q_stride, transpose=upsample_q)
    elif q_stride != (1, 1, 1):
        raise ValueError(f"a query stride {q_stride} needs a query pooling conv")
    k, _ = pool_heads(p.pool_k, k, grid, kv_stride)
    v, _ = pool_heads(p.pool_v, v, grid, kv_stride)
    impl = layers.attention_impl(impl, x.dtype, hd)
    if mask is not None and impl == "cudnn":
        impl = "xla"  # a general boolean mask is XLA's; the GLC module is small (N = 257 at the paper's size)
    y = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=impl)  # [B, 1 + L_q, heads, hd]
    return layers.linear(p.out, y.reshape(b, -1, d)), grid_q


def _max_pool_tokens(x: jax.Array, grid: tuple[int, int, int], stride: tuple[int, int, int]) -> jax.Array:
    """MultiScaleBlock's residual pool_skip: max pool of kernel s + 1 (s where s = 1), stride
    s, padding kernel // 2 over the local tokens [B, 1 + L, D]; the global token passes."""
    g, loc = _split(x, grid)  # [B, 1, D], [B, t, h, w, D]
    ks = tuple(s + 1 if s > 1 else s for s in stride)
    pad = ((0, 0), *((k // 2, k // 2) for k in ks), (0, 0))
    y = jax.lax.reduce_window(loc, -jnp.inf, jax.lax.max, (1, *ks, 1), (1, *stride, 1), pad)
    return _join(g, y)


def _resize_tokens(x: jax.Array, grid: tuple[int, int, int], new_grid: tuple[int, int, int]) -> jax.Array:
    """Trilinear resize of the local tokens [B, 1 + L, D] from grid to new_grid (PyTorch's
    Upsample(mode="trilinear"), align_corners False: half-pixel centres, as jax.image.resize);
    the global token passes."""
    g, loc = _split(x, grid)
    loc = jax.image.resize(loc, (loc.shape[0], *new_grid, loc.shape[-1]), "linear")
    return _join(g, loc)


def _gelu_mlp(p: GeluMLP, x: jax.Array) -> jax.Array:
    # approximate=False: PyTorch's nn.GELU default is the exact (erf) form.
    return layers.linear(p.fc2, jax.nn.gelu(layers.linear(p.fc1, x), approximate=False))


def _drop_path(x: jax.Array, rate, key: jax.Array | None) -> jax.Array:
    """Stochastic depth: zero a sample's branch with probability `rate`, scale the rest by
    1 / (1 - rate); identity without a key."""
    if key is None:
        return x
    keep = 1.0 - rate
    m = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return x * (m / keep).astype(x.dtype)


def block(p: MViTBlock, x: jax.Array, spec: BlockSpec, *, mask: jax.Array | None = None, impl: str = "xla",
          key: jax.Array | None = None, rate=0.0) -> jax.Array:
    """One block (MultiScaleBlock, GlobalLocalBlock or MultiScaleDecoderBlock by `spec`):
    x [B, 1 + L, D_in] on spec.grid -> [B, 1 + L', D_out] on the queries' grid.

        x = residual(x) + attention(norm1(x));  y = norm2(x);  x = proj(y) + mlp(y)

    (proj only where the width changes), the residual max-pooled where queries are pooled,
    trilinearly upsampled in the decoder, the identity otherwise."""
    k1, k2 = (None, None) if key is None else jax.random.split(key)
    y, grid_q = pool_attention(p.attn, layers.layer_norm(p.norm1, x, _BLOCK_EPS), spec.grid, spec.heads,
                               spec.q_stride, spec.kv_stride, upsample_q=spec.upsample, mask=mask, impl=impl)
    if spec.upsample:
        res = _resize_tokens(x, spec.grid, grid_q)
    elif spec.q_stride != (1, 1, 1):
        res = _max_pool_tokens(x, spec.grid, spec.q_stride)
    else:
        res = x
    x = res + _drop_path(y, rate, k1)
    xn = layers.layer_norm(p.norm2, x, _BLOCK_EPS)
    h = _gelu_mlp(p.mlp, xn)
    if p.proj is not None:
        x = layers.linear(p.proj, xn)
    return x + _drop_path(h, rate, k2)


def _global_token(p: GlobalEmbed, x: jax.Array) -> jax.Array:
    """CasGlobalEmbed on the cube embedding [B, t0, h0, w0, D0] -> the global token [B, 1, D0]:
    (norm, relu, conv) per conv, each conv (3, 3, 3) of stride (1, 2, 2), then a linear
    layer over the flattened result."""
    for n, c in zip(p.norms, p.convs):
        x = jax.nn.relu(layers.layer_norm(n, x))
        x = conv3d(c, x, (1, 2, 2), (1, 1, 1))
    return layers.linear(p.linear, x.reshape(x.shape[0], -1))[:, None]


def glc(p: GLCParams, clip: jax.Array, cfg: GLCConfig, *, key: jax.Array | None = None, decode: bool = True) -> GLCOut:
    """GLC on clip [B, T, H, W, C] (T = cfg.frames, H = W = cfg.image_size, C = in_channels),
    any float scale (normalise as the data pipeline does). key: stochastic depth for training
    (None: deterministic). Returns saliency logits [B, T_out, H_out, W_out] (cfg.saliency_shape:
    [B, 8, 64, 64] at the paper's size, softmax over each frame's pixels; see
    SALIENCY_TEMPERATURE), f_sa and f_glc [B, N, D] on cfg.token_grid (N = 256, D = 768 at the
    paper's size, (t, h, w) raster order) and their layer-normed concatenation [B, N, 2 D].
    Computes in cfg.dtype. decode False skips the decoder: saliency is then None (a reader of
    the encoder's features alone, the policy's variant D)."""
    want = (cfg.frames, cfg.image_size, cfg.image_size, cfg.in_channels)
    if clip.ndim != 5 or tuple(clip.shape[1:]) != want:
        raise ValueError(f"clip must be [B, {', '.join(map(str, want))}], got {clip.shape}")
    b = clip.shape[0]
    dt = cfg.dtype
    p = layers.cast(p, dt)
    grid0 = cfg.stage_grids[0]
    d0 = cfg.embed_dim
    k_enc, k_glc = (None, None) if key is None else jax.random.split(key)

    with jax.named_scope("embed"):
        x = conv3d(p.patch, clip.astype(dt), cfg.patch_stride, cfg.patch_padding)  # [B, t0, h0, w0, D0]
        g = _global_token(p.global_embed, x)  # [B, 1, D0], from the tokens before position embedding (GLC_Gaze.forward)
        pos = p.pos_time[:, None, :] + p.pos_space[None, :, :]  # [t0, h0 * w0, D0]
        x = _join(g, x.reshape(b, -1, d0) + pos.reshape(1, -1, d0))  # [B, 1 + L0, D0]
    skips = [x]  # the embedding, then each stage's last output but the last stage's

    def run(bp, x, spec, mask=None, key=None, rate=0.0):
        def f(bp, x, key, rate):
            return block(bp, x, spec, mask=mask, impl=cfg.attention, key=key, rate=rate)

        return (jax.checkpoint(f) if cfg.remat else f)(bp, x, key, rate)

    with jax.named_scope("encoder"):
        rates = np.linspace(0.0, cfg.drop_path, sum(cfg.depths), dtype=np.float32)  # GLC's dpr
        for i, (gp, spec) in enumerate(zip(p.encoder, encoder_plan(cfg))):
            keys = None if k_enc is None else jax.random.split(jax.random.fold_in(k_enc, i), spec.count)
            xs = (gp, keys, jnp.asarray(rates[spec.first:spec.first + spec.count]))
            if spec.count == 1:  # a block that changes the shape (pools or widens) stands alone
                x = run(jax.tree.map(lambda a: a[0], gp), x, spec, key=None if keys is None else keys[0],
                        rate=float(rates[spec.first]))
            else:  # a run of identical shape-keeping blocks: one scan
                x = jax.lax.scan(lambda x, xs, s=spec: (run(xs[0], x, s, key=xs[1], rate=xs[2]), None), x, xs)[0]
            if spec.skip:
                skips.append(x)
    f_sa = x  # [B, 1 + N, D]

    with jax.named_scope("glc"):
        mask = glc_mask(cfg.tokens)[None, None]  # [1, 1, 1 + N, 1 + N]
        f_glc = run(p.glc, f_sa, glc_spec(cfg), mask=mask, key=k_glc, rate=cfg.glc_drop_path)
        x = layers.layer_norm(p.norm, jnp.concatenate([f_sa, f_glc], axis=-1), _BLOCK_EPS)  # [B, 1 + N, 2 D]
    encoded = x
    if not decode:
        return GLCOut(None, f_sa[:, N_GLOBAL:], f_glc[:, N_GLOBAL:], encoded[:, N_GLOBAL:])

    with jax.named_scope("decoder"):
        plan = decoder_plan(cfg)
        for j, (dp, spec) in enumerate(zip(p.decoder, plan)):
            x = run(dp, x, spec)
            if j < len(plan) - 1:
                x = x + skips[len(plan) - 1 - j]  # stage S-2-j's last output, same grid and width
        t_out, h_out, w_out = cfg.saliency_shape
        loc = x[:, N_GLOBAL:].reshape(b, t_out, h_out, w_out, d0)
        emb = _split(skips[0], grid0)[1]  # [B, t0, h0, w0, D0]
        loc = loc + jax.image.resize(emb, (b, t_out, h_out, w_out, d0), "linear")  # F.interpolate, trilinear
        sal = layers.linear(p.head, loc)[..., 0]  # [B, T_out, H_out, W_out]
    return GLCOut(sal.astype(jnp.float32), f_sa[:, N_GLOBAL:], f_glc[:, N_GLOBAL:], encoded[:, N_GLOBAL:])


# Read-only (a mapping proxy): variants come from dataclasses.replace, never by editing a preset.
GLC_SIZES = types.MappingProxyType({
    # 8 frames of 64 x 64: 4 x 16 x 16 tokens of 8, three stages (1, 1, 3 blocks, the last
    # two one scan) to 4 x 4 x 4 = 64 tokens of 32; saliency [B, 8, 16, 16].
    "cpu_tiny": GLCConfig(image_size=64, embed_dim=8, heads=1, depths=(1, 1, 3), pool_kv_stride=(1, 4, 4),
                          decoder_heads=(4, 2, 1), decoder_kv_stride=(1, 2, 4)),
    # 8 frames of 128 x 128: 4 x 32 x 32 tokens of 48, GLC's four stages with 10 blocks to
    # 4 x 4 x 4 = 64 tokens of 384; saliency [B, 8, 32, 32].
    "gpu_small": GLCConfig(image_size=128, embed_dim=48, heads=1, depths=(1, 2, 5, 2), pool_kv_stride=(1, 4, 4),
                           decoder_heads=(8, 4, 4, 2), decoder_kv_stride=(1, 2, 4, 8)),
    # GLC's MViT-B: 8 frames of 256 x 256 -> 4 x 64 x 64 tokens of 96 -> 4 x 8 x 8 = 256 tokens
    # of 768 (the paper's P * P = 256, D = 768); saliency [B, 8, 64, 64].
    "paper": GLCConfig(),
})
