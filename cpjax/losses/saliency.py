"""Saliency-map KL loss for GLC pretraining (wrist-view video -> per-frame end-effector maps).

GLC's form (Lai et al., `KLDiv` in their code): each frame's predicted map P is a distribution
over its H*W pixels, the target Q is normalised to one too, and

    loss = sum_t KL(P_t || Q_t) / (T * log(H W)),    KL(P || Q) = sum_x P log P - P log Q,

i.e. the KL of the *prediction from the target* (P first, the "reverse" direction: mass that
P puts where Q is near zero costs a lot), normalised by log(HW), the KL of a one-hot P from
the uniform map, so that against a uniform target a frame scores in [0, 1]. Q is floored at
1e-10 inside its log, as in GLC, so a zero-probability target pixel costs a bounded ~23 nats.
A frame whose target is all zero (nothing to look at) is scored against the uniform map,
which is GLC's own no-target branch.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_FLOOR = 1e-10


def normalize_maps(maps: jax.Array) -> jax.Array:
    """Per-frame probability maps from non-negative maps: (..., H, W) -> same, each sums to 1;
    an all-zero (or negative-only) frame becomes uniform."""
    maps = jnp.maximum(maps.astype(jnp.float32), 0.0)
    total = jnp.sum(maps, axis=(-2, -1), keepdims=True)
    hw = maps.shape[-2] * maps.shape[-1]
    return jnp.where(total > 0, maps / jnp.where(total > 0, total, 1.0), 1.0 / hw)


def saliency_kl(logits: jax.Array, target: jax.Array) -> jax.Array:
    """GLC's normalised KL(pred || target), averaged over the batch.

    logits: (..., T, H, W) predicted per-frame saliency logits (softmax over each frame's H*W).
    target: (..., T, H, W) non-negative target maps (e.g. a Gaussian at the end effector),
            any scale: each frame is normalised here.
    Returns float32 []: mean over the leading axes of sum_t KL(P_t || Q_t) / (T log(HW)).
    Stable for large logits (log-softmax), and >= 0 up to the 1e-10 floor.
    """
    t, h, w = logits.shape[-3:]
    flat = logits.astype(jnp.float32).reshape(*logits.shape[:-2], h * w)  # [..., T, HW]
    log_p = jax.nn.log_softmax(flat, axis=-1)
    p = jnp.exp(log_p)
    q = normalize_maps(target).reshape(flat.shape)  # [..., T, HW]
    log_q = jnp.log(q + _LOG_FLOOR)
    kl = jnp.sum(p * (log_p - log_q), axis=-1)  # [..., T]
    per_clip = jnp.sum(kl, axis=-1) / (t * math.log(h * w))  # [...]
    return jnp.mean(per_clip)
