"""Action cross-entropies and their Gaussian targets.

Worked examples first (hand-derived values at uniform logits, a confident correct prediction,
empty views, jit/vmap), then hypothesis properties that must hold for any input: Gibbs'
inequality, shift invariance, the target map's mass and peak, the gradients' direction and
form, descent, and finiteness at extreme logits. Shapes are fixed per strategy and every
function is jitted once at module level, so examples reuse compiled programs.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cpjax.losses import (
    NUM_ROT_BINS,
    ActionLogits,
    ActionTargets,
    action_loss,
    class_cross_entropy,
    gaussian_heatmap,
    soft_cross_entropy,
)

B, V, H, W = 2, 3, 16, 16
PROPS = settings(max_examples=50, deadline=None)


def _targets(rng, lo=3.0, hi=12.0):
    uv = rng.uniform(lo, hi, size=(B, V, 2)).astype(np.float32)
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


def test_confident_correct_prediction():
    # Through action_loss on real Gaussian targets: logits = 50 * one-hot(label) make every
    # class term log(1 + (K-1) e^-50) ~ 0, and heatmap logits = log(target) make the heatmap
    # CE equal to the target's entropy, its minimum (Gibbs' inequality), which random logits
    # must exceed. (The properties below check both bounds on arbitrary inputs.)
    rng = np.random.default_rng(1)
    targets = _targets(rng)
    _, m = action_loss(_logits(rng), targets)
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


# --- properties -------------------------------------------------------------------------------

K = 12  # classes of the vector-level cross-entropy properties
soft_jit = jax.jit(soft_cross_entropy)
class_jit = jax.jit(class_cross_entropy)
soft_grad = jax.jit(jax.grad(soft_cross_entropy))
class_grad = jax.jit(jax.grad(class_cross_entropy))
heatmap_jit = jax.jit(gaussian_heatmap, static_argnames=("height", "width"))
loss_jit = jax.jit(action_loss)
loss_value_and_grad = jax.jit(jax.value_and_grad(lambda lg, t: action_loss(lg, t)[0]))


def _f32(lo, hi):
    return st.floats(float(np.float32(lo)), float(np.float32(hi)), width=32, allow_subnormal=False)


logits_st = hnp.arrays(np.float32, K, elements=_f32(-30.0, 30.0))
# Non-negative, unnormalised targets: exact zeros mixed with values over six decades.
target_st = hnp.arrays(np.float32, K, elements=st.one_of(st.just(0.0), _f32(1e-3, 1e3)))
# Logits on a 2^-6 grid in [-16, 16] and integer shifts below 2^17: logits + shift needs at
# most 23 significant bits, so float32 holds it exactly and a shift test measures the loss,
# not the rounding of its input (a shift of 1e4 on arbitrary floats moves each one by up to
# half an ulp, 5e-4, and the loss with it).
grid_logits_st = hnp.arrays(
    np.float32, K, elements=st.integers(-1024, 1024).map(lambda i: i / 64.0)
)
shift_st = st.integers(-100_000, 100_000)
SPREAD = np.arange(K, dtype=np.float32) * 2.75 - 16.0  # on the grid: -16, -13.25, ..., 14.25


def _normalised(target):
    t = np.asarray(target, np.float64)
    return t / t.sum() if t.sum() > 0 else t


def _entropy(target):
    q = _normalised(target)
    q = q[q > 0]
    return float(-(q * np.log(q)).sum())


def _log_softmax64(logits):
    x = np.asarray(logits, np.float64)
    x = x - x.max()
    return x - np.log(np.exp(x).sum())


@PROPS
@given(logits=logits_st, target=target_st)
def test_soft_ce_at_least_target_entropy(logits, target):
    # Gibbs' inequality: -sum q log p >= -sum q log q for distributions p, q, as the gap is
    # KL(q || p) >= 0. The target is normalised to q first (an all-zero one gives 0 = H).
    # The value is also the float64 definition, so the bound is checked on the real loss.
    ce = float(soft_jit(logits, target))
    tol = 1e-5 * (1.0 + abs(ce))
    assert ce >= _entropy(target) - tol
    np.testing.assert_allclose(ce, -(_normalised(target) * _log_softmax64(logits)).sum(), atol=tol)


@PROPS
@given(target=target_st.filter(lambda t: t.sum() > 0))
def test_soft_ce_equals_entropy_at_log_target(target):
    # Equality in Gibbs' inequality: logits = log t on the target's support make softmax = q
    # (log t and log q differ by the constant log sum t), so the loss is q's entropy.
    # Off the support the logit is -1e30, a probability of exactly 0 in float32 (log 0 = -inf
    # itself gives NaN, as the sum then forms 0 * -inf).
    logits = np.where(target > 0, np.log(np.where(target > 0, target, 1.0)), -1e30)
    ce = float(soft_jit(logits.astype(np.float32), target))
    h = _entropy(target)
    np.testing.assert_allclose(ce, h, atol=1e-5 * (1.0 + h))


@PROPS
@given(logits=grid_logits_st, target=target_st, shift=shift_st)
@example(logits=SPREAD, target=np.ones(K, np.float32), shift=10_000)
@example(logits=SPREAD, target=np.ones(K, np.float32), shift=-10_000)
def test_soft_ce_invariant_to_logit_shift(logits, target, shift):
    # softmax(x + c) = softmax(x): e^c cancels between numerator and normaliser, and the
    # stable form subtracts the max first, so a large c must not overflow either.
    shifted = (logits.astype(np.float64) + shift).astype(np.float32)
    assert np.array_equal(shifted.astype(np.float64) - shift, logits)  # the shift is exact
    ce, ce_shifted = float(soft_jit(logits, target)), float(soft_jit(shifted, target))
    assert np.isfinite(ce_shifted)
    np.testing.assert_allclose(ce_shifted, ce, rtol=1e-6, atol=1e-6)


@PROPS
@given(logits=grid_logits_st, label=st.integers(0, K - 1), shift=shift_st)
@example(logits=SPREAD, label=0, shift=10_000)
@example(logits=SPREAD, label=0, shift=-10_000)
def test_class_ce_invariant_to_logit_shift(logits, label, shift):
    # As for the soft cross-entropy: -log softmax(x + c)[y] = -log softmax(x)[y].
    shifted = (logits.astype(np.float64) + shift).astype(np.float32)
    assert np.array_equal(shifted.astype(np.float64) - shift, logits)
    ce, ce_shifted = float(class_jit(logits, label)), float(class_jit(shifted, label))
    assert np.isfinite(ce_shifted)
    np.testing.assert_allclose(ce_shifted, ce, rtol=1e-6, atol=1e-6)


# Image sizes for the heatmap properties: one compile each (degenerate, thin, odd, square, larger).
SIZES = [(1, 1), (1, 9), (7, 1), (5, 3), (16, 16), (13, 29), (48, 64)]
sigma_st = st.floats(0.5, 4.0)
cutoff_st = st.floats(1.5, 4.0)  # cutoff * sigma >= 0.75 > sqrt(0.5): see the inside test


def _pixel_d2(uv, h, w):
    """Squared float64 distances [H, W] from a float32 point to every pixel centre."""
    u, v = np.asarray(uv, np.float64)
    return (np.arange(h)[:, None] - v) ** 2 + (np.arange(w)[None, :] - u) ** 2


@PROPS
@given(
    size=st.sampled_from(SIZES),
    fu=st.floats(0, 1),
    fv=st.floats(0, 1),
    sigma=sigma_st,
    cutoff=cutoff_st,
)
def test_heatmap_inside_point_sums_to_one_and_peaks_at_nearest_pixel(size, fu, fv, sigma, cutoff):
    # A point anywhere on the image (pixel footprints [-0.5, W - 0.5] x [-0.5, H - 0.5]) is
    # within sqrt(0.5) px of a pixel centre, inside the cut-off disc, so the map has mass and
    # is normalised to 1. The Gaussian falls with distance, so its largest value is at the
    # nearest pixel (ties between equidistant pixels may go either way: compare distances).
    h, w = size
    uv = np.array([-0.5 + fu * w, -0.5 + fv * h], np.float32)
    hm = np.asarray(heatmap_jit(uv, height=h, width=w, sigma=sigma, cutoff=cutoff))
    assert hm.shape == (h, w) and hm.dtype == np.float32
    assert np.all(hm >= 0)
    np.testing.assert_allclose(hm.sum(), 1.0, rtol=1e-5)
    d2 = _pixel_d2(uv, h, w)
    assert d2[np.unravel_index(np.argmax(hm), hm.shape)] <= d2.min() + 1e-4


@PROPS
@given(
    size=st.sampled_from(SIZES),
    fu=st.floats(0, 1),
    fv=st.floats(0, 1),
    sigma=sigma_st,
    cutoff=cutoff_st,
)
def test_heatmap_zero_beyond_cutoff(size, fu, fv, sigma, cutoff):
    # Pixels farther than cutoff * sigma from the point carry no mass, so a point farther than
    # that from every pixel centre (off the image by more than the cut-off) gives all zeros,
    # and one nearer than that to some centre gives a map summing to 1, peaked at the nearest.
    # Points range over the pixel centres' box grown by twice the cut-off radius on every
    # side, so both cases come up; a band of 1e-3 around the cut-off is left to rounding.
    h, w = size
    r = cutoff * sigma
    uv = np.array([-2 * r + fu * (w - 1 + 4 * r), -2 * r + fv * (h - 1 + 4 * r)], np.float32)
    hm = np.asarray(heatmap_jit(uv, height=h, width=w, sigma=sigma, cutoff=cutoff))
    assert np.all(hm >= 0)
    d2 = _pixel_d2(uv, h, w)
    if d2.min() > (r * (1 + 1e-3)) ** 2:
        assert np.all(hm == 0.0)
    elif d2.min() < (r * (1 - 1e-3)) ** 2:
        np.testing.assert_allclose(hm.sum(), 1.0, rtol=1e-5)
        assert d2[np.unravel_index(np.argmax(hm), hm.shape)] <= d2.min() + 1e-4


@PROPS
@given(size=st.sampled_from(SIZES), u=_f32(-1e30, 1e30), v=_f32(-1e30, 1e30), sigma=sigma_st)
@example(size=(16, 16), u=1e30, v=-1e30, sigma=1.5)
def test_heatmap_nonnegative_and_finite_for_any_point(size, u, v, sigma):
    # A target is a distribution (or nothing): every value is in [0, 1], even for points so
    # far away that their squared distance overflows float32 to inf (exp(-inf) = 0).
    h, w = size
    hm = np.asarray(heatmap_jit(np.array([u, v], np.float32), height=h, width=w, sigma=sigma))
    assert np.all(np.isfinite(hm)) and np.all(hm >= 0) and np.all(hm <= 1)
    assert hm.sum() == 0.0 or abs(hm.sum() - 1.0) < 1e-5


def _logits_and_label(k):
    return st.tuples(hnp.arrays(np.float32, k, elements=_f32(-5.0, 5.0)), st.integers(0, k - 1))


@PROPS
@given(case=st.sampled_from([2, K, NUM_ROT_BINS]).flatmap(_logits_and_label))
def test_class_ce_gradient_raises_the_label_logit(case):
    # d/dx_k -log softmax(x)_y = softmax(x)_k - [k = y]: negative at the label (descent raises
    # its logit) unless p_y = 1, non-negative elsewhere, and summing to 1 - 1 = 0 (a shift of
    # every logit changes nothing). Logits in [-5, 5] keep p_y <= 1 - 4e-5, clear of float32's
    # 1 - 6e-8: past a margin of ~17 nats p_y rounds to 1 and the label's gradient is exactly 0.
    logits, label = case
    g = np.asarray(class_grad(logits, label))
    assert g[label] < 0
    assert np.all(np.delete(g, label) >= 0)
    assert abs(g.astype(np.float64).sum()) < 1e-6
    onehot = np.eye(len(logits))[label]
    np.testing.assert_allclose(g, np.exp(_log_softmax64(logits)) - onehot, atol=1e-6)


@PROPS
@given(logits=logits_st, target=target_st)
def test_soft_ce_gradient_is_softmax_minus_target(logits, target):
    # d/dx_k -sum_j q_j log softmax(x)_j = softmax(x)_k sum_j q_j - q_k = softmax(x)_k - q_k
    # for a normalised q; an all-zero target has a constant loss of 0 and so gradient 0.
    g = np.asarray(soft_grad(logits, target))
    q = _normalised(target)
    expected = np.exp(_log_softmax64(logits)) - q if q.sum() > 0 else np.zeros(K)
    np.testing.assert_allclose(g, expected, atol=2e-6)


def _random_logits(seed, log10_scale, spread=0.0):
    # Normal logits times 10^log10_scale, each element also times 10^-U(0, spread), so one
    # draw mixes magnitudes; clipped to +-1e37 (see the extreme-logits test).
    rng = np.random.default_rng(seed)

    def draw(*shape):
        x = rng.normal(size=shape) * 10.0 ** (log10_scale - rng.uniform(0, spread, size=shape))
        return np.clip(x, -1e37, 1e37).astype(np.float32)

    return ActionLogits(draw(B, V, H, W), draw(B, 3, NUM_ROT_BINS), draw(B, 2), draw(B, 2))


@PROPS
@given(seed=st.integers(0, 2**31 - 1), log10_scale=st.floats(-2, 1))
def test_gradient_step_lowers_action_loss(seed, log10_scale):
    # Each term is a cross-entropy of its own logits averaged over >= 1 rows, and a softmax
    # cross-entropy's Hessian, diag(p) - p p^T, has norm <= 1/2 (Gershgorin: 2 p_i (1 - p_i)),
    # so the total is 1/2-smooth. The descent lemma then gives, for a step of lr = 0.5,
    # f(x - lr g) <= f(x) - lr (1 - lr / 4) |g|^2 < f(x). Targets include off-image views.
    rng = np.random.default_rng(seed)
    targets = _targets(rng, lo=-8.0, hi=24.0)
    logits = _random_logits(seed, log10_scale)
    total, grads = loss_value_and_grad(logits, targets)
    lr = 0.5
    sq = sum(float(np.sum(np.asarray(g, np.float64) ** 2)) for g in jax.tree.leaves(grads))
    stepped = jax.tree.map(lambda x, g: x - lr * g, logits, grads)
    new_total, _ = loss_jit(stepped, targets)
    assert sq > 0 and float(new_total) < float(total)
    assert float(new_total) <= float(total) - lr * (1 - lr / 4) * sq + 1e-5 * (1 + float(total))


@PROPS
@given(seed=st.integers(0, 2**31 - 1), log10_scale=st.floats(0, 37), spread=st.floats(0, 40))
@example(seed=2, log10_scale=30.0, spread=0.0)
@example(seed=0, log10_scale=37.0, spread=0.0)
def test_total_is_sum_of_terms_and_finite_for_extreme_logits(seed, log10_scale, spread):
    # total is defined as the sum of the six terms. Log-softmax subtracts the max before exp,
    # so no logit overflows: every term, the total and all gradients are finite (and terms
    # non-negative, as -log p >= 0) whenever the exact values are representable; |logits| <=
    # 1e37 keeps each logit difference (<= 2e37), each mean's sum (<= 6 views) and the total
    # below float32's 3.4e38.
    targets = _targets(np.random.default_rng(seed + 1), lo=-8.0, hi=24.0)
    logits = _random_logits(seed, log10_scale, spread)
    total, m = loss_jit(logits, targets)
    assert set(m) == {"trans", "rot_x", "rot_y", "rot_z", "gripper", "collision", "total"}
    terms = np.array([float(m[k]) for k in m if k != "total"])
    assert np.all(np.isfinite(terms)) and np.all(terms >= 0)
    assert float(m["total"]) == float(total)
    np.testing.assert_allclose(float(total), terms.astype(np.float64).sum(), rtol=1e-6)
    _, grads = loss_value_and_grad(logits, targets)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
