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

Variants with the dynamic-view stream (C-F, `cpjax.nets.dynamic`) give each stage a fourth
view: GLC on the stage's egocentric clip (the last T recorded instants rendered from the
dynamic virtual camera, of the stage's cube: the whole one, or the zoomed one about the
stage's centre) yields F_4 and, but for D, H_4. Translation is searched over the back-projected
heatmaps of all four views (`render.heatmap.search` with the dynamic camera); the heads read
stage 2's four views. Variant C's GLC is part of these parameters and trains with them; D-F's is
pretrained and frozen, passed beside them (`glc_params`), never in the optimizer's state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.nets import dynamic as dynlib
from cpjax.nets import glc as glclib
from cpjax.nets import heads as headlib
from cpjax.nets import layers, mvt, text
from cpjax.nets.mvt import NetConfig
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import egocentric as eg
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
    # The dynamic view's projection and heat conv (variants C-F), and variant C's own GLC.
    dyn: dynlib.DynParams | None = None
    glc: glclib.GLCParams | None = None


def init_policy(key: jax.Array, cfg: NetConfig, cgc: tuple[bool, bool] = (False, False),
                dynamic: dynlib.DynamicSpec | None = None) -> PolicyParams:
    """Fresh parameters; `cgc` says which stages get L_cgc's feature conv (stage 1, stage 2),
    `dynamic` the dynamic-view stream's spec (None: static views only). The text encoder and
    both stages do not depend on either: every variant's start from the same ones (the heads
    read more features with the dynamic view)."""
    k_text, k1, k2, k_heads = jax.random.split(key, 4)
    c = cfg.width
    conv = lambda i: layers.init_conv(jax.random.fold_in(key, 1000 + i), 3, c, c) if cgc[i] else None  # noqa: E731
    extra = 0 if dynamic is None else dynamic.pooled * cfg.im_channels
    return PolicyParams(
        text=text.init_text(k_text, cfg.text_vocab, cfg.text_len, cfg.width, cfg.text_depth, cfg.heads),
        stage1=mvt.init_mvt(k1, cfg, N_VIEWS),
        stage2=mvt.init_mvt(k2, cfg, N_VIEWS),
        heads=headlib.init_heads(k_heads, cfg, N_VIEWS, extra),
        cgc1=conv(0),
        cgc2=conv(1),
        dyn=None if dynamic is None else dynlib.init_dynamic(jax.random.fold_in(key, 2000), dynamic, cfg.im_channels),
        glc=glclib.init_glc(jax.random.fold_in(key, 3000), dynamic.glc) if dynamic is not None and dynamic.trainable else None,
    )


def check_dynamic(params: PolicyParams, spec: dynlib.DynamicSpec | None, glc_params) -> None:
    """ValueError, one line, when the parameters are not of the variant `spec` says (a
    static-only policy given a dynamic view, or the other way round; a frozen GLC missing)."""
    if spec is None:
        if params.dyn is not None:
            raise ValueError("the parameters have a dynamic-view stream (variants C-F) but this config has none (A, B)")
        return
    if params.dyn is None:
        raise ValueError("this config has a dynamic-view stream (variants C-F) but the parameters have none (A, B)")
    if (params.dyn.heat is not None) != spec.heatmap:
        raise ValueError(f"the parameters {'have' if params.dyn.heat is not None else 'lack'} the dynamic view's heatmap "
                         f"conv, the config's variant {'uses' if spec.heatmap else 'has no'} heatmap")
    if spec.trainable != (params.glc is not None):
        raise ValueError("the config trains GLC with the policy (variant C) but the parameters hold no GLC"
                         if spec.trainable else "the parameters hold a trained GLC (variant C), the config freezes one")
    if not spec.trainable and glc_params is None:
        raise ValueError("a frozen GLC (variants D-F) must be given as glc_params")


def for_inference(params: PolicyParams) -> PolicyParams:
    """The parameters inference reads: without L_cgc's feature convs, so that evaluation of
    every variant runs the same programs."""
    return params._replace(cgc1=None, cgc2=None)


def num_params(params) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(params))


def stacked_flags(params: PolicyParams):
    """The parameters' tree with True on every leaf stacked along a layer axis (the
    transformers' blocks, variant C's GLC encoder groups): LAMB's `stacked` argument."""
    flags = layers.stacked_flags(params._replace(glc=None))
    return flags._replace(glc=None if params.glc is None else glclib.glc_stacked_flags(params.glc))


def decay_mask(params: PolicyParams):
    """Weight decay on matrices, kernels and embeddings, not on biases and norms (a leaf of a
    stacked block has one more axis)."""
    return jax.tree.map(lambda x, s: x.ndim >= (3 if s else 2), params, stacked_flags(params))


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


class DynBatch(NamedTuple):
    """A training batch's dynamic views (rendered by the train step from the samples' clips,
    augmented with them): stage 1's clip (None without the heatmap: D reads stage 2's features
    only), stage 2's, and the true point's pixel in stage 2's dynamic camera."""

    clip1: jax.Array | None  # [B, T, G, G, 4]
    clip2: jax.Array  # [B, T, G, G, 4]
    uv: jax.Array  # [B, 2] (stage 2's camera: stage 1's magnified about the zoom centre, egocentric.stage2_camera)


class TrainOut(NamedTuple):
    heat1: jax.Array  # [B, 3, S, S] logits
    heat2: jax.Array  # [B, 3, S, S]
    head: headlib.HeadOut
    kfeat1: jax.Array | None = None  # [B, 3, M, D] L_cgc's keypoint features of stage 1 (given kuv1)
    kfeat2: jax.Array | None = None  # [B, 3, M, D] and of stage 2 (given kuv2)
    dheat1: jax.Array | None = None  # [B, S_d, S_d] H_4 logits of stage 1's dynamic view (heatmap variants)
    dheat2: jax.Array | None = None  # [B, S_d, S_d] and of stage 2's


def _dynamic_views(params: PolicyParams, glc_params, clip1, clip2, spec: dynlib.DynamicSpec, dtype):
    """(stage 1's DynOut or None, stage 2's DynOut): GLC once on both stages' clips."""
    gp = params.glc if spec.trainable else glc_params
    b = clip2.shape[0]
    clips = clip2 if clip1 is None else jnp.concatenate([clip1, clip2], 0)
    out = dynlib.dynamic_view(params.dyn, dynlib.run_glc(gp, clips, spec), spec, dtype)
    if clip1 is None:
        return None, out
    return jax.tree.map(lambda x: x[:b], out), jax.tree.map(lambda x: x[b:], out)


def forward_train(params: PolicyParams, views1, views2, proprio, tokens, mask, uv2, rot_bins,
                  cfg: NetConfig, kuv1=None, kuv2=None, dyn: DynBatch | None = None, glc_params=None,
                  spec: dynlib.DynamicSpec | None = None) -> TrainOut:
    """Both stages with teacher forcing. views [B, 3, S, S, 10]; uv2 [B, 3, 2] the true point's
    pixels in stage 2's views; rot_bins [B, 3] the true bins; proprio as `proprio_input` takes it.
    kuv1, kuv2: [B, 3, M, 2] keypoints' pixels in each stage's views, or None; given one, the
    stage's L_cgc conv (params.cgc1 / cgc2) gives their features (`keypoint_features`).
    dyn, glc_params, spec: the dynamic views of a dual-stream variant (`spec`; glc_params the
    frozen GLC of D-F), else None."""
    for name, kuv in (("cgc1", kuv1), ("cgc2", kuv2)):
        if kuv is not None and getattr(params, name) is None:
            raise ValueError(f"keypoints given for {name} but the parameters have no {name} conv (variant without L_cgc)")
    check_dynamic(params, spec, glc_params)
    if (dyn is None) != (spec is None):
        raise ValueError("dyn (the batch's dynamic views) and spec go together")
    proprio = proprio_input(proprio, cfg)
    # The named scopes label the profiler's kernels (benchmarks/train_throughput.py --profile).
    with jax.named_scope("text"):
        lang = encode(params, tokens, mask, cfg)
    with jax.named_scope("stage1"):
        o1 = mvt.mvt(params.stage1, views1, proprio, lang, mask, cfg)
    with jax.named_scope("stage2"):
        o2 = mvt.mvt(params.stage2, views2, proprio, lang, mask, cfg)
    d1 = d2 = None
    if spec is not None:
        with jax.named_scope("dynamic"):
            d1, d2 = _dynamic_views(params, glc_params, dyn.clip1 if spec.heatmap else None, dyn.clip2, spec, cfg.dtype)
    with jax.named_scope("heads"):
        pooled = headlib.pool_features(o2.feats, o2.heatmap, uv2, cfg.patch)
        if d2 is not None:
            pooled = jnp.concatenate([pooled, dynlib.pool(d2.feats, d2.heatmap, dyn.uv, spec.size).astype(pooled.dtype)], -1)
        head = headlib.heads(params.heads, pooled, cfg, rot_bins)
    with jax.named_scope("cgc_features"):
        kf1 = None if kuv1 is None else keypoint_features(params.cgc1, o1.encoded, kuv1, cfg.patch)
        kf2 = None if kuv2 is None else keypoint_features(params.cgc2, o2.encoded, kuv2, cfg.patch)
    return TrainOut(o1.heatmap, o2.heatmap, head, kf1, kf2, None if d1 is None else d1.heatmap,
                    None if d2 is None else d2.heatmap)


def _softmax(heat: jax.Array) -> jax.Array:
    """Each map's softmax over its pixels: heat [..., H, W]."""
    return jax.nn.softmax(heat.reshape(*heat.shape[:-2], -1), -1).reshape(heat.shape)


def _point(cams, heat, dyn_cam=None, dyn_heat=None, top_k: int = hmlib.TOP_K):
    """The cube point of one sample's heatmaps [3, S, S] (and a dynamic view's [S_d, S_d])."""
    return hmlib.heatmaps_to_point(cams, _softmax(heat), dyn_cam, None if dyn_heat is None else _softmax(dyn_heat),
                                   top_k=top_k)[0]


class Inference(NamedTuple):
    action: jax.Array  # [B, ACTION_SIZE]: `schema.ACTION` (world translation, quaternion, gripper, collision)
    point1: jax.Array  # [B, 3]: stage 1's point, world metres (stage 2 zooms in about it)


def infer(params: PolicyParams, views: Views, proprio: jax.Array, tokens: jax.Array, mask: jax.Array,
          cfg: NetConfig, frames: dynlib.ClipFrames | None = None, glc_params=None,
          spec: dynlib.DynamicSpec | None = None) -> Inference:
    """Keypose actions of a batch of observations' views (`Views` with a leading [B]; proprio
    [B, PROPRIO_SIZE]), with stage 1's point beside them (diagnostics: cpjax.train.validate).
    Stage 2 re-renders each cloud zoomed about stage 1's point. A dual-stream variant (`spec`)
    also reads `frames`, the last T recorded instants of every camera (`ClipFrames`, [B, T, ...]),
    rendered into each stage's dynamic view here (stage 2's about stage 1's point)."""
    check_dynamic(params, spec, glc_params)
    if (frames is None) != (spec is None):
        raise ValueError("frames (the clips' recorded instants) and spec go together")
    cams1 = camlib.static_cameras(cfg.image_size)
    proprio = proprio_input(proprio, cfg)
    lang = encode(params, tokens, mask, cfg)
    o1 = mvt.mvt(params.stage1, views.images, proprio, lang, mask, cfg)
    if spec is None:
        p1 = jax.vmap(lambda h: _point(cams1, h))(o1.heatmap)  # [B, 3] cube
    else:
        eye = jnp.eye(4, dtype=jnp.float32)
        render = lambda f, centre: eg.policy_clip(f.rgb, f.depth, f.intrinsics, f.cam2world, f.virtual, eye, centre,  # noqa: E731
                                                  spec.ego, spec.glc.image_size)
        c1 = jax.vmap(lambda f: render(f, None))(frames)
        if spec.heatmap:
            d1 = _dynamic_views(params, glc_params, None, c1.frames, spec, cfg.dtype)[1]
            p1 = jax.vmap(lambda h, c, dh: _point(cams1, h, c, dh, spec.top_k))(o1.heatmap, c1.camera, d1.heatmap)
        else:
            p1 = jax.vmap(lambda h: _point(cams1, h))(o1.heatmap)
    cams2, views2 = jax.vmap(lambda c, p: stage2_views(c, p, cfg))(views.cloud, p1)
    o2 = mvt.mvt(params.stage2, views2, proprio, lang, mask, cfg)
    if spec is None:
        p2 = jax.vmap(_point)(cams2, o2.heatmap)
    else:
        c2 = jax.vmap(render)(frames, p1)  # its camera: stage 1's magnified about p1 (egocentric.stage2_camera)
        d2 = _dynamic_views(params, glc_params, None, c2.frames, spec, cfg.dtype)[1]
        if spec.heatmap:
            p2 = jax.vmap(lambda c, h, dc, dh: _point(c, h, dc, dh, spec.top_k))(cams2, o2.heatmap, c2.camera, d2.heatmap)
        else:
            p2 = jax.vmap(_point)(cams2, o2.heatmap)
    uv2 = jax.vmap(hmlib.project_point)(cams2, p2)[0]  # [B, 3, 2]
    pooled = headlib.pool_features(o2.feats, o2.heatmap, uv2, cfg.patch)
    if spec is not None:
        uv_d = jax.vmap(hmlib.project_point)(c2.camera, p2)[0][:, 0]  # [B, 2]
        pooled = jnp.concatenate([pooled, dynlib.pool(d2.feats, d2.heatmap, uv_d, spec.size).astype(pooled.dtype)], -1)
    h = headlib.heads(params.heads, pooled, cfg)
    bins = jnp.argmax(h.rot, -1)  # [B, 3]
    quat = geo.euler_bins_to_quat(bins, cfg.rot_bins)
    grip = jnp.argmax(h.gripper, -1).astype(jnp.float32)
    coll = jnp.argmax(h.collision, -1).astype(jnp.float32)
    action = pack_action(Action(cl.denormalise(p2), quat, grip[:, None], coll[:, None]))
    return Inference(action, cl.denormalise(p1))


__all__ = ["DynBatch", "Inference", "PolicyParams", "TrainOut", "Views", "check_dynamic", "decay_mask", "encode", "for_inference", "forward_train",
           "infer", "init_policy", "keypoint_features", "num_params", "proprio_input", "sample_features", "stage1_views",
           "stacked_flags", "stage2_views"]
