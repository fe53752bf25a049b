"""Learning-rate schedule (linear warm-up, then cosine decay to a floor) and gradient clipping."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from cpjax.optim.base import Optimizer, PyTree, global_norm


def warmup_cosine(
    peak_lr: float,
    warmup_steps: int,
    total_steps: int,
    floor: float = 0.0,
    init_lr: float = 0.0,
) -> Callable[[jax.Array], jax.Array]:
    """step -> learning rate (float32 []): init_lr -> peak_lr linearly over `warmup_steps`,
    then peak_lr -> floor along half a cosine until `total_steps`, and `floor` after that.

    lr(0) = init_lr, lr(warmup_steps) = peak_lr, lr(total_steps) = floor. The paper: peak
    5.44e-3, 2000 warm-up steps, 32.5K steps. The step is the number of updates already applied
    (what `lamb` passes), so it works inside jit with a traced step.
    """
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(
            f"need 0 <= warmup_steps <= total_steps, got {warmup_steps}, {total_steps}"
        )

    def schedule(step: jax.Array) -> jax.Array:
        s = jnp.asarray(step, jnp.float32)
        warm = init_lr + (peak_lr - init_lr) * s / max(warmup_steps, 1)
        frac = jnp.clip((s - warmup_steps) / max(total_steps - warmup_steps, 1), 0.0, 1.0)
        cos = floor + 0.5 * (peak_lr - floor) * (1.0 + jnp.cos(jnp.pi * frac))
        return jnp.where(s < warmup_steps, warm, cos).astype(jnp.float32)

    return schedule


def clip_grads_by_global_norm(grads: PyTree, max_norm: float) -> tuple[PyTree, jax.Array]:
    """Scale every leaf by min(1, max_norm / ||grads||) (one global norm over all leaves).

    Returns (clipped grads, the norm before clipping, float32 []). A zero or small gradient is
    left untouched, so the division never sees a zero norm.
    """
    norm = global_norm(grads)
    clip = norm > max_norm
    scale = jnp.where(clip, max_norm / jnp.where(clip, norm, 1.0), 1.0)
    return jax.tree.map(lambda g: (g * scale).astype(g.dtype), grads), norm


class ClipState(NamedTuple):
    """Clipping keeps no state; an empty tuple keeps `chain`'s states uniform."""


def clip_by_global_norm(max_norm: float) -> Optimizer:
    """`clip_grads_by_global_norm` as a transformation, to put in front of LAMB with `chain`."""

    def init(params: PyTree) -> ClipState:
        del params
        return ClipState()

    def update(grads: PyTree, state: ClipState, params: PyTree = None) -> tuple[PyTree, ClipState]:
        del params
        return clip_grads_by_global_norm(grads, max_norm)[0], state

    return Optimizer(init, update)
