"""GLC pretraining (`cpjax.train.gaze`) on cpu_tiny (8 frames of 64 x 64 RGB-D, saliency 8 x
16 x 16): targets at hand-mapped pixels, frame sampling, and one compiled step, shared by the
module's tests, that must learn a bright blob's centre, compile once, repeat itself bit for
bit and refuse a NaN batch."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax.errors import BadInput
from cpjax.nets import glc as glclib
from cpjax.train import gaze

TINY = dataclasses.replace(glclib.GLC_SIZES["cpu_tiny"], in_channels=4)
# LAMB moves each layer by lr * its norm: 2e-2 learns the blob in ~15 steps (measured: loss
# 2.8 -> ~0.07 by step 20); steps = 2 x the run, so lr(STEPS) is not the cosine's 0. sigma 1 output pixel = 4 input pixels on the 16 x 16 grid.
CFG = gaze.GazeConfig(glc=TINY, batch=2, steps=60, peak_lr=2e-2, warmup=4, weight_decay=0.0, sigma=1.0)
STEPS = 30


def _host(tree):
    """Host copies (the step donates its input state)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def _dev(tree):
    return jax.tree.map(jnp.asarray, tree)


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def blob_clips(n=6, t=12, size=64, side=12, seed=0):
    """n clips of t frames: a bright RGB square (side px) moving in a straight line on black,
    depth flat at 0.5; uv its centre (column, row, input pixels); visible while the centre is on
    the image. Clip 0 leaves through the right edge (u = 20 + 6 f > 63 from f = 8)."""
    rng = np.random.default_rng(seed)
    clips = np.zeros((n, t, size, size, 4), np.float32)
    clips[..., 3] = 0.5
    start, vel = rng.uniform(10, 54, (n, 2)), rng.uniform(-4, 4, (n, 2))
    start[0], vel[0] = (20, 30), (6, 0)
    uv = start[:, None] + vel[:, None] * np.arange(t)[None, :, None]  # [n, t, 2]
    for i in range(n):
        for f in range(t):
            u, v = uv[i, f]
            r0, r1 = int(np.rint(v - side / 2)), int(np.rint(v + side / 2))
            c0, c1 = int(np.rint(u - side / 2)), int(np.rint(u + side / 2))
            clips[i, f, max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0), :3] = 1.0
    visible = np.all((uv >= 0) & (uv <= size - 1), -1)
    return jnp.asarray(clips), jnp.asarray(uv, jnp.float32), jnp.asarray(visible)


# ----------------------------------------------------------------------------- pure pieces


def test_targets_peak_at_mapped_pixel_and_mask():
    # 64 px input -> 16 px grid: u_out = (u + 0.5) / 4 - 0.5. Input (33.5, 9.5) -> (8.0, 2.0):
    # column 8, row 2. Input (0, 63) -> (-0.375, 15.375): column 0, row 15.
    uv = jnp.array([[33.5, 9.5], [0.0, 63.0], [30.0, 30.0], [200.0, 10.0]])
    visible = jnp.array([True, True, False, True])  # frame 2 hidden; frame 3 far off the image
    tg, mask = gaze.gaze_targets(uv, visible, (4, 16, 16), 1.0, image_size=64)
    assert tg.shape == (4, 16, 16)
    np.testing.assert_array_equal(np.asarray(mask), [True, True, False, False])
    for f, (col, row) in ((0, (8, 2)), (1, (0, 15))):
        r, c = np.unravel_index(int(jnp.argmax(tg[f])), (16, 16))
        assert (c, r) == (col, row)
        np.testing.assert_allclose(float(jnp.sum(tg[f])), 1.0, rtol=1e-6)
    assert float(jnp.abs(tg[2:]).sum()) == 0.0
    np.testing.assert_allclose(np.asarray(gaze.to_saliency_pixels(uv[:2], 64, 16)), [[8.0, 2.0], [-0.375, 15.375]])


def test_masked_frames_do_not_enter_the_loss():
    # The loss of a clip with hidden frames equals the mean of its visible frames' scores: the
    # hidden frames' uv can be anything (here NaN) without changing it.
    params = glclib.init_glc(jax.random.PRNGKey(1), TINY)
    clips, uv, _ = blob_clips(n=1, t=8)
    vis = jnp.array([[True, False, True, True, False, True, True, True]])
    loss = jax.jit(gaze.gaze_loss, static_argnames="cfg")  # one compile for both calls (eager: 24 s)
    a, ma = loss(params, clips, uv, vis, cfg=CFG)
    b, _ = loss(params, clips, jnp.where(vis[..., None], uv, jnp.nan), vis, cfg=CFG)
    assert np.isfinite(float(a)) and float(a) == float(b)
    np.testing.assert_allclose(float(ma["visible"]), 6 / 8)


def test_sample_frames():
    key = jax.random.PRNGKey(3)
    for k in jax.random.split(key, 20):
        f = np.asarray(gaze.sample_frames(k, 12, 8))
        assert f.shape == (8,) and f.dtype == np.int32
        assert np.all(np.diff(f) > 0) and f.min() >= 0 and f.max() < 12  # sorted, distinct, in range
    np.testing.assert_array_equal(np.asarray(gaze.sample_frames(key, 12, 8)), np.asarray(gaze.sample_frames(key, 12, 8)))
    np.testing.assert_array_equal(np.asarray(gaze.sample_frames(key, 8, 8)), np.arange(8))  # all frames
    short = np.asarray(gaze.sample_frames(key, 3, 8))  # fewer frames than k: with replacement
    assert np.all(np.diff(short) >= 0) and short.min() >= 0 and short.max() < 3


def test_sample_frames_of_padded_clips():
    # Clips of a dataset are padded to one length; a clip's draw stays in its valid frames
    # (distinct when it has 8 or more), with one compile for every length.
    f = jax.jit(lambda k, n: gaze.sample_frames(k, n, 8, 20))
    for i, n in enumerate((20, 9, 8, 3, 1)):
        for k in jax.random.split(jax.random.PRNGKey(i), 10):
            idx = np.asarray(f(k, n))
            assert idx.shape == (8,) and idx.min() >= 0 and idx.max() < n
            assert np.all(np.diff(idx) > 0) if n >= 8 else np.all(np.diff(idx) >= 0)
    assert f._cache_size() == 1
    clips, uv, vis = blob_clips(n=3, t=12)
    (_, u, _), (idx, frames) = gaze.draw_batch(jax.random.PRNGKey(0), clips, uv, vis, 16, 8, jnp.array([12, 5, 9]))
    assert np.all(np.asarray(frames) < np.array([12, 5, 9])[np.asarray(idx)][:, None])
    np.testing.assert_array_equal(np.asarray(u), np.asarray(uv)[np.asarray(idx)[:, None], np.asarray(frames)])


def test_config_validation():
    with pytest.raises(BadInput, match="frames"):
        gaze.GazeConfig(glc=TINY, frames=4)
    with pytest.raises(BadInput, match="warmup"):
        gaze.GazeConfig(glc=TINY, steps=10, warmup=20)
    with pytest.raises(ValueError, match="sigma"):
        gaze.GazeConfig(glc=TINY, sigma=0.0)


# ----------------------------------------------------------------------------- the step


@pytest.fixture(scope="module")
def trained():
    """One compiled step, the initial state (host copy) and a 30-step run's metrics and state."""
    data = blob_clips()
    step = gaze.make_gaze_step(CFG)
    state = gaze.init_gaze_state(CFG)
    init = _host(state)
    metrics = []
    for _ in range(STEPS):
        state, m = step(state, *data)
        metrics.append(jax.device_get(m))
    return step, data, init, metrics, _host(state)


def test_pretraining_learns_the_blob(trained):
    step, _, _, metrics, final = trained
    assert all(bool(m["finite"]) for m in metrics)
    loss = np.array([m["loss"] for m in metrics])
    err = np.array([m["pixel_error"] for m in metrics])
    # Untrained, the KL is ~2.8 (mass beyond the target's 3-sigma cut-off costs log 1e-10);
    # trained, a few hundredths. Thresholds leave a wide margin (measured ~0.07 and ~0.5 px).
    assert loss[-5:].mean() < 0.3 * loss[:5].mean()
    assert err[-5:].mean() < 1.5 < err[:5].mean()
    assert int(final.step) == STEPS
    assert metrics[0]["lr"] == 0.0 and metrics[CFG.warmup]["lr"] == pytest.approx(CFG.peak_lr)
    assert step._cache_size() == 1


def test_step_is_deterministic(trained):
    step, data, _, _, final = trained  # past the warm-up: lr(0) = 0 would not move the weights
    a, ma = step(_dev(final), *data)
    b, mb = step(_dev(final), *data)
    assert _same(_host(a), _host(b)) and float(ma["loss"]) == float(mb["loss"])
    assert not _same(_host(a).params, final.params)  # it did move
    assert step._cache_size() == 1


def test_nan_batch_keeps_the_state(trained):
    step, (clips, uv, visible), init, _, _ = trained
    bad = clips.at[:, :, 5, 7, 0].set(jnp.nan)  # a NaN pixel in every frame: every draw sees one
    out, m = step(_dev(init), bad, uv, visible)
    assert not bool(m["finite"])
    assert _same(_host(out), init)  # params, moments, step and key unchanged
    assert step._cache_size() == 1
