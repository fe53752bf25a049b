"""8-bit LAMB: the code maps, the quantisation error bound, state size, and the trajectory."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cpjax.optim import (
    SIGNED_CODE,
    UNSIGNED_CODE,
    Quantized,
    apply_updates,
    dequantize_blockwise,
    dynamic_code_map,
    is_quantized,
    lamb,
    lamb_8bit,
    quantize_blockwise,
    tree_bytes,
    warmup_cosine,
)

SIGNED, UNSIGNED = dynamic_code_map(True), dynamic_code_map(False)
SHAPE = (37, 129)  # 4773 elements: 19 blocks of 256, the last one padded


def _roundtrip(x, code):
    return dequantize_blockwise(quantize_blockwise(x, code, 256), code, x.shape)


_ROUNDTRIP = {
    True: jax.jit(lambda x: _roundtrip(x, SIGNED_CODE)),
    False: jax.jit(lambda x: _roundtrip(x, UNSIGNED_CODE)),
}


def _blocks(a):
    """(37, 129) -> the (19, 256) zero-padded blocks the quantiser sees."""
    return np.pad(np.asarray(a).reshape(-1), (0, 19 * 256 - a.size)).reshape(19, 256)


def test_code_maps():
    # Signed: 255 codes, symmetric, with 0 and +/-1 exact. Unsigned: 256 codes from 0 to 1.
    # Both span 6-7 decades (smallest non-zero 1e-6 and 1e-7) so small moments keep some
    # relative precision, and both have their widest gap, 0.9/64 and 0.9/128, at the top.
    assert SIGNED.size == 255 and UNSIGNED.size == 256
    np.testing.assert_array_equal(SIGNED, -SIGNED[::-1])
    assert {0.0, 1.0, -1.0} <= set(SIGNED.tolist()) and UNSIGNED[0] == 0.0 and UNSIGNED[-1] == 1.0
    np.testing.assert_allclose(SIGNED[SIGNED > 0].min(), 1e-6, rtol=1e-6)
    np.testing.assert_allclose(UNSIGNED[1], 1e-7, rtol=1e-6)
    np.testing.assert_allclose(np.diff(SIGNED).max(), 0.9 / 64, rtol=1e-5)
    np.testing.assert_allclose(np.diff(UNSIGNED).max(), 0.9 / 128, rtol=1e-5)


def test_encoder_is_nearest_code():
    # The encoder computes the index arithmetically (decade, then a uniform grid in it); it
    # must agree with a brute-force nearest-code search. Every code maps to itself, and on
    # 20k values spread over [-1, 1] and over 9 decades the chosen code is never farther than
    # the nearest one by more than 1e-7 of the absmax. (The only gap: between 0 and the
    # smallest code c, the threshold sits at 0.55 c instead of 0.5 c, an error under 1e-7;
    # and the unsigned map rounds tiny positives up on purpose, to 1e-7.)
    rng = np.random.default_rng(0)
    for code in (SIGNED_CODE, UNSIGNED_CODE):
        v = code.values.astype(np.float64)
        one_block = np.pad(code.values, (0, 256 - v.size))  # absmax 1: codes are the values
        q = quantize_blockwise(jnp.asarray(one_block), code, 256)
        np.testing.assert_array_equal(np.asarray(q.codes[0, : v.size]), np.arange(v.size))
        xs = np.concatenate(
            [
                rng.uniform(-1, 1, 10240),
                rng.choice([-1, 1], 10240) * 10 ** rng.uniform(-9, 0, 10240),
            ]
        )
        xs = (xs if code.signed else np.abs(xs)).astype(np.float32).reshape(80, 256)
        xs[:, -1] = 1.0  # every block's absmax is 1, so values and normalised values agree
        got = v[np.asarray(quantize_blockwise(jnp.asarray(xs), code, 256).codes)]
        nearest = np.min(np.abs(v[None, :] - xs.reshape(-1, 1).astype(np.float64)), axis=1)
        assert np.all(np.abs(got.reshape(-1) - xs.reshape(-1)) <= nearest + 1e-7)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_scale=st.floats(-8, 8), heavy=st.booleans())
def test_quantisation_error_bounded(seed, log_scale, heavy):
    # Rounding to the nearest code of x / absmax errs by at most half the widest gap, times
    # the block's absmax: 0.45/64 = 0.00703 (signed) and 0.45/128 = 0.00352 (unsigned) of it,
    # whatever the scale (1e-8 .. 1e8) or the tails (Gaussian or Cauchy-like). The largest
    # element of each block is exact (1.0 is a code), and zeros stay exactly zero.
    rng = np.random.default_rng(seed)
    x = rng.standard_cauchy(SHAPE) if heavy else rng.normal(size=SHAPE)
    x = (10.0**log_scale * x).astype(np.float32)
    x[0, :5] = 0.0
    for signed, bound in ((True, 0.45 / 64), (False, 0.45 / 128)):
        xs = x if signed else np.abs(x)
        y = np.asarray(_ROUNDTRIP[signed](jnp.asarray(xs)))
        xb, yb = _blocks(xs), _blocks(y)
        absmax = np.abs(xb).max(axis=1, keepdims=True)
        assert np.all(np.abs(yb - xb) <= bound * absmax * (1 + 1e-5))
        top = np.argmax(np.abs(xb), axis=1)
        rows = np.arange(19)
        np.testing.assert_allclose(yb[rows, top], xb[rows, top], rtol=1e-6)
        assert np.all(y[0, :5] == 0.0)


def test_unsigned_never_rounds_a_positive_value_to_zero():
    # nu sits under a square root in a denominator: a positive 1e-12 next to a 1.0 in the
    # same block must come back as the smallest code (1e-7), not 0, or m / (0 + eps) explodes.
    x = jnp.zeros(256).at[0].set(1.0).at[1].set(1e-12)
    y = _roundtrip(x, UNSIGNED_CODE)
    np.testing.assert_allclose(float(y[1]), 1e-7, rtol=1e-6)
    assert float(y[2]) == 0.0


def _tree(rng):
    # A small transformer-like tree: two big matrices (8-bit) and a bias (stays 32-bit).
    return {
        "w1": jnp.asarray(rng.normal(size=(64, 128)), jnp.float32),
        "w2": jnp.asarray(rng.normal(size=(128, 64)), jnp.float32),
        "b": jnp.asarray(rng.normal(size=(128,)), jnp.float32),
    }


def test_state_layout_and_bytes():
    # Leaves of >= 4096 elements hold Quantized moments (uint8 codes + one float32 absmax per
    # 256), so a moment costs 1 + 4/256 = 1.0156 bytes an element instead of 4: the 8-bit
    # state of the two 8192-element leaves is 25.4% of the 32-bit one, plus the f32 bias.
    params = _tree(np.random.default_rng(0))
    s8, s32 = lamb_8bit(0.01).init(params), lamb(0.01).init(params)
    assert isinstance(s8.mu["w1"], Quantized) and s8.mu["w1"].codes.dtype == jnp.uint8
    assert isinstance(s8.nu["w2"], Quantized) and not is_quantized(s8.mu["b"])
    assert s8.mu["w1"].codes.shape == (32, 256) and s8.mu["w1"].absmax.shape == (32,)
    big = 2 * 2 * 8192
    expected = big * (1 + 4 / 256) + 2 * 128 * 4 + 4  # 8-bit leaves, f32 bias moments, count
    assert tree_bytes(s8) == expected
    assert tree_bytes(s8) / tree_bytes(s32) < 0.27


def test_first_step_equals_32bit():
    # Zero moments dequantise to exactly 0 and the update is computed from the float32
    # moments before they are requantised, so step 1 is bit-for-bit LAMB's.
    rng = np.random.default_rng(1)
    params, grads = _tree(rng), _tree(rng)
    u8, _ = lamb_8bit(0.01, weight_decay=0.01).update(grads, lamb_8bit(0.01).init(params), params)
    u32, _ = lamb(0.01, weight_decay=0.01).update(grads, lamb(0.01).init(params), params)
    for k in params:
        np.testing.assert_array_equal(u8[k], u32[k])


def _fit(opt, params, x, y, steps):
    loss = lambda p: jnp.mean((x @ p["w"] + p["b"] - y) ** 2)  # noqa: E731

    def body(carry, _):
        p, s = carry
        value, g = jax.value_and_grad(loss)(p)
        u, s = opt.update(g, s, p)
        return (apply_updates(p, u), s), value

    (p, _), losses = jax.jit(lambda p: jax.lax.scan(body, (p, opt.init(p)), None, length=steps))(
        params
    )
    return p, np.asarray(losses)


def test_trajectory_close_to_32bit_on_regression():
    # Linear regression Y = X W* + noise (noise variance 1e-4, so the best loss is ~1e-4),
    # with an 8192-element W (8-bit moments) and a bias (32-bit). Measured on this CPU: over
    # the first 60 steps (loss 64 -> 15) the two loss curves differ by at most 0.44%; both end
    # at 1.05e-4 / 1.03e-4 (the noise floor), 1.8% apart; final W differs by 1.7e-4 relative.
    # (In between, while the loss oscillates around 1e-2, the curves drift apart by tens of
    # percent in time but not in level.) The bounds leave ~10x slack for float rounding.
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(256, 64)), jnp.float32)
    w_true = jnp.asarray(rng.normal(size=(64, 128)), jnp.float32)
    y = x @ w_true + 0.01 * jnp.asarray(rng.normal(size=(256, 128)), jnp.float32)
    params = {"w": jnp.asarray(0.1 * rng.normal(size=(64, 128)), jnp.float32), "b": jnp.zeros(128)}
    sched = warmup_cosine(0.05, 10, 300, floor=1e-4)
    p32, l32 = _fit(lamb(sched, weight_decay=1e-4), params, x, y, 300)
    p8, l8 = _fit(lamb_8bit(sched, weight_decay=1e-4), params, x, y, 300)
    assert np.max(np.abs(l8[:60] / l32[:60] - 1)) < 0.05
    assert l32[-1] < 2e-4 and l8[-1] < 2e-4 and abs(l8[-1] / l32[-1] - 1) < 0.1
    assert float(jnp.linalg.norm(p8["w"] - p32["w"]) / jnp.linalg.norm(p32["w"])) < 2e-3
