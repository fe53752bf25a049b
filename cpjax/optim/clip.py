"""Global-norm gradient clipping, as a function and as a transformation to chain before LAMB."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.optim.base import Optimizer, PyTree, global_norm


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
