"""Action cross-entropies: hand-derived values at uniform logits, bounds, stability, jit/vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.losses import (
    NUM_ROT_BINS,
    ActionLogits,
    ActionTargets,
    action_loss,
    gaussian_heatmap,
    soft_cross_entropy,
)

B, V, H, W = 2, 3, 16, 16


def _targets(rng):
    uv = rng.uniform(3, 12, size=(B, V, 2)).astype(np.float32)
    return ActionTargets(
        heatmap=gaussian_heatmap(jnp.asarray(uv), H, W),
        rot=jnp.asarray(rng.integers(0, NUM_ROT_BINS, size=(B, 3))),
        gripper=jnp.asarray(rng.integers(0, 2, size=(B,))),
        collision=jnp.asarray(rng.integers(0, 2, size=(B,))),
    )


def _logits(rng, scale=1.0):
    return ActionLogits(
        heatmap=jnp.asarray(scale * rng.normal(size=(B, V, H, W)), jnp.float32),
        rot=jnp.asarray(scale * rng.normal(size=(B, 3, NUM_ROT_BINS)), jnp.float32),
        gripper=jnp.asarray(scale * rng.normal(size=(B, 2)), jnp.float32),
        collision=jnp.asarray(scale * rng.normal(size=(B, 2)), jnp.float32),
    )


def test_gaussian_heatmap():
    # A point at pixel (u=5, v=7): the map sums to 1, peaks there, and is mirror-symmetric about
    # it (pixels (5 +/- 1, 7) equal). Its peak is 1 / sum exp(-d^2 / 4.5) over the 3-sigma disc
    # (~ 1 / (2 pi sigma^2) = 0.0707 for sigma = 1.5). A point 20 px outside gives all zeros.
    hm = gaussian_heatmap(jnp.array([[5.0, 7.0], [-20.0, -20.0]]), H, W)
    np.testing.assert_allclose(float(hm[0].sum()), 1.0, rtol=1e-6)
    assert np.unravel_index(int(jnp.argmax(hm[0])), (H, W)) == (7, 5)
    np.testing.assert_allclose(float(hm[0, 7, 4]), float(hm[0, 7, 6]), rtol=1e-6)
    assert abs(float(hm[0, 7, 5]) - 1 / (2 * math.pi * 1.5**2)) < 0.005
    assert float(hm[1].sum()) == 0.0


def test_uniform_logits_hand_values():
    # Zero logits are uniform distributions, so each cross-entropy is log(#classes) whatever
    # the target: trans = log(16 * 16) = 5.5452, rot_x/y/z = log 72 = 4.2767, gripper =
    # collision = log 2 = 0.6931; total = 5.5452 + 3 * 4.2767 + 2 * 0.6931 = 19.7614.
    targets = _targets(np.random.default_rng(0))
    zeros = ActionLogits(
        jnp.zeros((B, V, H, W)),
        jnp.zeros((B, 3, NUM_ROT_BINS)),
        jnp.zeros((B, 2)),
        jnp.zeros((B, 2)),
    )
    total, m = action_loss(zeros, targets)
    np.testing.assert_allclose(float(m["trans"]), math.log(H * W), rtol=1e-6)
    for k in ("rot_x", "rot_y", "rot_z"):
        np.testing.assert_allclose(float(m[k]), math.log(72), rtol=1e-6)
    for k in ("gripper", "collision"):
        np.testing.assert_allclose(float(m[k]), math.log(2), rtol=1e-6)
    np.testing.assert_allclose(
        float(total), math.log(256) + 3 * math.log(72) + 2 * math.log(2), rtol=1e-6
    )
    assert abs(float(total) - 19.7614) < 1e-3


def test_terms_sum_and_confident_correct_prediction():
    # total is the sum of its terms; logits = 50 * one-hot(label) make every class term
    # log(1 + (K-1) e^-50) ~ 0, and heatmap logits = log(target) make the heatmap CE equal to
    # the target's entropy, its minimum (Gibbs' inequality), which random logits must exceed.
    rng = np.random.default_rng(1)
    targets = _targets(rng)
    total, m = action_loss(_logits(rng), targets)
    np.testing.assert_allclose(float(total), sum(float(m[k]) for k in m if k != "total"), rtol=1e-6)
    q = targets.heatmap.reshape(B, V, -1)
    entropy = float(
        jnp.mean(-jnp.sum(jnp.where(q > 0, q * jnp.log(jnp.where(q > 0, q, 1)), 0), -1))
    )
    good = ActionLogits(
        heatmap=jnp.log(targets.heatmap + 1e-30),
        rot=50.0 * jax.nn.one_hot(targets.rot, NUM_ROT_BINS),
        gripper=50.0 * jax.nn.one_hot(targets.gripper, 2),
        collision=50.0 * jax.nn.one_hot(targets.collision, 2),
    )
    _, mg = action_loss(good, targets)
    np.testing.assert_allclose(float(mg["trans"]), entropy, rtol=1e-4)
    assert float(m["trans"]) > entropy
    for k in ("rot_x", "rot_y", "rot_z", "gripper", "collision"):
        assert float(mg[k]) < 1e-12


def test_large_logits_finite_and_gradients_finite():
    # Logits of 1e30 overflow any naive exp: log-softmax must keep the loss and its gradient
    # finite (the loss itself is then huge but a number).
    rng = np.random.default_rng(2)
    targets = _targets(rng)
    loss, grads = jax.value_and_grad(lambda lg: action_loss(lg, targets)[0])(_logits(rng, 1e30))
    assert np.isfinite(float(loss))
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_zero_target_view_adds_nothing():
    # A view whose target is empty (point far outside it) has CE 0, not NaN.
    logits = jnp.asarray(np.random.default_rng(3).normal(size=(4, 10)), jnp.float32)
    ce = soft_cross_entropy(logits, jnp.zeros((4, 10)))
    assert np.all(np.asarray(ce) == 0.0)


def test_jits_vmaps_and_compiles_once():
    # vmap over an extra axis (e.g. two stages) equals separate calls; a second call with new
    # values of the same shapes reuses the one compiled entry.
    rng = np.random.default_rng(4)
    stacked_l = jax.tree.map(lambda a, b: jnp.stack([a, b]), _logits(rng), _logits(rng))
    stacked_t = jax.tree.map(lambda a, b: jnp.stack([a, b]), _targets(rng), _targets(rng))
    f = jax.jit(jax.vmap(lambda lg, t: action_loss(lg, t)[0]))
    out = f(stacked_l, stacked_t)
    for i in range(2):
        one = action_loss(
            jax.tree.map(lambda x: x[i], stacked_l), jax.tree.map(lambda x: x[i], stacked_t)
        )[0]
        np.testing.assert_allclose(float(out[i]), float(one), rtol=1e-6)
    f(jax.tree.map(lambda x: x * 2, stacked_l), stacked_t)
    assert f._cache_size() == 1
