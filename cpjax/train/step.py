"""The train state and the one jitted train step: draw a batch, augment, render the views,
run both stages, take the action loss, and update with LAMB.

`train_step(state, samples, index) -> (state, metrics)` is pure: the batch is drawn from the
state's key, so the same state gives the same next state bit for bit (what exact resume
relies on). A step whose loss or gradient is not finite returns the state unchanged, key
included, with `metrics["finite"]` False: every later call repeats the same failing step, so
the loop can check only when it logs, stop, and report that step's metrics.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from cpjax import geometry as geo
from cpjax import optim
from cpjax.losses import ActionLogits, ActionTargets, action_loss, soft_cross_entropy
from cpjax.nets import layers, policy
from cpjax.render.augment import augment as augment_cloud, fold_yaw, move_pose
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import heatmap as hmlib
from cpjax.sim.rollout import PROPRIO_LAYOUT, PROPRIO_SIZE
from cpjax.sim.tasks import get_task
from cpjax.train import data
from cpjax.train.distributed import global_array


class TrainState(NamedTuple):
    params: policy.PolicyParams
    opt_state: tuple
    step: jax.Array  # int32 []
    key: jax.Array  # uint32 [2]


def schedule(cfg):
    """The learning rate as a function of the step: warm-up, then cosine decay."""
    t = cfg.train
    return optim.warmup_cosine(t.peak_lr, t.warmup, t.steps)


def make_optimizer(cfg, params) -> optim.Optimizer:
    """LAMB (8-bit or 32-bit) with warm-up + cosine decay, optionally after clipping."""
    t = cfg.train
    make = optim.lamb_8bit if t.lamb_8bit else optim.lamb
    lamb = make(schedule(cfg), weight_decay=t.weight_decay, mask=policy.decay_mask(params),
                stacked=layers.stacked_flags(params))
    return optim.chain(optim.clip_by_global_norm(t.clip_norm), lamb) if t.clip_norm > 0 else lamb


def init_state(cfg) -> TrainState:
    key = jax.random.PRNGKey(cfg.train.seed)
    key, k_init = jax.random.split(key)
    params = policy.init_policy(k_init, cfg.net)
    opt = make_optimizer(cfg, params)
    return TrainState(params, opt.init(params), jnp.zeros((), jnp.int32), key)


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
    proprio: jax.Array  # [B, P] the samples' proprioception, its hand pose moved with the scene


def yaw_periods(tasks: tuple[str, ...]) -> jax.Array:
    """[T] radians: the yaw period of each task's expert (2 pi / its `yaw_symmetry`)."""
    return jnp.asarray([2.0 * math.pi / get_task(n).yaw_symmetry for n in tasks], jnp.float32)


def _moved_hand(proprio: jax.Array, transform: jax.Array, period) -> jax.Array:
    """Proprioception [PROPRIO_SIZE] with the hand's pose carried by the augmentation's
    `transform` and, given a yaw `period`, folded as the label is: a keypose that keeps the
    hand's orientation keeps it in the augmented scene."""
    if proprio.shape[-1] != PROPRIO_SIZE:
        raise ValueError(f"net.hand_pose needs demos that record the hand (proprio [{PROPRIO_SIZE}]), "
                         f"got proprio {proprio.shape}: regenerate the demos")
    pos_at, quat_at = PROPRIO_LAYOUT["hand_pos"], PROPRIO_LAYOUT["hand_quat"]
    pos, quat = move_pose(transform, proprio[pos_at], proprio[quat_at])
    if period is not None:
        quat = fold_yaw(quat, period)
    return proprio.at[pos_at].set(pos).at[quat_at].set(quat)


def prepare_one(key: jax.Array, s: data.Samples, cfg, train: bool = True) -> Prepared:
    """Fuse, augment (train), crop, render stage 1 and (about the noisy true point) stage 2.
    One sample (vmap this)."""
    net, t = cfg.net, cfg.train
    k_aug, k_noise = jax.random.split(key)
    cloud = cl.fuse(s.rgb, s.depth, s.intrinsics, s.cam2world, bounds=None)  # world, every hit
    trans, quat = s.action[:3], s.action[3:7]
    proprio = s.proprio
    if train:
        aug = augment_cloud(k_aug, cloud.xyz, trans, quat, cloud.valid, max_shift=t.aug_translation,
                             max_yaw=math.radians(t.aug_yaw))
        cloud = cl.Cloud(aug.points, cloud.rgb, aug.valid)
        trans, quat = aug.translation, aug.quat
        period = yaw_periods(t.task_list)[s.task] if t.fold_yaw else None
        if period is not None:
            quat = fold_yaw(quat, period)
        if net.hand_pose:  # the hand moves, and folds, with the scene and the label
            proprio = _moved_hand(proprio, aug.transform, period)
    cloud = cl.to_cube(cl.crop(cloud))
    point = cl.normalise(trans)
    cams1 = camlib.static_cameras(net.image_size)
    views1 = policy.stage1_views(cloud, net)
    noise = jax.random.uniform(k_noise, (3,), minval=-t.stage2_noise, maxval=t.stage2_noise) if train else 0.0
    cams2, views2 = policy.stage2_views(cloud, point + noise, net)
    uv2 = hmlib.project_point(cams2, point)[0]
    return Prepared(views1, views2, hmlib.heatmap_targets(cams1, point), hmlib.heatmap_targets(cams2, point), uv2,
                    geo.quat_to_euler_bins(quat, net.rot_bins), (s.action[7] > 0.5).astype(jnp.int32),
                    (s.action[8] > 0.5).astype(jnp.int32), proprio)


def loss_fn(params, batch: data.Samples, prep: Prepared, cfg):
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


def batch_sharding(mesh):
    return NamedSharding(mesh, P("data"))


def make_train_step(cfg, mesh, params):
    """The jitted train step for `cfg` over the devices of `mesh` (axis "data"): the batch is
    split over devices, parameters and optimizer state are replicated (data parallel; one
    device and the CPU run the same program)."""
    bsz = cfg.train.batch
    if bsz % mesh.size:
        raise ValueError(f"train.batch={bsz} must be a multiple of the {mesh.size} devices")
    opt = make_optimizer(cfg, params)
    lr = schedule(cfg)

    def step(state: TrainState, samples: data.Samples, index: data.TaskIndex):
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
            finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
            new = keep(TrainState(params, opt_state, state.step + 1, key), state)
        metrics = dict(metrics, grad_norm=grad_norm, finite=finite, lr=lr(state.step))
        return new, metrics

    return jax.jit(step, donate_argnums=(0,))


def make_mesh(devices=None):
    """A 1-D mesh "data" over `devices` (default: every device of every process)."""
    return jax.sharding.Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def replicate(tree, mesh):
    """Every leaf, whole, on every device of `mesh` (which may span processes)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: global_array(x, sharding), tree)


__all__ = ["Prepared", "TrainState", "batch_sharding", "init_state", "loss_fn", "make_mesh", "make_optimizer",
           "make_train_step", "prepare_one", "replicate", "schedule", "yaw_periods"]
