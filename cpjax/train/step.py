"""The one jitted train step: draw a batch, build its views (augmented), run both stages, take
the action loss, and update with LAMB.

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

from cpjax import geometry as geo
from cpjax import optim
from cpjax.losses import ActionLogits, ActionTargets, action_loss, soft_cross_entropy
from cpjax.nets import policy
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import heatmap as hmlib
from cpjax.schema import Sample, action_parts
from cpjax.train import data, inputs
from cpjax.train.distributed import batch_sharding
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


def prepare_one(key: jax.Array, s: Sample, cfg, train: bool = True) -> Prepared:
    """One sample (vmap this): its views (`inputs.views`, augmented when `train`), stage 2's
    views about the (noisy, when `train`) true point, and the targets."""
    net, t = cfg.net, cfg.train
    k_aug, k_noise = jax.random.split(key)
    inp = inputs.views(s.obs, cfg, k_aug if train else None, action=s.action, task=s.task)
    a = action_parts(inp.action)
    point = cl.normalise(a.translation)
    cams1 = camlib.static_cameras(net.image_size)
    noise = jax.random.uniform(k_noise, (3,), minval=-t.stage2_noise, maxval=t.stage2_noise) if train else 0.0
    cams2, views2 = policy.stage2_views(inp.views.cloud, point + noise, net)
    uv2 = hmlib.project_point(cams2, point)[0]
    return Prepared(inp.views.images, views2, hmlib.heatmap_targets(cams1, point), hmlib.heatmap_targets(cams2, point),
                    uv2, geo.quat_to_euler_bins(a.quat, net.rot_bins), (a.gripper_open[0] > 0.5).astype(jnp.int32),
                    (a.ignore_collision[0] > 0.5).astype(jnp.int32), inp.proprio)


def loss_fn(params, batch: Sample, prep: Prepared, cfg):
    """Stage 1's heatmap CE + stage 2's action loss (heatmaps, rotation, gripper, collision)."""
    out = policy.forward_train(params, prep.views1, prep.views2, prep.proprio, batch.tokens, batch.token_mask,
                               prep.uv2, prep.rot_bins, cfg.net)
    b, v = out.heat1.shape[:2]
    trans1 = jnp.mean(soft_cross_entropy(out.heat1.reshape(b, v, -1), prep.targets1.reshape(b, v, -1)))
    loss2, metrics = action_loss(
        ActionLogits(out.heat2, out.head.rot, out.head.gripper, out.head.collision),
        ActionTargets(prep.targets2, prep.rot_bins, prep.gripper, prep.collision))
    metrics = {"trans1": trans1, **{("trans2" if k == "trans" else k): x for k, x in metrics.items()}}
    metrics["total"] = loss2 + trans1
    return loss2 + trans1, metrics


def all_finite(tree) -> jax.Array:
    """bool []: every floating leaf of `tree` is finite. Integer leaves (the step, LAMB's count,
    8-bit moments' uint8 codes) hold no inf or nan and are skipped; a quantised moment's float32
    absmax is checked, and carries any inf or nan of the moment it scales. One `jnp.all` over
    one `isfinite(...).all()` a leaf."""
    flags = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.bool_(True)


def make_train_step(cfg, mesh, params):
    """The jitted train step for `cfg` over the devices of `mesh` (axis "data"): the batch is
    split over devices, parameters and optimizer state are replicated (data parallel; one
    device and the CPU run the same program)."""
    bsz = cfg.train.batch
    if bsz % mesh.size:
        raise ValueError(f"train.batch={bsz} must be a multiple of the {mesh.size} devices")
    opt = make_optimizer(cfg, params)
    lr = schedule(cfg)

    def step(state: TrainState, samples: Sample, index: data.TaskIndex):
        key, k_draw, k_prep = jax.random.split(state.key, 3)
        with jax.named_scope("prepare"):  # the scopes label the profiler's kernels
            idx = data.draw(k_draw, index, bsz)
            batch = jax.lax.with_sharding_constraint(data.gather(samples, idx), batch_sharding(mesh))
            prep = jax.vmap(lambda k, s: prepare_one(k, s, cfg))(jax.random.split(k_prep, bsz), batch)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, prep, cfg)
        with jax.named_scope("optimizer"):
            updates, opt_state = opt.update(grads, state.opt_state, state.params)
            params = optim.apply_updates(state.params, updates)
            grad_norm = optim.global_norm(grads)
            finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & all_finite((params, opt_state))
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
            new = keep(TrainState(params, opt_state, state.step + 1, key), state)
        metrics = dict(metrics, grad_norm=grad_norm, finite=finite, lr=lr(state.step))
        return new, metrics

    return jax.jit(step, donate_argnums=(0,))


__all__ = ["Prepared", "all_finite", "loss_fn", "make_train_step", "prepare_one"]
