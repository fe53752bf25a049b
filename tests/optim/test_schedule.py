"""Warm-up + cosine schedule at its landmarks, and global-norm clipping."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.optim import clip_grads_by_global_norm, global_norm, warmup_cosine


def test_warmup_cosine_landmarks():
    # The paper's schedule shape: peak 5.44e-3, 2000 warm-up steps, 32.5K steps, floor 1e-5.
    # Warm-up is linear: lr(1000) = peak / 2. Halfway through the decay the cosine term is
    # (1 + cos(pi/2)) / 2 = 1/2, so lr = floor + (peak - floor) / 2. Past the end it stays at
    # the floor.
    peak, floor = 5.44e-3, 1e-5
    lr = jax.jit(warmup_cosine(peak, 2000, 32500, floor=floor))
    np.testing.assert_allclose(float(lr(0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(float(lr(1000)), peak / 2, rtol=1e-6)
    np.testing.assert_allclose(float(lr(2000)), peak, rtol=1e-6)
    np.testing.assert_allclose(float(lr(2000 + 15250)), floor + (peak - floor) / 2, rtol=1e-5)
    np.testing.assert_allclose(float(lr(32500)), floor, rtol=1e-5)
    np.testing.assert_allclose(float(lr(40000)), floor, rtol=1e-5)
    # Rising through warm-up, falling after: monotone on both sides of the peak.
    steps = jnp.arange(0, 32500, 250)
    values = np.asarray(jax.vmap(lr)(steps))
    up, down = values[steps <= 2000], values[steps >= 2000]
    assert np.all(np.diff(up) > 0) and np.all(np.diff(down) <= 0)
    # A quarter into the decay: floor + (peak - floor) (1 + cos(pi/4)) / 2.
    q = 2000 + 30500 // 4
    np.testing.assert_allclose(
        float(lr(q)), floor + (peak - floor) * (1 + math.cos(math.pi / 4)) / 2, rtol=1e-4
    )


def test_clip_by_global_norm():
    # grads with global norm sqrt(3^2 + 4^2 + 12^2) = 13: clipping to 6.5 halves every leaf;
    # clipping to 100 leaves them as they are; all-zero grads stay zero (no 0/0).
    grads = {"a": jnp.array([3.0, 4.0]), "b": jnp.array([[12.0]])}
    np.testing.assert_allclose(float(global_norm(grads)), 13.0, rtol=1e-7)
    clipped, norm = jax.jit(clip_grads_by_global_norm, static_argnums=1)(grads, 6.5)
    np.testing.assert_allclose(float(norm), 13.0, rtol=1e-7)
    np.testing.assert_allclose(clipped["a"], [1.5, 2.0], rtol=1e-6)
    np.testing.assert_allclose(clipped["b"], [[6.0]], rtol=1e-6)
    same, _ = clip_grads_by_global_norm(grads, 100.0)
    np.testing.assert_array_equal(same["a"], grads["a"])
    zeros, n0 = clip_grads_by_global_norm(jax.tree.map(jnp.zeros_like, grads), 1.0)
    assert float(n0) == 0.0 and all(np.all(np.asarray(z) == 0) for z in jax.tree.leaves(zeros))
