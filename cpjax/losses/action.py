"""Action cross-entropies (RVT-2's): translation heatmaps, rotation bins, gripper, collision.

Every term is a cross-entropy from logits, averaged over the batch (and over views for the
heatmaps); the loss is their unweighted sum, as in RVT-2, and each term is also a metric.
Inputs may have any leading batch axes (`...`); vmap for anything else.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

NUM_ROT_BINS = 72  # 5-degree Euler bins per axis (RVT-2)


class ActionLogits(NamedTuple):
    """What the action heads predict."""

    heatmap: jax.Array  # [..., V, H, W] translation logits, one map a view
    rot: jax.Array  # [..., 3, R] Euler-bin logits for x, y, z (R = 72)
    gripper: jax.Array  # [..., 2] logits for (closed, open)
    collision: jax.Array  # [..., 2] logits for (avoid collisions, ignore collisions)


class ActionTargets(NamedTuple):
    """The expert's action in the same discrete form."""

    heatmap: jax.Array  # [..., V, H, W] non-negative maps (e.g. `render.heatmap.gaussian_heatmap`), any scale
    rot: jax.Array  # [..., 3] int bin index in [0, R) for x, y, z
    gripper: jax.Array  # [...] int, 1 = open
    collision: jax.Array  # [...] int, 1 = ignore collisions


def soft_cross_entropy(logits: jax.Array, target: jax.Array) -> jax.Array:
    """-sum_k target_k log softmax(logits)_k over the last axis, with target normalised to
    sum 1 (an all-zero target gives 0). (..., K), (..., K) -> (...). Stable for large logits."""
    target = jnp.maximum(target.astype(jnp.float32), 0.0)
    total = jnp.sum(target, axis=-1, keepdims=True)
    target = target / jnp.where(total > 0, total, 1.0)
    return -jnp.sum(target * jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1), axis=-1)


def class_cross_entropy(logits: jax.Array, label: jax.Array) -> jax.Array:
    """-log softmax(logits)[label]. (..., K) logits, (...) int labels -> (...)."""
    log_p = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    return -jnp.take_along_axis(log_p, label[..., None].astype(jnp.int32), axis=-1)[..., 0]


def action_loss(
    logits: ActionLogits, targets: ActionTargets
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The summed action loss and its terms.

    Returns (total, metrics), float32 scalars, with metrics keys
    trans (heatmap CE, mean over batch and views), rot_x, rot_y, rot_z, gripper, collision
    (each a mean over the batch) and total = their sum.
    """
    *lead, v, h, w = logits.heatmap.shape
    hm = soft_cross_entropy(
        logits.heatmap.reshape(*lead, v, h * w), targets.heatmap.reshape(*lead, v, h * w)
    )  # [..., V]
    rot = class_cross_entropy(logits.rot, targets.rot)  # [..., 3]
    metrics = {
        "trans": jnp.mean(hm),
        "rot_x": jnp.mean(rot[..., 0]),
        "rot_y": jnp.mean(rot[..., 1]),
        "rot_z": jnp.mean(rot[..., 2]),
        "gripper": jnp.mean(class_cross_entropy(logits.gripper, targets.gripper)),
        "collision": jnp.mean(class_cross_entropy(logits.collision, targets.collision)),
    }
    total = sum(metrics.values())
    metrics["total"] = total
    return total, metrics
