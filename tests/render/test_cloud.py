"""Fuse, crop and normalise: the cube map, camera fusion, and a cloud entirely outside the bounds
(blank views and a flag through the whole pipeline, never NaN)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import geometry as geo
from cpjax import render as rd

SIZE = 16


def test_normalise_maps_the_bounds_onto_the_cube():
    lo, hi = np.array(rd.SCENE_BOUNDS[:3]), np.array(rd.SCENE_BOUNDS[3:])
    corners = jnp.asarray(np.array([lo, hi, (lo + hi) / 2]), jnp.float32)
    np.testing.assert_allclose(rd.normalise(corners), [[-1, -1, -1], [1, 1, 1], [0, 0, 0]], atol=1e-6)
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 2, (50, 3)), jnp.float32)
    np.testing.assert_allclose(rd.denormalise(rd.normalise(x)), x, atol=1e-6)
    # Non-cubic bounds: one isotropic scale (the largest extent), so shapes are not distorted.
    b = (0.0, 0.0, 0.0, 2.0, 1.0, 1.0)
    np.testing.assert_allclose(rd.normalise(jnp.array([2.0, 1.0, 1.0]), b), [1.0, 0.5, 0.5], atol=1e-6)


def _frames(depth_value=0.8):
    """Two cameras looking down at the table, a constant depth each, a strip of no-hit."""
    c2w = np.stack([geo.look_at((0.2, 0.0, 1.55), (0.2, 0.0, 0.75), up=(1.0, 0.0, 0.0)),
                    geo.look_at((0.5, 0.2, 1.5), (0.2, 0.0, 0.75))])
    K = np.stack([geo.intrinsics(50.0, SIZE, SIZE)] * 2)
    depth = np.full((2, SIZE, SIZE), depth_value, np.float32)
    depth[:, :, :2] = 0.0
    rgb = np.random.default_rng(1).integers(0, 256, (2, SIZE, SIZE, 3)).astype(np.uint8)
    return rgb, depth, K, c2w


def test_fuse_unprojects_every_hit():
    rgb, depth, K, c2w = _frames()
    cloud = rd.fuse(rgb, depth, K, c2w)
    assert cloud.xyz.shape == (2 * SIZE * SIZE, 3) and cloud.rgb.shape == (2 * SIZE * SIZE, 3)
    valid = np.asarray(cloud.valid).reshape(2, SIZE, SIZE)
    assert not valid[:, :, :2].any() and valid[:, :, 2:].all()
    # The first camera looks straight down from z = 1.55 at depth 0.8: points at z = 0.75.
    np.testing.assert_allclose(np.asarray(cloud.xyz).reshape(2, SIZE, SIZE, 3)[0, :, 2:, 2], 0.75, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cloud.rgb).reshape(2, SIZE, SIZE, 3), rgb / 255.0, atol=1e-7)
    # Reprojecting with the simulator's camera model returns the same depth.
    _, z = geo.project(jnp.asarray(K[1]), jnp.asarray(c2w[1]), cloud.xyz.reshape(2, -1, 3)[1])
    np.testing.assert_allclose(np.asarray(z).reshape(SIZE, SIZE)[:, 2:], 0.8, atol=1e-5)


def test_crop_marks_points_outside_and_not_finite():
    pts = jnp.array([[0.0, 0.0, 1.0], [0.8, 0.0, 1.0], [0.0, 0.0, jnp.nan], [0.7, 0.5, 1.6]])
    c = rd.crop(rd.Cloud(pts, jnp.zeros((4, 3)), jnp.ones(4, bool)))
    assert list(np.asarray(c.valid)) == [True, False, False, True]  # bounds are inclusive
    assert np.all(np.isfinite(np.asarray(c.xyz)))


@jax.jit
def _pipeline(rgb, depth, K, c2w):
    """Fuse -> normalise -> every view -> search -> zoom -> targets, as the policy runs it."""
    cloud = rd.to_cube(rd.fuse(rgb, depth, K, c2w))
    cams = rd.static_cameras(SIZE)
    stat = rd.render_views(cams, *cloud, centre_depth=True)
    hm = jax.nn.softmax(stat.images[..., 6].reshape(3, -1), -1).reshape(3, SIZE, SIZE)
    dcam, dyn = rd.dynamic_view(*cloud, jnp.asarray(c2w[0]), 90.0, SIZE)
    point, score = rd.heatmaps_to_point(cams, hm, dcam, jax.nn.softmax(dyn.images[0, ..., 6].ravel()).reshape(SIZE, SIZE))
    _, zoomed = rd.zoomed_views(cams, *cloud, point)
    return rd.is_empty(cloud), stat, dyn, zoomed, point, score, rd.heatmap_targets(cams, point)


def test_everything_outside_the_bounds_gives_blank_views_and_a_flag():
    rgb, depth, K, c2w = _frames()
    c2w = c2w.copy()
    c2w[:, 2, 3] += 5.0  # cameras 5 m up: every hit lies above the bounds
    empty, stat, dyn, zoomed, point, score, tgt = _pipeline(rgb, depth, K, c2w)
    assert bool(empty)
    for v in (stat, dyn, zoomed):
        assert np.all(np.asarray(v.blank))
        img = np.asarray(v.images)
        assert np.all(np.isfinite(img))
        assert np.all(img[..., :6] == rd.BG_FEAT) and np.all(img[..., 6] == rd.BG_DEPTH)
    assert np.all(np.isfinite(np.asarray(point))) and np.isfinite(float(score))
    assert np.all(np.isfinite(np.asarray(tgt)))
    # NaN depth (a broken sensor) is treated as no hit, not propagated.
    depth = np.full_like(depth, np.nan)
    empty, stat, *_ = _pipeline(rgb, depth, K, c2w)
    assert bool(empty) and np.all(np.isfinite(np.asarray(stat.images)))


def test_inside_the_bounds_is_not_blank():
    empty, stat, dyn, *_ = _pipeline(*_frames())
    assert not bool(empty) and not np.any(np.asarray(stat.blank)) and not bool(dyn.blank[0])


def test_bad_input_names_the_argument():
    rgb, depth, K, c2w = _frames()
    with pytest.raises(ValueError, match="depth"):
        rd.fuse(rgb, depth[0], K, c2w)
    with pytest.raises(ValueError, match="rgb"):
        rd.fuse(rgb[..., :2], depth, K, c2w)
    with pytest.raises(ValueError, match="K"):
        rd.fuse(rgb, depth, K[:1], c2w)
    with pytest.raises(ValueError, match="cam2world"):
        rd.fuse(rgb, depth, K, c2w[:, :3])
    with pytest.raises(ValueError, match="bounds"):
        rd.normalise(jnp.zeros(3), (0, 0, 0, 1, 1))
    with pytest.raises(ValueError, match="bounds"):
        rd.normalise(jnp.zeros(3), (0, 0, 0, -1, 1, 1))
