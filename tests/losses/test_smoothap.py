"""SmoothAP and L_cgc: hand-worked value, range, limits, invariances, monotonicity, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cpjax.losses import cgc_loss, smooth_ap

M, D = 8, 4  # one shape everywhere, so each jitted function compiles once
FEW = settings(max_examples=8, deadline=None)

ap_jit = jax.jit(smooth_ap, static_argnames=("tau", "zeta"))
cgc_jit = jax.jit(cgc_loss, static_argnames=("tau", "zeta"))
ap_grad = jax.jit(jax.grad(lambda q, t, p, v: smooth_ap(q, t, p, v).value, argnums=(0, 1)))


def _sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def _random_case(seed, m=M, scale=1.0, frac_valid=0.8):
    """Random features (scaled), points in a unit cube, a random validity mask."""
    rng = np.random.default_rng(seed)
    q = scale * rng.normal(size=(m, D)).astype(np.float32)
    t = scale * rng.normal(size=(m, D)).astype(np.float32)
    p = rng.uniform(size=(m, 3)).astype(np.float32)
    valid = rng.uniform(size=m) < frac_valid
    valid[0] = True
    return q, t, p, valid


def test_hand_worked_case():
    # Three keypoints, 2-D features, tau = 0.2, zeta = 0.1. Queries are scaled by 3 to check
    # that features are L2-normalised first:
    #   f^p = (1,0), (0,1), (0.8,0.6)      f^q = (1,0), (0,1), (0.6,0.8)
    #   p_1 = (0,0,0), p_2 = (1,0,0), p_3 = (0.05,0,0): 1 and 3 are 0.05 apart (< zeta), so
    #   they are not each other's negatives; every other pair is (distances 1 and 0.95).
    # i=1: f_1^p.f_j^q = 1, 0, 0.6 -> D = 0, -1, (-0.4 excluded); D/tau = -5 on j=2
    #      AP_1 = 1.5 / (1.5 + sigmoid(-5)) = 1.5 / 1.5066929 = 0.9955579
    # i=2: f_2^p.f_j^q = 0, 1, 0.8 -> D = -1, 0, -0.2; D/tau = -5 (j=1), -1 (j=3)
    #      AP_2 = 1.5 / (1.5 + 0.0066929 + 0.2689414) = 0.8447686
    # i=3: f_3^p.f_j^q = 0.8, 0.6, 0.96 -> D = (-0.16 excluded), -0.36, 0; D/tau = -1.8 on j=2
    #      AP_3 = 1.5 / (1.5 + sigmoid(-1.8)) = 1.5 / 1.6418511 = 0.9136030
    # SmoothAP = (0.9955579 + 0.8447686 + 0.9136030) / 3 = 0.9179765
    q = jnp.array([[3.0, 0.0], [0.0, 3.0], [2.4, 1.8]])
    t = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    p = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    res = smooth_ap(q, t, p, jnp.ones(3, bool), tau=0.2, zeta=0.1)
    expected = (
        1.5 / (1.5 + _sigmoid(-5))
        + 1.5 / (1.5 + _sigmoid(-5) + _sigmoid(-1))
        + 1.5 / (1.5 + _sigmoid(-1.8))
    ) / 3
    assert abs(expected - 0.9179765) < 1e-6  # the comment's arithmetic
    np.testing.assert_allclose(float(res.value), expected, rtol=1e-6)
    assert bool(res.has_valid)


@FEW
@given(seed=st.integers(0, 2**31 - 1), log_scale=st.floats(-6, 30))
def test_range_zero_one(seed, log_scale):
    # AP_i = 1.5 / (1.5 + sum of sigmoids >= 0): always > 0 (the sum is < M) and <= 1, for
    # feature scales from 1e-6 to 1e30 (normalisation must not overflow or underflow).
    q, t, p, valid = _random_case(seed, scale=10.0**log_scale)
    res = ap_jit(q, t, p, valid)
    v = float(res.value)
    assert np.isfinite(v) and 0.0 < v <= 1.0
    assert v >= 1.5 / (1.5 + M - 1) - 1e-6  # the worst case: every negative G = 1


def test_tends_to_one_when_positive_outranks_far():
    # Identical orthonormal features in both views: D_ij = 0 - 1 = -1 for every j != i, so
    # G = sigmoid(-1 / 0.01) = e^-100 ~ 4e-44 and AP_i = 1.5 / (1.5 + 7 e^-100) = 1 - O(1e-43).
    f = jnp.eye(M, D * 2)
    p = jnp.arange(M, dtype=jnp.float32)[:, None] * jnp.ones(3)  # all > zeta apart
    v = float(smooth_ap(f, f, p, jnp.ones(M, bool)).value)
    assert v > 1 - 1e-6
    # And the other limit: if every target is the same vector, D_ij = 0 and G = 1/2 for all
    # 7 negatives: AP = 1.5 / (1.5 + 3.5) = 0.3 exactly.
    same = jnp.ones((M, D * 2))
    np.testing.assert_allclose(
        float(smooth_ap(f, same, p, jnp.ones(M, bool)).value), 0.3, rtol=1e-6
    )


@FEW
@given(seed=st.integers(0, 2**31 - 1))
def test_permutation_and_invalid_padding_invariance(seed):
    # The mean over valid i and the sums over negatives j are sums over sets: relabelling the
    # keypoints permutes the terms, and an invalid keypoint is neither a query nor a negative,
    # so padding with invalid ones (arbitrary features, anywhere) changes nothing.
    q, t, p, valid = _random_case(seed, m=M // 2, frac_valid=1.0)
    base = float(ap_jit(q, t, p, valid, tau=0.3).value)
    rng = np.random.default_rng(seed + 1)
    extra = M - M // 2
    q2 = np.concatenate([q, rng.normal(size=(extra, D))]).astype(np.float32)
    t2 = np.concatenate([t, rng.normal(size=(extra, D))]).astype(np.float32)
    p2 = np.concatenate([p, rng.uniform(size=(extra, 3))]).astype(np.float32)
    v2 = np.concatenate([valid, np.zeros(extra, bool)])
    perm = rng.permutation(M)
    padded = float(ap_jit(q2[perm], t2[perm], p2[perm], v2[perm], tau=0.3).value)
    np.testing.assert_allclose(padded, base, rtol=1e-5)


def test_falls_as_a_negative_grows_more_similar():
    # Turn target 1 from e1 toward query 0 (e0): t_1 = (e1 + a e0) / sqrt(1 + a^2). Then
    # D_01 = a / sqrt(1 + a^2) - 1 rises from -1 toward 0, so G(D_01) rises and AP_0 falls.
    # (AP_1 falls too, its own match f_1^p . t_1 = 1 / sqrt(1 + a^2) weakening; every other
    # AP_i is unchanged, since t_1 . e_i = 0.) So the mean must fall strictly at each step;
    # tau = 0.1 keeps the sigmoid from saturating so every step is visible.
    f = jnp.eye(M, D * 2)
    p = jnp.arange(M, dtype=jnp.float32)[:, None] * jnp.ones(3)
    valid = jnp.ones(M, bool)
    values = []
    for a in np.linspace(0.0, 3.0, 7):
        t = f.at[1].set(f[1] + a * f[0])
        values.append(float(smooth_ap(f, t, p, valid, tau=0.1).value))
    assert np.all(np.diff(values) < 0), values


@FEW
@given(seed=st.integers(0, 2**31 - 1), log_scale=st.floats(-6, 20))
def test_gradients_finite(seed, log_scale):
    # The loss must be trainable from any state: zero features (normalize maps 0 -> 0), huge
    # ones, and an all-invalid case (value 0, flag False) all give finite gradients.
    q, t, p, valid = _random_case(seed, scale=10.0**log_scale)
    q[1] = 0.0
    for v in (valid, np.zeros(M, bool)):
        ga, gb = ap_grad(q, t, p, v)
        assert np.all(np.isfinite(ga)) and np.all(np.isfinite(gb))


def test_no_valid_keypoint_gives_zero_with_flag():
    # Nothing to rank: the value is 0 and the flag False, for SmoothAP and for L_cgc (a loss
    # of 0 adds no gradient, rather than a spurious 1).
    q, t, p, _ = _random_case(0)
    res = smooth_ap(q, t, p, np.zeros(M, bool))
    assert float(res.value) == 0.0 and not bool(res.has_valid)
    feats = np.stack([q, t, q])
    loss = cgc_loss(feats, p, np.zeros((3, M), bool))
    assert float(loss.value) == 0.0 and not bool(loss.has_valid)


def test_cgc_cyclic_pairing_n3():
    # N = 3: L_cgc = 1 - (AP(0->1) + AP(1->2) + AP(2->0)) / 3. SmoothAP is not symmetric
    # (D_ij uses f_j^q . f_i^p - f_i^q . f_i^p), so the reversed loop 0->2->1->0 gives a
    # different number: the test fails if the pairing or its direction is wrong.
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(3, M, D)).astype(np.float32)
    p = rng.uniform(size=(M, 3)).astype(np.float32)
    valid = rng.uniform(size=(3, M)) < 0.8
    valid[:, 0] = True

    def ap(a, b):
        return float(smooth_ap(feats[a], feats[b], p, valid[a] & valid[b], tau=0.3).value)

    forward = 1 - (ap(0, 1) + ap(1, 2) + ap(2, 0)) / 3
    reverse = 1 - (ap(0, 2) + ap(2, 1) + ap(1, 0)) / 3
    got = float(cgc_jit(feats, p, valid, tau=0.3).value)
    np.testing.assert_allclose(got, forward, rtol=1e-5)
    assert abs(forward - reverse) > 1e-3


def test_cgc_skips_pairs_without_keypoints():
    # View 2 sees nothing: pairs 1->2 and 2->0 are empty and leave the mean, so the loss is
    # 1 - AP(0->1) rather than 1 - AP(0->1) / 3.
    rng = np.random.default_rng(4)
    feats = rng.normal(size=(3, M, D)).astype(np.float32)
    p = rng.uniform(size=(M, 3)).astype(np.float32)
    valid = np.ones((3, M), bool)
    valid[2] = False
    expected = 1 - float(smooth_ap(feats[0], feats[1], p, valid[0]).value)
    np.testing.assert_allclose(float(cgc_jit(feats, p, valid).value), expected, rtol=1e-6)


def test_jits_vmaps_and_compiles_once():
    # A batch of 2 scenes through vmap equals two single calls; a second call with new values
    # of the same shapes must hit the jit cache (one compiled entry).
    rng = np.random.default_rng(5)
    feats = rng.normal(size=(2, 3, M, D)).astype(np.float32)
    p = rng.uniform(size=(2, M, 3)).astype(np.float32)
    valid = rng.uniform(size=(2, 3, M)) < 0.9
    batched = jax.jit(jax.vmap(cgc_loss))
    out = batched(feats, p, valid)
    for b in range(2):
        np.testing.assert_allclose(
            out.value[b], cgc_loss(feats[b], p[b], valid[b]).value, rtol=1e-6
        )
    batched(feats + 1.0, p, ~valid)
    assert batched._cache_size() == 1
