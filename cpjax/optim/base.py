"""The optimizer interface (optax's init/update shape, written here) and tree helpers.

A transformation is `Optimizer(init, update)`: `init(params) -> state` and
`update(grads, state, params) -> (updates, state)`. Updates are what gets *added* to the
params (`apply_updates`), so a descent step is already negated. Transformations compose with
`chain`, e.g. `chain(clip_by_global_norm(1.0), lamb(schedule))`.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


class Optimizer(NamedTuple):
    """A gradient transformation: a pair of pure functions.

    init:   params -> state
    update: (grads, state, params) -> (updates, new_state); `params` may be None for
            transformations that do not read them.
    """

    init: Callable[[PyTree], PyTree]
    update: Callable[[PyTree, PyTree, PyTree], tuple[PyTree, PyTree]]


def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """params + updates, leaf by leaf, keeping each param's dtype (bf16 params stay bf16)."""
    return jax.tree.map(lambda p, u: (p + u).astype(p.dtype), params, updates)


def chain(*transforms: Optimizer) -> Optimizer:
    """Apply transformations in order; the state is the tuple of their states."""

    def init(params: PyTree) -> tuple:
        return tuple(t.init(params) for t in transforms)

    def update(grads: PyTree, state: tuple, params: PyTree = None) -> tuple[PyTree, tuple]:
        new_state = []
        for t, s in zip(transforms, state):
            grads, s = t.update(grads, s, params)
            new_state.append(s)
        return grads, tuple(new_state)

    return Optimizer(init, update)


def global_norm(tree: PyTree) -> jax.Array:
    """sqrt of the sum of squares over every leaf, accumulated in float32. Shape []."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def tree_bytes(tree: PyTree) -> int:
    """Total bytes of the array leaves of a tree (static; for memory reports)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def all_finite(tree) -> jax.Array:
    """bool []: every floating leaf of `tree` is finite. Integer leaves (the step, LAMB's count,
    8-bit moments' uint8 codes) hold no inf or nan and are skipped; a quantised moment's float32
    absmax is checked, and carries any inf or nan of the moment it scales. One `jnp.all` over
    one `isfinite(...).all()` a leaf."""
    flags = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.bool_(True)
