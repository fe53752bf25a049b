"""The static-view policy (RVT-2, the paper's variant A): two MVT stages, the instruction
encoder and the action heads, joined to the point-cloud renderer.

    views (cpjax.train.inputs.views: fused cloud in the cube frame, 3 orthographic views)
      -> stage 1 -> heatmaps
      -> 3D point p1 -> 3 views zoomed x4 about p1 -> stage 2 -> heatmaps -> point p2
      -> features pooled at p2 -> rotation (x, y | x, z | x, y), gripper, collision

Stage 1 predicts translation only. While training, stage 2 is centred on the true point plus
uniform noise (RVT-2) and its local features are read at the true point; at inference both
come from the predictions. Everything is written for a batch [B, ...] of one sample each.

Variants trained with L_cgc (the paper's B) add a trainable 3x3 conv on a stage's encoder
output (`mvt.MVTOut.encoded`) whose features, sampled bilinearly at the keypoints, only L_cgc
reads (`keypoint_features`): the action heads never see them, so inference skips the conv and
a B checkpoint evaluates as an A one does (`for_inference`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.nets import heads as headlib
from cpjax.nets import layers, mvt, text
from cpjax.nets.mvt import NetConfig
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import heatmap as hmlib
from cpjax.render import views as viewlib
from cpjax.schema import GRIPPER_STATE, Action, pack_action, proprio_parts

N_VIEWS = 3


class PolicyParams(NamedTuple):
    text: text.TextParams
    stage1: mvt.MVTParams
    stage2: mvt.MVTParams
    heads: headlib.HeadParams
    # L_cgc's 3x3 feature conv (D -> D) on each stage's encoder output; None where the variant
    # trains no L_cgc at that stage (None is an empty subtree: no leaf, nothing checkpointed).
    cgc1: layers.Conv | None = None
    cgc2: layers.Conv | None = None


def init_policy(key: jax.Array, cfg: NetConfig, cgc: tuple[bool, bool] = (False, False)) -> PolicyParams:
    """Fresh parameters; `cgc` says which stages get L_cgc's feature conv (stage 1, stage 2).
    The other parameters do not depend on `cgc`: variants A and B start from the same ones."""
    k_text, k1, k2, k_heads = jax.random.split(key, 4)
    c = cfg.width
    conv = lambda i: layers.init_conv(jax.random.fold_in(key, 1000 + i), 3, c, c) if cgc[i] else None  # noqa: E731
    return PolicyParams(
        text=text.init_text(k_text, cfg.text_vocab, cfg.text_len, cfg.width, cfg.text_depth, cfg.heads),
        stage1=mvt.init_mvt(k1, cfg, N_VIEWS),
        stage2=mvt.init_mvt(k2, cfg, N_VIEWS),
        heads=headlib.init_heads(k_heads, cfg, N_VIEWS),
        cgc1=conv(0),
        cgc2=conv(1),
    )


def for_inference(params: PolicyParams) -> PolicyParams:
    """The parameters inference reads: without L_cgc's feature convs, so that evaluation of
    every variant runs the same programs."""
    return params._replace(cgc1=None, cgc2=None)


def num_params(params) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(params))


def decay_mask(params: PolicyParams):
    """Weight decay on matrices, kernels and embeddings, not on biases and norms (a leaf of a
    stacked block has one more axis)."""
    return jax.tree.map(lambda x, s: x.ndim >= (3 if s else 2), params, layers.stacked_flags(params))


# --- views ------------------------------------------------------------------------------------


class Views(NamedTuple):
    """Stage 1's input: the observation's fused cloud in the cube frame (stage 2 re-renders it
    zoomed) and the orthographic views of it (`cpjax.train.inputs.views` builds both, for
    training and inference alike). Leading axes: none for one sample, [B] for a batch."""

    cloud: cl.Cloud  # xyz [..., N, 3] cube units, rgb [..., N, 3], valid [..., N]
    images: jax.Array  # [..., 3, S, S, 10]


def stage1_views(cloud: cl.Cloud, cfg: NetConfig) -> jax.Array:
    """Stage 1's input [3, S, S, 10] of one cube-frame cloud."""
    return viewlib.static_views(cloud.xyz, cloud.rgb, cloud.valid, cfg.image_size).images


def stage2_views(cloud: cl.Cloud, centre: jax.Array, cfg: NetConfig):
    """(stage 2's cameras, its input [3, S, S, 10]): the static views zoomed about `centre`
    (cube units) of one cube-frame cloud."""
    cams, v = viewlib.zoomed_views(camlib.static_cameras(cfg.image_size), cloud.xyz, cloud.rgb, cloud.valid,
                                   centre, cfg.zoom)
    return cams, v.images


# --- forward ----------------------------------------------------------------------------------


def proprio_input(proprio: jax.Array, cfg: NetConfig) -> jax.Array:
    """The stages' proprioception [B, cfg.proprio_size] from an observation's
    [B, schema.PROPRIO_SIZE] (`schema.PROPRIO`): gripper open, finger widths and keyframe
    index; with cfg.hand_pose also the hand's position in cube units and the sine and cosine
    of its extrinsic xyz Euler angles (those of the rotation bins, so that keeping the current
    orientation is a short step for the heads). Without hand_pose a [B, 4] input will do."""
    if not cfg.hand_pose:
        return proprio[:, GRIPPER_STATE]
    parts = proprio_parts(proprio)
    euler = geo.quat_to_euler_xyz(geo.normalize(parts.hand_quat))
    return jnp.concatenate([proprio[:, GRIPPER_STATE], cl.normalise(parts.hand_pos), jnp.sin(euler), jnp.cos(euler)], -1)


def encode(params: PolicyParams, tokens: jax.Array, mask: jax.Array, cfg: NetConfig) -> jax.Array:
    """Instruction token features [B, L, D]."""
    return text.encode_text(params.text, tokens, mask, cfg.heads, cfg.dtype, cfg.attention)


def sample_features(fmap: jax.Array, uv: jax.Array, patch: int) -> jax.Array:
    """A coarse map fmap [B, V, g, g, D] read bilinearly (`heads.bilinear`, clamped at the
    border) at uv [B, V, M, 2], full-resolution pixels (column, row) of views of g * patch
    pixels: float32 [B, V, M, D]."""
    grid_uv = (uv.astype(jnp.float32) + 0.5) / patch - 0.5  # full-resolution pixel -> token grid
    sample = jax.vmap(jax.vmap(jax.vmap(headlib.bilinear, (None, 0))))  # over B, V, then M
    return sample(fmap.astype(jnp.float32), grid_uv)


def keypoint_features(conv: layers.Conv, encoded: jax.Array, uv: jax.Array, patch: int) -> jax.Array:
    """L_cgc's features of keypoints: the 3x3 `conv` over each view's encoder output
    encoded [B, V, g, g, D] (padding SAME), sampled at uv [B, V, M, 2] (`sample_features`).
    Returns float32 [B, V, M, D].

    The conv refines the token grid (14 pixels a token at the paper's sizes) by mixing each
    token with its neighbours (the paper, after You et al. 2025); bilinear sampling then reads
    a feature between token centres, so keypoints in one token still differ."""
    b, v, g, _, d = encoded.shape
    f = layers.conv(layers.cast(conv, encoded.dtype), encoded.reshape(b * v, g, g, d)).reshape(b, v, g, g, d)
    return sample_features(f, uv, patch)


class TrainOut(NamedTuple):
    heat1: jax.Array  # [B, 3, S, S] logits
    heat2: jax.Array  # [B, 3, S, S]
    head: headlib.HeadOut
    kfeat1: jax.Array | None = None  # [B, 3, M, D] L_cgc's keypoint features of stage 1 (given kuv1)
    kfeat2: jax.Array | None = None  # [B, 3, M, D] and of stage 2 (given kuv2)


def forward_train(params: PolicyParams, views1, views2, proprio, tokens, mask, uv2, rot_bins,
                  cfg: NetConfig, kuv1=None, kuv2=None) -> TrainOut:
    """Both stages with teacher forcing. views [B, 3, S, S, 10]; uv2 [B, 3, 2] the true point's
    pixels in stage 2's views; rot_bins [B, 3] the true bins; proprio as `proprio_input` takes it.
    kuv1, kuv2: [B, 3, M, 2] keypoints' pixels in each stage's views, or None; given one, the
    stage's L_cgc conv (params.cgc1 / cgc2) gives their features (`keypoint_features`)."""
    for name, kuv in (("cgc1", kuv1), ("cgc2", kuv2)):
        if kuv is not None and getattr(params, name) is None:
            raise ValueError(f"keypoints given for {name} but the parameters have no {name} conv (variant without L_cgc)")
    proprio = proprio_input(proprio, cfg)
    # The named scopes label the profiler's kernels (benchmarks/train_throughput.py --profile).
    with jax.named_scope("text"):
        lang = encode(params, tokens, mask, cfg)
    with jax.named_scope("stage1"):
        o1 = mvt.mvt(params.stage1, views1, proprio, lang, mask, cfg)
    with jax.named_scope("stage2"):
        o2 = mvt.mvt(params.stage2, views2, proprio, lang, mask, cfg)
    with jax.named_scope("heads"):
        pooled = headlib.pool_features(o2.feats, o2.heatmap, uv2, cfg.patch)
        head = headlib.heads(params.heads, pooled, cfg, rot_bins)
    with jax.named_scope("cgc_features"):
        kf1 = None if kuv1 is None else keypoint_features(params.cgc1, o1.encoded, kuv1, cfg.patch)
        kf2 = None if kuv2 is None else keypoint_features(params.cgc2, o2.encoded, kuv2, cfg.patch)
    return TrainOut(o1.heatmap, o2.heatmap, head, kf1, kf2)


def _point(cams, heat):
    prob = jax.nn.softmax(heat.reshape(heat.shape[0], -1), -1).reshape(heat.shape)
    return hmlib.heatmaps_to_point(cams, prob)[0]


class Inference(NamedTuple):
    action: jax.Array  # [B, ACTION_SIZE]: `schema.ACTION` (world translation, quaternion, gripper, collision)
    point1: jax.Array  # [B, 3]: stage 1's point, world metres (stage 2 zooms in about it)


def infer(params: PolicyParams, views: Views, proprio: jax.Array, tokens: jax.Array, mask: jax.Array,
          cfg: NetConfig) -> Inference:
    """Keypose actions of a batch of observations' views (`Views` with a leading [B]; proprio
    [B, PROPRIO_SIZE]), with stage 1's point beside them (diagnostics: cpjax.train.validate).
    Stage 2 re-renders each cloud zoomed about stage 1's point."""
    cams1 = camlib.static_cameras(cfg.image_size)
    proprio = proprio_input(proprio, cfg)
    lang = encode(params, tokens, mask, cfg)
    o1 = mvt.mvt(params.stage1, views.images, proprio, lang, mask, cfg)
    p1 = jax.vmap(lambda h: _point(cams1, h))(o1.heatmap)  # [B, 3] cube
    cams2, views2 = jax.vmap(lambda c, p: stage2_views(c, p, cfg))(views.cloud, p1)
    o2 = mvt.mvt(params.stage2, views2, proprio, lang, mask, cfg)
    p2 = jax.vmap(_point)(cams2, o2.heatmap)
    uv2 = jax.vmap(hmlib.project_point)(cams2, p2)[0]  # [B, 3, 2]
    h = headlib.heads(params.heads, headlib.pool_features(o2.feats, o2.heatmap, uv2, cfg.patch), cfg)
    bins = jnp.argmax(h.rot, -1)  # [B, 3]
    quat = geo.euler_bins_to_quat(bins, cfg.rot_bins)
    grip = jnp.argmax(h.gripper, -1).astype(jnp.float32)
    coll = jnp.argmax(h.collision, -1).astype(jnp.float32)
    action = pack_action(Action(cl.denormalise(p2), quat, grip[:, None], coll[:, None]))
    return Inference(action, cl.denormalise(p1))


__all__ = ["Inference", "PolicyParams", "TrainOut", "Views", "decay_mask", "encode", "for_inference", "forward_train",
           "infer", "init_policy", "keypoint_features", "num_params", "proprio_input", "sample_features", "stage1_views",
           "stage2_views"]
