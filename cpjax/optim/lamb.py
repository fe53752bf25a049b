"""LAMB (You et al., 2020) with 32-bit or block-wise 8-bit moments, in optax's init/update shape.

One step, per leaf w with gradient g, at step t = count + 1 (the LAMB paper's Algorithm 2):

    m = b1 m + (1 - b1) g             v = b2 v + (1 - b2) g^2
    r = (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)
    u = r + weight_decay * w          (decoupled decay, only where mask is true)
    trust = ||w|| / ||u||             (1 where either norm is 0: new zero-init leaves still move)
    update = -lr(count) * trust * u

The trust ratio is per tensor (per leaf): every leaf moves by lr * ||w|| whatever its gradient
scale, which is what lets LAMB take large-batch learning rates. A leaf that stacks L layers'
weights along its first axis (blocks scanned with `lax.scan`) can be marked `stacked`: its
norms are then taken per slice `w[l]`, so each layer keeps its own trust ratio, as unstacked.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.optim.base import Optimizer, PyTree, apply_updates
from cpjax.optim.quant import (
    SIGNED_CODE,
    UNSIGNED_CODE,
    CodeMap,
    Quantized,
    dequantize_blockwise,
    quantize_blockwise,
    zeros_quantized,
)

__all__ = ["LambState", "Optimizer", "apply_updates", "lamb", "lamb_8bit"]

Schedule = Callable[[jax.Array], jax.Array]
ScalarOrSchedule = Union[float, Schedule]
Mask = Union[None, PyTree, Callable[[PyTree], PyTree]]


class LambState(NamedTuple):
    """LAMB's state. mu/nu have the params' tree structure; in `lamb_8bit` a large leaf's
    moment is a `Quantized(codes, absmax)` instead of a float32 array."""

    count: jax.Array  # int32 [], updates applied so far
    mu: PyTree  # first moment
    nu: PyTree  # second moment


class _Store(NamedTuple):
    """How one leaf's moment is kept: zeros(shape), decode(stored, shape), encode(x)."""

    zeros: Callable[[tuple[int, ...]], Any]
    decode: Callable[[Any, tuple[int, ...]], jax.Array]
    encode: Callable[[jax.Array], Any]


_F32 = _Store(
    zeros=lambda shape: jnp.zeros(shape, jnp.float32),
    decode=lambda s, shape: s,
    encode=lambda x: x,
)


def _q8(code: CodeMap, block_size: int) -> _Store:
    return _Store(
        zeros=lambda shape: zeros_quantized(shape, code, block_size),
        decode=lambda s, shape: dequantize_blockwise(s, code, shape),
        encode=lambda x: quantize_blockwise(x, code, block_size),
    )


def _resolve_mask(mask: Mask, params: PyTree, treedef) -> list:
    """Per-leaf decay flags (Python bools or bool arrays) in the params' leaf order."""
    if mask is None:
        return [True] * treedef.num_leaves
    if callable(mask):
        mask = mask(params)
    return treedef.flatten_up_to(mask)


def _lr_at(learning_rate: ScalarOrSchedule, count: jax.Array) -> jax.Array:
    return jnp.asarray(
        learning_rate(count) if callable(learning_rate) else learning_rate, jnp.float32
    )


def _make_lamb(
    learning_rate: ScalarOrSchedule,
    b1: float,
    b2: float,
    eps: float,
    weight_decay: float,
    mask: Mask,
    stores: Callable[[tuple[int, ...]], tuple[_Store, _Store]],
    stacked: Mask = None,
) -> Optimizer:
    """LAMB with each leaf's (mu, nu) storage chosen statically from its shape by `stores`."""

    def init(params: PyTree) -> LambState:
        leaves, treedef = jax.tree.flatten(params)
        mu, nu = [], []
        for w in leaves:
            s_mu, s_nu = stores(w.shape)
            mu.append(s_mu.zeros(w.shape))
            nu.append(s_nu.zeros(w.shape))
        return LambState(
            count=jnp.zeros((), jnp.int32),
            mu=treedef.unflatten(mu),
            nu=treedef.unflatten(nu),
        )

    def update(grads: PyTree, state: LambState, params: PyTree) -> tuple[PyTree, LambState]:
        if params is None:
            raise ValueError("lamb needs params: its trust ratio and weight decay read them")
        leaves, treedef = jax.tree.flatten(params)
        g_leaves = treedef.flatten_up_to(grads)
        mu_leaves = treedef.flatten_up_to(state.mu)
        nu_leaves = treedef.flatten_up_to(state.nu)
        decay = _resolve_mask(mask, params, treedef)
        per_layer = [False] * len(leaves) if stacked is None else _resolve_mask(stacked, params, treedef)

        t = (state.count + 1).astype(jnp.float32)
        corr1 = 1.0 - jnp.power(jnp.float32(b1), t)  # bias corrections, > 0 from t = 1
        corr2 = 1.0 - jnp.power(jnp.float32(b2), t)
        lr = _lr_at(learning_rate, state.count)

        updates, new_mu, new_nu = [], [], []
        for w, g, mu_s, nu_s, dec, lay in zip(leaves, g_leaves, mu_leaves, nu_leaves, decay, per_layer):
            s_mu, s_nu = stores(w.shape)
            w32, g32 = w.astype(jnp.float32), g.astype(jnp.float32)
            m = b1 * s_mu.decode(mu_s, w.shape) + (1.0 - b1) * g32
            v = b2 * s_nu.decode(nu_s, w.shape) + (1.0 - b2) * jnp.square(g32)
            u = (m / corr1) / (jnp.sqrt(v / corr2) + eps)
            if weight_decay != 0.0:
                u = u + weight_decay * jnp.asarray(dec, jnp.float32) * w32
            axes = tuple(range(1, w.ndim)) if (lay and w.ndim > 1) else None  # static per leaf
            w_norm = jnp.sqrt(jnp.sum(jnp.square(w32), axis=axes, keepdims=axes is not None))
            u_norm = jnp.sqrt(jnp.sum(jnp.square(u), axis=axes, keepdims=axes is not None))
            ok = (w_norm > 0) & (u_norm > 0)
            trust = jnp.where(ok, w_norm / jnp.where(ok, u_norm, 1.0), 1.0)
            updates.append((-lr * trust * u).astype(w.dtype))
            new_mu.append(s_mu.encode(m))
            new_nu.append(s_nu.encode(v))

        new_state = LambState(
            count=state.count + 1,
            mu=treedef.unflatten(new_mu),
            nu=treedef.unflatten(new_nu),
        )
        return treedef.unflatten(updates), new_state

    return Optimizer(init, update)


def lamb(
    learning_rate: ScalarOrSchedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-6,
    weight_decay: float = 0.0,
    mask: Mask = None,
    stacked: Mask = None,
) -> Optimizer:
    """LAMB with float32 moments.

    learning_rate: a float, or a function of the step count (int32 [], the number of updates
        already applied: 0 on the first update) returning a scalar.
    mask: which leaves get weight decay: None (all), a tree of bools with the params'
        structure, or a function params -> such a tree. The trust ratio applies to every leaf.
    Returns Optimizer(init, update) with update(grads, state, params) -> (updates, state);
    add the updates with `apply_updates`. Updates have each param's dtype.
    """
    return _make_lamb(learning_rate, b1, b2, eps, weight_decay, mask, lambda shape: (_F32, _F32), stacked)


def lamb_8bit(
    learning_rate: ScalarOrSchedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-6,
    weight_decay: float = 0.0,
    mask: Mask = None,
    block_size: int = 256,
    min_8bit_size: int = 4096,
    stacked: Mask = None,
) -> Optimizer:
    """LAMB whose moments are stored in 8 bits, block-wise (`cpjax.optim.quant`).

    Same arguments and numbers as `lamb`, except that a leaf with at least `min_8bit_size`
    elements keeps mu with the signed dynamic code map and nu with the unsigned one, in blocks
    of `block_size` elements with a float32 absmax each: ~1.016 bytes an element a moment
    instead of 4. Smaller leaves (biases, norms), where 8 bits save little and cost precision,
    stay float32. Each step dequantises, updates in float32, computes the update from the
    float32 moments, and requantises.
    """
    q_mu, q_nu = _q8(SIGNED_CODE, block_size), _q8(UNSIGNED_CODE, block_size)

    def stores(shape: tuple[int, ...]) -> tuple[_Store, _Store]:
        if int(np.prod(shape, dtype=np.int64)) >= min_8bit_size:
            return q_mu, q_nu
        return _F32, _F32

    return _make_lamb(learning_rate, b1, b2, eps, weight_decay, mask, stores, stacked)


def is_quantized(x: Any) -> bool:
    """True for a moment stored in 8 bits (a `Quantized` node), for tree.map's is_leaf."""
    return isinstance(x, Quantized)
