"""GLC's position-aware pretraining (the paper's "Position-aware Pretraining"): GLC predicts
the end-effector's pixel in egocentric RGB-D clips, one saliency map a frame, trained with
GLC's KL loss against a Gaussian at the end-effector. The pure pieces: targets, frame
sampling, the loss, and one jitted train step; no I/O (`cpjax.train.pretrain_gaze` is the
command that reads the videos and runs them).

The loss is GLC's (`cpjax.losses.saliency.saliency_kl`, GLC's `KLDiv` in
slowfast/models/losses.py): each frame's prediction P = softmax(logits / 2) over its pixels
(`SALIENCY_TEMPERATURE`, GLC's `frame_softmax(preds, temperature=2)`), its target Q the
normalised Gaussian, and the frame scores KL(P || Q) / log(H W), the prediction *from* the
target (P first, as GLC's code computes sum P log P - P log Q). The loss is the mean of that
over the frames that have a target. GLC gives a frame whose gaze is untracked a uniform
target instead; here a frame whose end-effector is out of view is masked out (its place is
unknown, and a uniform target would teach the network to spread its mass on exactly the
frames the policy later reads for a location).

`make_gaze_step(cfg)` returns `step(state, clips, uv, visible) -> (state, metrics)`, pure as
`cpjax.train.step`'s: the clips and their frames are drawn from the state's key, so the same
state gives the same next state bit for bit, and a step whose loss, gradient, new parameters
or new optimizer state is not finite returns its input state unchanged with
metrics["finite"] False.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import optim
from cpjax.optim import all_finite
from cpjax.errors import BadInput
from cpjax.losses.saliency import saliency_kl
from cpjax.nets import glc as glclib
from cpjax.render.heatmap import gaussian_heatmap

# GLC's Ego4D targets: a cv2 Gaussian kernel of DATA.GAUSSIAN_KERNEL = 19 with sigma=-1, i.e.
# OpenCV's default sigma 0.3 * ((19 - 1) / 2 - 1) + 0.8 = 3.2 pixels of the 64 x 64 saliency
# grid (ego4d_gaze.py `_get_gaussian_map`; a quarter of the 256 px input side).
GLC_SIGMA = 3.2


def _default_glc() -> glclib.GLCConfig:
    return dataclasses.replace(glclib.GLC_SIZES["paper"], in_channels=4)  # RGB-D wrist videos


@dataclasses.dataclass(frozen=True)
class GazeConfig:
    """GLC pretraining. Defaults: the paper's size (8 frames of 256 x 256, RGB-D); the
    optimizer is cpjax's LAMB (as the policy's), its numbers are not the paper's (it gives
    only "15 epochs"), they are starting points to tune."""

    glc: glclib.GLCConfig = dataclasses.field(default_factory=_default_glc)
    batch: int = 16  # clips a step
    steps: int = 10_000  # the cosine's length; the paper trains 15 epochs of its 3,600 videos' clips
    peak_lr: float = 1e-3
    warmup: int = 500  # steps of linear warm-up from 0
    lr_floor: float = 0.0  # the cosine's end
    weight_decay: float = 0.05  # MViT / GLC's SOLVER.WEIGHT_DECAY; matrices and kernels only
    clip_norm: float = 1.0  # global-norm gradient clipping before LAMB; 0 turns it off
    sigma: float = GLC_SIGMA  # the target Gaussian's std, in saliency-grid (output) pixels
    cutoff: float = 3.0  # target values beyond cutoff sigmas are 0 (GLC's kernel is finite too)
    frames: int = 8  # frames sampled a clip (GLC: 8); must equal glc.frames
    stochastic_depth: bool = True  # GLC's drop path while training (off: the step is deterministic in params)
    seed: int = 0

    def __post_init__(self):
        check_gaze_config(self)


def check_gaze_config(cfg: GazeConfig) -> None:
    """Raise BadInput (a ValueError) on the first field out of range, in one line."""
    checks = (
        (cfg.batch >= 1, f"batch must be >= 1, got {cfg.batch}"),
        (cfg.steps >= 1, f"steps must be >= 1, got {cfg.steps}"),
        (0 <= cfg.warmup <= cfg.steps, f"warmup must be in [0, steps={cfg.steps}], got {cfg.warmup}"),
        (math.isfinite(cfg.peak_lr) and cfg.peak_lr > 0, f"peak_lr must be finite and > 0, got {cfg.peak_lr}"),
        (0 <= cfg.lr_floor <= cfg.peak_lr, f"lr_floor must be in [0, peak_lr={cfg.peak_lr}], got {cfg.lr_floor}"),
        (cfg.weight_decay >= 0, f"weight_decay must be >= 0, got {cfg.weight_decay}"),
        (cfg.clip_norm >= 0, f"clip_norm must be >= 0 (0: no clipping), got {cfg.clip_norm}"),
        (cfg.sigma > 0, f"sigma must be > 0 output pixels, got {cfg.sigma}"),
        (cfg.cutoff > 0, f"cutoff must be > 0 sigmas, got {cfg.cutoff}"),
        (cfg.frames >= 1, f"frames must be >= 1, got {cfg.frames}"),
        (cfg.frames == cfg.glc.frames, f"frames ({cfg.frames}) must equal glc.frames ({cfg.glc.frames})"),
    )
    for ok, msg in checks:
        if not ok:
            raise BadInput(f"gaze config: {msg}")
    try:
        glclib.check_config(cfg.glc)
    except ValueError as e:
        raise BadInput(f"gaze config: glc: {e}") from None
    if cfg.glc.saliency_shape[0] != cfg.frames:
        raise BadInput(f"gaze config: GLC predicts {cfg.glc.saliency_shape[0]} maps for {cfg.frames} frames; "
                       "a target a frame needs them equal (frames even, decoder_t_stride = patch_stride[0])")


# ----------------------------------------------------------------------------- targets


def to_saliency_pixels(uv: jax.Array, image_size: int, out_size: int) -> jax.Array:
    """Input-image pixels uv (..., 2) -> saliency-grid pixels (..., 2), same convention at both
    sizes: u = column, v = row, pixel centres at integers, the image spanning [-0.5, size - 0.5]
    (cpjax's, `gaussian_heatmap`'s). So u_out = (u + 0.5) * out / image - 0.5: at 64 -> 16, input
    pixels 0..3 map to -0.375..0.375 (output pixel 0), input 33.5 (between pixels 33 and 34,
    the centre of the block 32..35) to 8.0. GLC itself centres its kernel at round(x * out) for
    a normalised x in [0, 1], half an output pixel to the right of this (and rounded)."""
    return (uv.astype(jnp.float32) + 0.5) * (out_size / image_size) - 0.5


def gaze_targets(uv: jax.Array, visible: jax.Array, shape: tuple[int, int, int], sigma: float, *,
                 image_size: int, cutoff: float = 3.0) -> tuple[jax.Array, jax.Array]:
    """Per-frame targets and which frames have one.

    uv: [..., T, 2] the end-effector's pixel in each input frame (input-image pixels of an
        image_size x image_size frame; column, row; centres at integers).
    visible: bool [..., T] the end-effector is in view (the renderer's projection is in front
        of the camera and on the image).
    shape: (T, H_out, W_out), GLCConfig.saliency_shape; H_out = W_out.
    sigma: the Gaussian's std in output pixels; values beyond `cutoff` sigmas are 0.
    Returns (targets [..., T, H_out, W_out] float32, each target frame summing to 1 and all
    zeros where masked; mask bool [..., T]: visible and the Gaussian reaches the grid (a point
    more than cutoff sigmas off the grid has no target either)). The loss averages over the
    frames where mask is True and ignores the rest (`gaze_loss`).
    """
    t, h, w = shape
    if uv.shape[-2:] != (t, 2) or visible.shape != uv.shape[:-1]:
        raise ValueError(f"uv must be [..., {t}, 2] and visible [..., {t}], got {uv.shape} and {visible.shape}")
    uv_out = to_saliency_pixels(uv, image_size, w)
    hm = gaussian_heatmap(uv_out, h, w, sigma, cutoff)  # [..., T, H, W], sums to 1 or all 0
    mask = visible.astype(bool) & (jnp.sum(hm, axis=(-2, -1)) > 0) & jnp.all(jnp.isfinite(uv_out), -1)
    return jnp.where(mask[..., None, None], hm, 0.0), mask


def sample_frames(key: jax.Array, n_frames_in_clip, k: int, max_len: int | None = None) -> jax.Array:
    """k sorted random frame indices, int32 [k], in [0, n_frames_in_clip).

    n_frames_in_clip: the clip's valid frames, a Python int or a traced int32 (clips of a
    dataset differ in length and are padded to `max_len`, the static padded length; default
    n_frames_in_clip itself, which must then be an int).

    Without replacement when the clip has at least k frames: k distinct frames, as GLC's
    "randomly sample 8 frames per clip" reads, so no frame is counted twice in the loss and the
    cube embedding's temporal kernel never sees a frame next to a copy of itself (zero motion).
    A shorter clip draws with replacement (sorted, so repeats are adjacent). Sorted: GLC reads
    the frames in time order (its temporal convolutions and time position embedding).
    """
    if max_len is None:
        max_len = n_frames_in_clip
    if not isinstance(max_len, int) or max_len < 1 or k < 1:
        raise ValueError(f"need a static max_len >= 1 and k >= 1, got {max_len!r} and {k}")
    if isinstance(n_frames_in_clip, int) and not 1 <= n_frames_in_clip <= max_len:
        raise ValueError(f"need 1 <= n_frames_in_clip <= max_len={max_len}, got {n_frames_in_clip}")
    n = jnp.asarray(n_frames_in_clip, jnp.int32)
    k_distinct, k_repeat = jax.random.split(key)
    # Distinct: the k highest of uniform scores over the valid frames (padding scores -1 and
    # -2 are never among them while n >= k).
    width = max(max_len, k)
    scores = jnp.where(jnp.arange(width) < n, jax.random.uniform(k_distinct, (width,)), -1.0 - (jnp.arange(width) >= max_len))
    distinct = jnp.sort(jax.lax.top_k(scores, k)[1])
    repeat = jnp.sort(jnp.minimum((jax.random.uniform(k_repeat, (k,)) * n).astype(jnp.int32), n - 1))
    return jnp.where(n >= k, distinct, repeat).astype(jnp.int32)


# ----------------------------------------------------------------------------- loss


def argmax_pixels(logits: jax.Array) -> jax.Array:
    """The most salient pixel of each frame: logits [..., H, W] -> [..., 2] float32 (column,
    row) on the saliency grid (ties: the lowest flat index)."""
    h, w = logits.shape[-2:]
    flat = jnp.argmax(logits.reshape(*logits.shape[:-2], h * w), axis=-1)
    return jnp.stack([flat % w, flat // w], -1).astype(jnp.float32)


def gaze_loss(params: glclib.GLCParams, clips: jax.Array, uv: jax.Array, visible: jax.Array, cfg: GazeConfig,
              key: jax.Array | None = None):
    """GLC's pretraining loss on a batch of sampled frames.

    clips: [B, T, H, W, C] (T = cfg.frames, H = W = glc.image_size, C = glc.in_channels).
    uv: [B, T, 2] end-effector pixels in input-image pixels; visible: bool [B, T].
    key: stochastic depth (None: deterministic, for evaluation).
    Returns (loss float32 [], metrics): loss = the mean over frames with a target of
    KL(P_t || Q_t) / log(H_out W_out) (`saliency_kl` on one frame at a time, logits divided by
    SALIENCY_TEMPERATURE), 0 when no frame has one. With every frame visible this is
    `saliency_kl` on the whole clip (its sum over T / T, mean over B). Metrics: "loss",
    "pixel_error" (mean distance in output pixels from each target frame's saliency argmax
    to its end-effector pixel on the grid), "visible" (the fraction of frames with a target).
    """
    g = cfg.glc
    shape = g.saliency_shape
    targets, mask = gaze_targets(uv, visible, shape, cfg.sigma, image_size=g.image_size, cutoff=cfg.cutoff)  # [B, T, h, w], [B, T]
    logits = glclib.glc(params, clips, g, key=key).saliency / glclib.SALIENCY_TEMPERATURE  # [B, T, h, w]
    # saliency_kl(logits, target) is KL(softmax(logits) || normalise(target)) / (T log HW),
    # averaged over leading axes: on a one-frame clip [1, h, w] it is one frame's score.
    per_frame = jax.vmap(jax.vmap(lambda lg, tg: saliency_kl(lg[None], tg[None])))(logits, targets)  # [B, T]
    w = mask.astype(jnp.float32)
    count = jnp.sum(w)
    loss = jnp.sum(w * per_frame) / jnp.maximum(count, 1.0)
    uv_out = to_saliency_pixels(uv, g.image_size, shape[2])
    err = jnp.linalg.norm(argmax_pixels(jax.lax.stop_gradient(logits)) - jnp.where(mask[..., None], uv_out, 0.0), axis=-1)
    pixel_error = jnp.sum(w * err) / jnp.maximum(count, 1.0)
    return loss, {"loss": loss, "pixel_error": pixel_error, "visible": count / w.size}


# ----------------------------------------------------------------------------- state and step


class GazeState(NamedTuple):
    params: glclib.GLCParams
    opt_state: tuple
    step: jax.Array  # int32 []
    key: jax.Array  # uint32 [2]


def gaze_schedule(cfg: GazeConfig):
    """The learning rate as a function of the step: warm-up from 0, then cosine to lr_floor."""
    return optim.warmup_cosine(cfg.peak_lr, cfg.warmup, cfg.steps, floor=cfg.lr_floor)


def gaze_decay_mask(params: glclib.GLCParams) -> glclib.GLCParams:
    """Weight decay on matrices, conv kernels and the position tables, not on biases and norms
    (`policy.decay_mask`'s rule: a leaf of a stacked encoder group has one more axis)."""
    return jax.tree.map(lambda x, s: x.ndim >= (3 if s else 2), params, glclib.glc_stacked_flags(params))


def make_gaze_optimizer(cfg: GazeConfig, params: glclib.GLCParams) -> optim.Optimizer:
    """LAMB with warm-up + cosine, per-layer trust ratios on the stacked encoder groups
    (`glc_stacked_flags`), decay on `gaze_decay_mask`, after global-norm clipping if clip_norm > 0."""
    lamb = optim.lamb(gaze_schedule(cfg), weight_decay=cfg.weight_decay, mask=gaze_decay_mask(params),
                      stacked=glclib.glc_stacked_flags(params))
    return optim.chain(optim.clip_by_global_norm(cfg.clip_norm), lamb) if cfg.clip_norm > 0 else lamb


def init_gaze_state(cfg: GazeConfig) -> GazeState:
    """A fresh state: GLC's parameters from cfg.seed (`init_glc`; no Ego4D weights here), LAMB's
    zero moments, step 0, and the key the steps draw from."""
    key, k_init = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = glclib.init_glc(k_init, cfg.glc)
    return GazeState(params, make_gaze_optimizer(cfg, params).init(params), jnp.zeros((), jnp.int32), key)


def draw_batch(key: jax.Array, clips: jax.Array, uv: jax.Array, visible: jax.Array, batch: int, k: int,
               lengths: jax.Array | None = None):
    """A batch of `batch` clips (distinct when there are enough), k sorted frames of each
    (`sample_frames`): clips [N, T_clip, H, W, C], uv [N, T_clip, 2], visible [N, T_clip],
    lengths int32 [N] (each clip's valid frames, the rest padding; None: all T_clip) ->
    ([B, k, H, W, C], [B, k, 2], [B, k]) and the indices (clip int32 [B], frames int32 [B, k])."""
    n, t_clip = clips.shape[:2]
    lengths = jnp.full((n,), t_clip, jnp.int32) if lengths is None else lengths
    k_clip, k_frames = jax.random.split(key)
    idx = jax.random.choice(k_clip, n, (batch,), replace=n < batch).astype(jnp.int32)
    frames = jax.vmap(lambda kk, m: sample_frames(kk, m, k, t_clip))(jax.random.split(k_frames, batch), lengths[idx])  # [B, k]
    rows = idx[:, None]
    return (clips[rows, frames], uv[rows, frames], visible[rows, frames]), (idx, frames)


def make_gaze_step(cfg: GazeConfig):
    """The jitted pretraining step `step(state, clips, uv, visible, lengths=None) -> (state, metrics)`.

    clips: [N, T_clip, H, W, C] float (float16 is read as float32), the whole (device-resident) set of clips; uv [N, T_clip,
    2] input pixels; visible bool [N, T_clip]; lengths int32 [N] each clip's valid frames
    (frames past it are padding and never drawn; None: every clip is T_clip long). Each step splits the state's key into the next
    key, a draw (cfg.batch clips, cfg.frames frames each, `draw_batch`) and stochastic depth.
    Metrics: gaze_loss's, "grad_norm", "lr" (this step's), "finite". The input state is
    donated (keep a host copy to reuse it). One compile per set of input shapes.
    """
    lr = gaze_schedule(cfg)

    def step(state: GazeState, clips: jax.Array, uv: jax.Array, visible: jax.Array, lengths: jax.Array | None = None):
        opt = make_gaze_optimizer(cfg, state.params)
        want = (cfg.glc.image_size, cfg.glc.image_size, cfg.glc.in_channels)
        if clips.ndim != 5 or tuple(clips.shape[2:]) != want or uv.shape != (*clips.shape[:2], 2) \
                or visible.shape != clips.shape[:2]:
            raise ValueError(f"clips must be [N, T_clip, {', '.join(map(str, want))}], uv [N, T_clip, 2] and visible "
                             f"[N, T_clip]; got {clips.shape}, {uv.shape}, {visible.shape}")
        key, k_draw, k_drop = jax.random.split(state.key, 3)
        with jax.named_scope("draw"):
            (c, u, v), _ = draw_batch(k_draw, clips, uv, visible, cfg.batch, cfg.frames, lengths)
            c = c.astype(jnp.float32)  # clips may be stored in half precision (videos.Clips)
        k_drop = k_drop if cfg.stochastic_depth else None
        (loss, metrics), grads = jax.value_and_grad(gaze_loss, has_aux=True)(state.params, c, u, v, cfg, k_drop)
        with jax.named_scope("optimizer"):
            updates, opt_state = opt.update(grads, state.opt_state, state.params)
            params = optim.apply_updates(state.params, updates)
            grad_norm = optim.global_norm(grads)
            finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & all_finite((params, opt_state))
            new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), GazeState(params, opt_state, state.step + 1, key),
                               state)
        return new, dict(metrics, grad_norm=grad_norm, finite=finite, lr=lr(state.step))

    return jax.jit(step, donate_argnums=(0,))


__all__ = ["GLC_SIGMA", "GazeConfig", "GazeState", "argmax_pixels", "check_gaze_config", "draw_batch",
           "gaze_decay_mask", "gaze_loss", "gaze_schedule", "gaze_targets", "init_gaze_state", "make_gaze_optimizer",
           "make_gaze_step", "sample_frames", "to_saliency_pixels"]
