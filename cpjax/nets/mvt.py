"""RVT-2's multi-view transformer (one stage), as pure functions.

views [B, V, S, S, 10] (xyz, rgb, depth, pixel location) and proprioception [B, P] become
patch tokens (a 1x1 conv, a p x p stride-p conv, proprioception concatenated to every patch),
go through within-view attention (each view alone), then joint attention over the language
tokens and all views' tokens, and come out as
- one translation heatmap a view, [B, V, S, S] logits, by convex upsampling of the tokens;
- a coarse feature map a view, [B, V, S/p, S/p, F], that the action heads pool;
- the encoder's output, [B, V, S/p, S/p, D]: the joint transformer's tokens of each view,
  layer-normed and laid on its patch grid, the one tensor both the decoder (convex upsampling
  of the heatmap) and the heads' feature projection read. It is the paper's "RVT Encoder"
  output, after which L_cgc's trainable 3x3 conv sits (`cpjax.nets.policy.keypoint_features`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.nets import layers
from cpjax.schema import GRIPPER_STATE, PROPRIO as SCHEMA_PROPRIO

VIEW_CHANNELS = 10  # xyz (3), rgb (3), depth (1), pixel location (3)
PROPRIO = GRIPPER_STATE.stop  # gripper open, two finger widths, keyframe index (RVT-2's)
HAND_FEATURES = 9  # with NetConfig.hand_pose: the hand's cube-frame position (3), sin and cos of its Euler angles (6)
MAX_KEYFRAMES = 25  # episodes have at most 25 keyframe steps
# The keyframe index gets a learnt embedding rather than a scaled scalar: it is the only cue
# of progress through a multi-step instruction ("push A, then B"), and as a scalar k / 25 the
# steps differed by 0.04 in one input feature (the tiny preset then could not tell them apart).


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """Sizes of the static-view policy. Defaults are the paper's (RVT-2's): 224 views, patch 14
    (16 x 16 tokens a view), width 512, 8 heads, 4 within-view + 4 joint layers."""

    image_size: int = 224
    patch: int = 14
    width: int = 512
    heads: int = 8
    depth_view: int = 4
    depth_joint: int = 4
    mlp_ratio: int = 4
    im_channels: int = 64  # per-pixel channels before patchifying, and the heads' feature width
    text_vocab: int = 1024
    text_len: int = 16
    text_depth: int = 2
    head_hidden: int = 256
    rot_bins: int = 72  # 5-degree Euler bins (RVT-2)
    zoom: float = 4.0  # stage 2 renders the cloud scaled by this about stage 1's point
    bf16: bool = False  # compute in bfloat16 (parameters and optimizer state stay float32)
    # Recompute the full-resolution stem and each transformer block in the backward pass
    # instead of storing their activations. At the paper's sizes in bf16 the backward's
    # residuals (both stages, the text encoder and the heads: `jax.vjp`'s residuals at
    # batch 2 and 4 on the CPU, the folded stem) are 0.05 GB a sample with everything
    # recomputed, 0.21 with remat_policy "dots", 1.04 with the stem alone (remat_blocks
    # False), 1.27 with nothing, on top of 0.16 GB of bf16 parameter copies.
    remat: bool = True
    # With remat on, whether the transformer blocks are recomputed too (False: only the stem
    # is; the blocks' activations are stored, and the backward runs no second forward of them).
    remat_blocks: bool = True
    # What a recomputed block keeps from its forward pass: "nothing" (only its input) or
    # "dots" (also its matmuls' outputs: the backward then recomputes norms, activations and
    # attention, not the projections; `layers.REMAT_POLICIES`).
    remat_policy: str = "nothing"
    # Blocks as one lax.scan over layers (True) or a Python loop (see layers.blocks).
    scan_blocks: bool = True
    # Attention: "auto" (cuDNN's fused attention on a GPU in bf16, else XLA's), "xla", "cudnn".
    attention: str = "auto"
    # Also give the network the hand's current pose (not in RVT-2, whose proprioception is
    # gripper state and time only; 3D Diffuser Actor's is the pose): many keyposes keep the
    # current orientation (a push, a lift), which RVT-2 must otherwise read from the views.
    hand_pose: bool = False

    @property
    def proprio_size(self) -> int:
        """Width of the proprioception `mvt` takes: PROPRIO, then HAND_FEATURES with hand_pose."""
        return PROPRIO + (HAND_FEATURES if self.hand_pose else 0)

    @property
    def tokens(self) -> int:
        return (self.image_size // self.patch) ** 2

    @property
    def dtype(self):
        return jnp.bfloat16 if self.bf16 else jnp.float32


class MVTParams(NamedTuple):
    inp: layers.Conv  # 1x1, 10 -> C
    inp_norm: layers.Norm
    patch: layers.Conv  # p x p, stride p, C -> C
    patch_norm: layers.Norm
    proprio: layers.Linear  # 3 -> C (gripper open, finger widths)
    step_embed: jax.Array  # [MAX_KEYFRAMES, C], the keyframe index
    to_width: layers.Linear  # 2C -> D
    pos: jax.Array  # [V, N, D]
    lang: layers.Linear  # D_text -> D
    view_blocks: layers.Block  # stacked [depth_view, ...]
    joint_blocks: layers.Block  # stacked [depth_joint, ...]
    out_norm: layers.Norm
    feat: layers.Linear  # D -> C, the features the heads read
    heat1: layers.Conv  # 3x3, D -> C   } RVT-2's ConvexUpSample: low-resolution heat values
    heat2: layers.Conv  # 3x3, C -> 1   }
    mask1: layers.Conv  # 3x3, D -> C   } and the upsampling weights, 9 p^2 a coarse cell
    mask2: layers.Conv  # 3x3, C -> 9 p^2


def init_mvt(key: jax.Array, cfg: NetConfig, n_views: int = 3) -> MVTParams:
    if cfg.image_size % cfg.patch:
        raise ValueError(f"image_size {cfg.image_size} is not a multiple of patch {cfg.patch}")
    if cfg.width % cfg.heads:
        raise ValueError(f"width {cfg.width} is not a multiple of heads {cfg.heads}")
    ks = jax.random.split(key, 12)
    c, d, p = cfg.im_channels, cfg.width, cfg.patch
    hd = d // cfg.heads
    return MVTParams(
        inp=layers.init_conv(ks[0], 1, VIEW_CHANNELS, c),
        inp_norm=layers.init_norm(c),
        patch=layers.init_conv(ks[1], p, c, c),
        patch_norm=layers.init_norm(c),
        proprio=layers.init_linear(ks[2], cfg.proprio_size - 1, c),
        step_embed=jax.random.normal(jax.random.fold_in(ks[2], 1), (MAX_KEYFRAMES, c), jnp.float32),
        to_width=layers.init_linear(ks[3], 2 * c, d),
        pos=0.02 * jax.random.normal(ks[4], (n_views, cfg.tokens, d), jnp.float32),
        lang=layers.init_linear(ks[5], d, d),
        view_blocks=layers.init_blocks(ks[6], cfg.depth_view, d, cfg.heads, hd, cfg.mlp_ratio),
        joint_blocks=layers.init_blocks(ks[7], cfg.depth_joint, d, cfg.heads, hd, cfg.mlp_ratio),
        out_norm=layers.init_norm(d),
        feat=layers.init_linear(ks[8], d, c),
        heat1=layers.init_conv(ks[9], 3, d, c),
        heat2=layers.init_conv(ks[10], 3, c, 1),
        mask1=layers.init_conv(ks[11], 3, d, c),
        mask2=layers.init_conv(jax.random.fold_in(ks[11], 1), 3, c, 9 * p * p),
    )


class MVTOut(NamedTuple):
    heatmap: jax.Array  # [B, V, S, S] float32 logits
    feats: jax.Array  # [B, V, S/p, S/p, C] coarse features for the heads
    encoded: jax.Array  # [B, V, S/p, S/p, D] the encoder's output (module docstring), cfg.dtype


def _stem(p: MVTParams, x: jax.Array, patch: int) -> jax.Array:
    """Full-resolution pixels [N, S, S, 10] -> patch features [N, g, g, C]: 1x1 conv, group
    norm, GELU (without the conv's full-resolution output: `layers.pointwise_group_norm`),
    then the p x p patch conv, group norm, GELU."""
    x = jax.nn.gelu(layers.pointwise_group_norm(p.inp, p.inp_norm, x, groups=4))
    x = layers.conv(p.patch, x, stride=patch, padding="VALID")
    return jax.nn.gelu(layers.group_norm(p.patch_norm, x, groups=4))


def mvt(p: MVTParams, views: jax.Array, proprio: jax.Array, lang: jax.Array, lang_mask: jax.Array,
        cfg: NetConfig) -> MVTOut:
    """One stage. views [B, V, S, S, 10], proprio [B, cfg.proprio_size] (gripper open, finger
    widths, keyframe index, then `policy.proprio_input`'s hand features), lang [B, L, D] token features with
    lang_mask [B, L] (False on padding, which must come after every valid token, as
    `text.tokenize` pads). Computes in cfg.dtype; outputs float32 heatmaps."""
    b, v, s, _, ch = views.shape
    if (s, ch) != (cfg.image_size, VIEW_CHANNELS):
        raise ValueError(f"views must be [B, V, {cfg.image_size}, {cfg.image_size}, {VIEW_CHANNELS}], got {views.shape}")
    if proprio.shape[-1] != cfg.proprio_size:
        raise ValueError(f"proprio must be [B, {cfg.proprio_size}] (hand_pose={cfg.hand_pose}), got {proprio.shape}")
    dt = cfg.dtype
    p = layers.cast(p, dt)
    g = s // cfg.patch  # tokens a side
    with jax.named_scope("patchify"):
        stem = jax.checkpoint(_stem, static_argnums=(2,)) if cfg.remat else _stem
        x = stem(p, views.reshape(b * v, s, s, ch).astype(dt), cfg.patch).reshape(b, v, g * g, -1)
        # The input's first PROPRIO entries are schema.PROPRIO's gripper, fingers and keyframe.
        at = SCHEMA_PROPRIO["keyframe"]
        k = jnp.clip(jnp.round(proprio[:, at.start]).astype(jnp.int32), 0, MAX_KEYFRAMES - 1)
        state = jnp.concatenate([proprio[:, :at.start], proprio[:, at.stop:]], axis=-1)  # all but the index
        pr = layers.linear(p.proprio, state.astype(dt)) + p.step_embed[k]  # [B, C]
        pr = jnp.broadcast_to(pr[:, None, None], x.shape)
        x = layers.linear(p.to_width, jnp.concatenate([x, pr], axis=-1)) + p.pos[:v]  # [B, V, N, D]
    remat_blocks = cfg.remat and cfg.remat_blocks
    with jax.named_scope("within_view"):
        x = layers.blocks(p.view_blocks, x.reshape(b * v, g * g, -1), cfg.heads, remat=remat_blocks,
                          impl=cfg.attention, scan=cfg.scan_blocks, remat_policy=cfg.remat_policy)
        x = x.reshape(b, v * g * g, -1)
    with jax.named_scope("joint"):
        # Views first, then language: the language padding is then a suffix of the sequence,
        # which both attention implementations take as a key length (attention has no
        # notion of order, so this is the same function as language first).
        n_view = v * g * g
        xl = jnp.concatenate([x, layers.linear(p.lang, lang.astype(dt))], axis=1)  # [B, V*N + L, D]
        kv_len = n_view + jnp.sum(lang_mask, axis=-1, dtype=jnp.int32)
        x = layers.blocks(p.joint_blocks, xl, cfg.heads, remat=remat_blocks, kv_len=kv_len, impl=cfg.attention,
                          scan=cfg.scan_blocks, remat_policy=cfg.remat_policy)[:, :n_view]
        x = layers.layer_norm(p.out_norm, x).reshape(b * v, g, g, -1)  # [B*V, g, g, D]
    with jax.named_scope("upsample"):
        low = layers.conv(p.heat2, jax.nn.gelu(layers.conv(p.heat1, x)))  # [B*V, g, g, 1]
        wts = 0.1 * layers.conv(p.mask2, jax.nn.gelu(layers.conv(p.mask1, x)))  # RVT-2's mask scale 0.1
        heat = layers.convex_upsample(low, wts, cfg.patch)  # [B*V, S, S, 1]
    feats = layers.linear(p.feat, x).reshape(b, v, g, g, -1)
    return MVTOut(heat.reshape(b, v, s, s).astype(jnp.float32), feats, x.reshape(b, v, g, g, -1))
