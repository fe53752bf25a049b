"""The one jitted train step: draw a batch, build its views (augmented), run both stages, take
the action loss (and, for variants trained with it, L_cgc over keypoints of the views the step
rendered), and update with LAMB.

`train_step(state, samples, index) -> (state, metrics)` is pure: the batch is drawn from the
state's key, so the same state gives the same next state bit for bit (what exact resume
relies on). A step whose loss, gradient, new parameters or new optimizer state is not finite
(a finite gradient times a huge learning rate can still overflow a weight) returns the state
unchanged, key included, with `metrics["finite"]` False: every later call repeats the same
failing step, so the loop can check only when it logs, stop, and report that step's metrics,
and a state it holds is never poisoned.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import config as cfgmod
from cpjax import geometry as geo
from cpjax import optim
from cpjax.optim import all_finite
from cpjax.losses import ActionLogits, ActionTargets, action_loss, cycle_ap, loss_of_pairs, soft_cross_entropy
from cpjax.nets import policy
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import heatmap as hmlib
from cpjax.nets.dynamic import ClipFrames
from cpjax.render import egocentric as eg
from cpjax.render import keypoints as kplib
from cpjax.schema import Sample, action_parts
from cpjax.train import data, inputs
from cpjax.train.distributed import batch_sharding
from cpjax.train.gaze_presets import dynamic_spec
from cpjax.train.state import TrainState, make_optimizer, schedule


class Prepared(NamedTuple):
    """One batch in the network's terms."""

    views1: jax.Array  # [B, 3, S, S, 10]
    views2: jax.Array  # [B, 3, S, S, 10]
    targets1: jax.Array  # [B, 3, S, S]
    targets2: jax.Array  # [B, 3, S, S]
    uv2: jax.Array  # [B, 3, 2]
    rot_bins: jax.Array  # int32 [B, 3]
    gripper: jax.Array  # int32 [B]
    collision: jax.Array  # int32 [B]
    proprio: jax.Array  # [B, PROPRIO_SIZE] the samples' proprioception, its hand pose moved with the scene
    kp1: kplib.Keypoints | None = None  # L_cgc's keypoints of views1 (variants with it), else None
    kp2: kplib.Keypoints | None = None  # and of views2 (train.cgc_stage2)
    dyn: policy.DynBatch | None = None  # the dynamic views (dual-stream variants), augmented with the cloud
    dtarget: jax.Array | None = None  # [B, 2, S_d, S_d] each stage's dynamic-view translation target (heatmap variants)


def keypoint_config(cfg) -> kplib.KeypointConfig:
    """The keypoints L_cgc trains on (cfg.train's cgc_ fields). Candidates are view 1's pixels
    co-visible in at least one other view (require_all False), each keypoint valid in the views
    that see it: L_cgc's pair (p, p + 1) ranks the keypoints valid in both, and the three
    axis-aligned views see few points all at once (25 of 300 on push_buttons at 224 px,
    docs/policy.md)."""
    t = cfg.train
    return kplib.KeypointConfig(num=t.cgc_keypoints, nms_radius=t.cgc_nms_radius, require_all=False,
                                mode="noisy" if t.cgc_noisy else "exact")


def prepare_one(key: jax.Array, s: Sample, cfg, train: bool = True, frames: ClipFrames | None = None) -> Prepared:
    """One sample (vmap this): its views (`inputs.views`, augmented when `train`), stage 2's
    views about the (noisy, when `train`) true point, the targets and, for a variant trained
    with L_cgc, the keypoints of those views (computed here, from the views as augmented).
    A dual-stream variant also gets each stage's dynamic view of the sample's clip `frames`
    ([T, ...], `data.load_clip_frames`), moved by the same augmentation, stage 2's zoomed
    about the same centre as its static views, and the true point's pixel and target there."""
    net, t = cfg.net, cfg.train
    k_aug, k_noise = jax.random.split(key)
    inp = inputs.views(s.obs, cfg, k_aug if train else None, action=s.action, task=s.task)
    a = action_parts(inp.action)
    point = cl.normalise(a.translation)
    cams1 = camlib.static_cameras(net.image_size)
    noise = jax.random.uniform(k_noise, (3,), minval=-t.stage2_noise, maxval=t.stage2_noise) if train else 0.0
    cams2, views2 = policy.stage2_views(inp.views.cloud, point + noise, net)
    uv2 = hmlib.project_point(cams2, point)[0]
    on1, on2 = cfgmod.cgc_stages(cfg)
    k_kp1, k_kp2 = jax.random.split(jax.random.fold_in(key, 1))
    with jax.named_scope("keypoints"):
        kp1 = kplib.keypoints(k_kp1, inp.views.images, cams1, keypoint_config(cfg)) if on1 else None
        kp2 = kplib.keypoints(k_kp2, views2, cams2, keypoint_config(cfg)) if on2 else None
    dyn = dtarget = None
    spec = dynamic_spec(cfg)
    if spec is not None:
        if frames is None:
            raise ValueError(f"variant {cfg.variant} reads each sample's clip: pass its frames (data.load_clip_frames)")
        with jax.named_scope("dynamic_views"):  # one cloud an instant for both stages
            centres = (None, point + noise) if spec.heatmap else (point + noise,)
            clips = eg.policy_clips(frames.rgb, frames.depth, frames.intrinsics, frames.cam2world, frames.virtual,
                                    inp.transform, centres, spec.ego, spec.glc.image_size)
            c2 = clips[-1]
            duv = hmlib.project_point(c2.camera, point)[0][0]
            dyn = policy.DynBatch(clips[0].frames if spec.heatmap else None, c2.frames, duv)
            if spec.heatmap:  # each stage's own camera (stage 2's magnified about its centre)
                dtarget = jnp.stack([hmlib.heatmap_targets(c.camera, point)[0] for c in clips])
    return Prepared(inp.views.images, views2, hmlib.heatmap_targets(cams1, point), hmlib.heatmap_targets(cams2, point),
                    uv2, geo.quat_to_euler_bins(a.quat, net.rot_bins), (a.gripper_open[0] > 0.5).astype(jnp.int32),
                    (a.ignore_collision[0] > 0.5).astype(jnp.int32), inp.proprio, kp1, kp2, dyn, dtarget)


def cgc_term(feats: jax.Array, kp: kplib.Keypoints, scale: float, cfg, prefix: str):
    """L_cgc of a batch at one stage and its parts: feats [B, 3, M, D] (`policy.keypoint_features`),
    kp the batch's keypoints, `scale` the stage's view units a cube unit (1, or net.zoom at
    stage 2: zeta is measured in the frame the stage's views are drawn in).

    Each sample's L_cgc is 1 - the mean SmoothAP of its view pairs that hold a keypoint (valid
    in both views); the batch's is the mean over the samples that have one (`has_valid`), 0
    with none. Metrics: the loss, each pair's mean AP over the samples where it is defined
    (`{prefix}_ap12` for views 1 -> 2, ..., `_ap31` closing the loop; 0 where none is), the
    keypoints a sample (valid in view 1) and those valid in all three views."""
    t = cfg.train
    ap = jax.vmap(lambda f, p, v: cycle_ap(f, p * scale, v, t.cgc_tau, t.cgc_zeta))(feats, kp.points, kp.valid)
    per_sample = loss_of_pairs(ap)  # each sample's L_cgc [B], 0 where it has no keypoint
    has = per_sample.has_valid.astype(jnp.float32)  # [B]
    loss = jnp.sum(has * per_sample.value) / jnp.maximum(jnp.sum(has), 1.0)
    w = ap.has_valid.astype(jnp.float32)  # [B, 3]
    pair_ap = jnp.sum(w * ap.value, 0) / jnp.maximum(jnp.sum(w, 0), 1.0)  # [3]
    metrics = {prefix: loss, f"{prefix}_keypoints": jnp.mean(jnp.sum(kp.valid[:, 0], -1).astype(jnp.float32)),
               f"{prefix}_covisible": jnp.mean(kp.count.astype(jnp.float32))}
    for p, name in enumerate(("ap12", "ap23", "ap31")):
        metrics[f"{prefix}_{name}"] = pair_ap[p]
    return loss, metrics


def loss_fn(params, batch: Sample, prep: Prepared, cfg, glc_params=None):
    """L_action (stage 1's heatmap CE + stage 2's action loss: heatmaps, rotation, gripper,
    collision), plus train.cgc_weight x L_cgc for a variant trained with it (the mean of the
    stages' terms, `cgc_term`). With the dynamic view's heatmap a stage's translation CE is the
    mean over its four views (the dynamic one's target: the Gaussian at the true point's pixel,
    none when it is out of view), as RVT-2 averages over its views. glc_params: the frozen GLC
    of variants D-F. Metrics: every part, "action" and "total"."""
    kuv1 = None if prep.kp1 is None else prep.kp1.uv
    kuv2 = None if prep.kp2 is None else prep.kp2.uv
    out = policy.forward_train(params, prep.views1, prep.views2, prep.proprio, batch.tokens, batch.token_mask,
                               prep.uv2, prep.rot_bins, cfg.net, kuv1, kuv2, prep.dyn, glc_params, dynamic_spec(cfg))
    b, v = out.heat1.shape[:2]
    trans1 = jnp.mean(soft_cross_entropy(out.heat1.reshape(b, v, -1), prep.targets1.reshape(b, v, -1)))
    loss2, metrics = action_loss(
        ActionLogits(out.heat2, out.head.rot, out.head.gripper, out.head.collision),
        ActionTargets(prep.targets2, prep.rot_bins, prep.gripper, prep.collision))
    metrics = {"trans1": trans1, **{("trans2" if k == "trans" else k): x for k, x in metrics.items()}}
    if out.dheat1 is not None:  # a stage's 3 static views' mean and its dynamic view's CE, over 4 views
        for i, dheat in ((1, out.dheat1), (2, out.dheat2)):
            ce = jnp.mean(soft_cross_entropy(dheat.reshape(b, -1), prep.dtarget[:, i - 1].reshape(b, -1)))
            metrics[f"dyn{i}"] = ce
            metrics[f"trans{i}"] = (v * metrics[f"trans{i}"] + ce) / (v + 1)
        trans1 = metrics["trans1"]
        loss2 = sum(metrics[k] for k in ("trans2", "rot_x", "rot_y", "rot_z", "gripper", "collision"))
    total = loss2 + trans1
    metrics["action"] = total
    terms = []
    for feats, kp, scale, prefix in ((out.kfeat1, prep.kp1, 1.0, "cgc1"), (out.kfeat2, prep.kp2, cfg.net.zoom, "cgc2")):
        if feats is not None:
            term, m = cgc_term(feats, kp, scale, cfg, prefix)
            terms.append(term)
            metrics.update(m)
    if terms:
        metrics["cgc"] = sum(terms) / len(terms)
        total = total + cfg.train.cgc_weight * metrics["cgc"]
    metrics["total"] = total
    return total, metrics


def make_train_step(cfg, mesh, params):
    """The jitted train step for `cfg` over the devices of `mesh` (axis "data"): the batch is
    split over devices, parameters and optimizer state are replicated (data parallel; one
    device and the CPU run the same program)."""
    bsz = cfg.train.batch
    if bsz % mesh.size:
        raise ValueError(f"train.batch={bsz} must be a multiple of the {mesh.size} devices")
    opt = make_optimizer(cfg, params)
    lr = schedule(cfg)

    def step(state: TrainState, samples: Sample, index: data.TaskIndex, frames: ClipFrames | None = None):
        key, k_draw, k_prep = jax.random.split(state.key, 3)
        with jax.named_scope("prepare"):  # the scopes label the profiler's kernels
            idx = data.draw(k_draw, index, bsz)
            batch = jax.lax.with_sharding_constraint(data.gather(samples, idx), batch_sharding(mesh))
            clips = None if frames is None else jax.tree.map(lambda x: x[batch.clip], frames)  # [B, T, ...]
            prep = jax.vmap(lambda k, s, f: prepare_one(k, s, cfg, frames=f))(jax.random.split(k_prep, bsz), batch, clips)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, prep, cfg, state.frozen)
        with jax.named_scope("optimizer"):
            updates, opt_state = opt.update(grads, state.opt_state, state.params)
            params = optim.apply_updates(state.params, updates)
            grad_norm = optim.global_norm(grads)
            finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & all_finite((params, opt_state))
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
            new = keep(TrainState(params, opt_state, state.step + 1, key, state.frozen), state)
        metrics = dict(metrics, grad_norm=grad_norm, finite=finite, lr=lr(state.step))
        return new, metrics

    return jax.jit(step, donate_argnums=(0,))


__all__ = ["Prepared", "all_finite", "cgc_term", "keypoint_config", "loss_fn", "make_train_step", "prepare_one"]
