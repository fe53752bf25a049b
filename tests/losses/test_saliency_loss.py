"""Saliency KL (GLC's form): zero at a match, the log(HW) normaliser, direction, stability."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cpjax.losses import saliency_kl

B, T, H, W = 2, 3, 8, 8
kl_jit = jax.jit(saliency_kl)


def _positive_maps(rng):
    return jax.nn.softmax(jnp.asarray(rng.normal(size=(B, T, H * W)), jnp.float32), -1).reshape(
        B, T, H, W
    )


def test_zero_when_prediction_matches_target():
    # logits = log Q (any additive constant) gives P = Q, so KL(P || Q) = 0 (to float error).
    q = _positive_maps(np.random.default_rng(0))
    assert abs(float(kl_jit(jnp.log(q) + 3.0, q))) < 1e-6


def test_normaliser_is_log_hw():
    # One frame, a one-hot prediction (logit 1e4 on one pixel) against a uniform target:
    # KL = sum P log(P / Q) = 1 * log(1 / (1/64)) = log 64, over T log(HW) = 1 * log 64 -> 1.
    # And a uniform prediction against a uniform target is 0.
    logits = jnp.zeros((1, H, W)).at[0, 2, 3].set(1e4)
    np.testing.assert_allclose(float(saliency_kl(logits, jnp.ones((1, H, W)))), 1.0, rtol=1e-5)
    assert abs(float(saliency_kl(jnp.zeros((1, H, W)), jnp.ones((1, H, W))))) < 1e-7


def test_direction_is_pred_from_target():
    # KL is asymmetric; compare with NumPy's sum P log(P/Q) (P = prediction) and check that the
    # other direction is a different number, so the test pins the direction down.
    rng = np.random.default_rng(1)
    p_logits = jnp.asarray(2.0 * rng.normal(size=(B, T, H, W)), jnp.float32)
    q = _positive_maps(rng)
    p = np.asarray(jax.nn.softmax(p_logits.reshape(B, T, -1), -1))
    qn = np.asarray(q).reshape(B, T, -1)
    kl_pq = np.mean(
        np.sum(p * (np.log(p) - np.log(qn + 1e-10)), axis=(-1, -2)) / (T * math.log(H * W))
    )
    kl_qp = np.mean(np.sum(qn * (np.log(qn) - np.log(p)), axis=(-1, -2)) / (T * math.log(H * W)))
    got = float(kl_jit(p_logits, q))
    np.testing.assert_allclose(got, kl_pq, rtol=1e-4)
    assert abs(kl_pq - kl_qp) > 1e-2


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1), log_scale=st.floats(-3, 30), target_scale=st.floats(1e-3, 1e3)
)
def test_nonnegative_finite_and_target_scale_free(seed, log_scale, target_scale):
    # KL >= 0 (Gibbs; the 1e-10 floor only adds), finite for logits up to 1e30 thanks to
    # log-softmax, and the target's scale does not matter since each frame is normalised.
    rng = np.random.default_rng(seed)
    logits = jnp.asarray(10.0**log_scale * rng.normal(size=(B, T, H, W)), jnp.float32)
    q = jnp.asarray(rng.uniform(size=(B, T, H, W)), jnp.float32)
    a, b = float(kl_jit(logits, q)), float(kl_jit(logits, target_scale * q))
    assert np.isfinite(a) and a >= -1e-6
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    g = jax.grad(saliency_kl)(logits, q)
    assert np.all(np.isfinite(g))


def test_empty_target_frame_scores_against_uniform():
    # An all-zero target frame is GLC's "no target" case: KL(P || uniform). With a one-hot P
    # that is log(HW), i.e. 1 after normalisation, not the ~23 nats that a 1e-10 floor would
    # give, and not NaN.
    logits = jnp.zeros((1, H, W)).at[0, 0, 0].set(1e4)
    np.testing.assert_allclose(float(saliency_kl(logits, jnp.zeros((1, H, W)))), 1.0, rtol=1e-5)


def test_jits_vmaps_and_compiles_once():
    # vmap over an outer axis equals separate calls; one compiled entry after two calls.
    rng = np.random.default_rng(2)
    logits = jnp.asarray(rng.normal(size=(2, B, T, H, W)), jnp.float32)
    q = jnp.stack([_positive_maps(rng), _positive_maps(rng)])
    f = jax.jit(jax.vmap(saliency_kl))
    out = f(logits, q)
    for i in range(2):
        np.testing.assert_allclose(float(out[i]), float(saliency_kl(logits[i], q[i])), rtol=1e-6)
    f(logits * 2, q)
    assert f._cache_size() == 1
