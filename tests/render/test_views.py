"""The 10-channel model input: channel layout, pixel-location channels, zoomed xyz frame, depth
centring, batching by vmap, and no recompilation on new data."""

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import render as rd

SIZE = 24
N = 500


def _cloud(seed):
    rng = np.random.default_rng(seed)
    pts = jnp.asarray(rng.uniform(-1, 1, (N, 3)), jnp.float32)
    rgb = jnp.asarray(rng.uniform(0, 1, (N, 3)), jnp.float32)
    return pts, rgb, jnp.asarray(rng.uniform(size=N) > 0.2)


def test_channels_and_pixel_location():
    pts, rgb, valid = _cloud(0)
    cams = rd.static_cameras(SIZE)
    v = rd.render_views(cams, pts, rgb, valid)
    assert v.images.shape == (3, SIZE, SIZE, rd.NUM_CHANNELS) == (3, SIZE, SIZE, 10)
    img = np.asarray(v.images)
    # Pixel location: view index -1, 0, 1; row and column from -1 (top / left) to 1.
    np.testing.assert_allclose(img[:, 0, 0, 7:], [[-1, -1, -1], [0, -1, -1], [1, -1, -1]], atol=1e-6)
    np.testing.assert_allclose(img[2, -1, -1, 7:], [1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(img[0, :, 3, 8], np.linspace(-1, 1, SIZE), atol=1e-6)
    # xyz and rgb of a drawn pixel belong to one valid point, which projects onto that pixel
    # (within the plus-shaped splat: one pixel in one direction).
    hit = img[..., 6] != rd.BG_DEPTH
    table = {tuple(np.round(p, 6)): (c, ok) for p, c, ok in zip(np.asarray(pts), np.asarray(rgb), np.asarray(valid))}
    for vi in range(3):
        uv, depth = rd.project(rd.camera_at(cams, vi), jnp.asarray(img[vi, ..., :3][hit[vi]]))
        rows, cols = np.nonzero(hit[vi])
        off = np.abs(np.round(np.asarray(uv)) - np.stack([cols, rows], -1)).sum(-1)
        assert off.max() <= 1
        np.testing.assert_allclose(depth, img[vi, ..., 6][hit[vi]], atol=1e-5)
        for p, c in zip(img[vi, ..., :3][hit[vi]][:50], img[vi, ..., 3:6][hit[vi]][:50]):
            colour, ok = table[tuple(np.round(p, 6))]
            assert ok and np.allclose(colour, c)
    assert not np.any(np.asarray(v.blank))


def test_zoomed_xyz_is_in_the_zoomed_frame_and_depth_centring():
    pts, rgb, valid = _cloud(1)
    cams = rd.static_cameras(SIZE)
    centre = jnp.array([0.1, 0.2, -0.1])
    zc, v = rd.zoomed_views(cams, pts, rgb, valid, centre, 2.0)
    img = np.asarray(v.images)
    hit = img[..., 6] != rd.BG_DEPTH
    assert hit.any()
    xyz = img[..., :3][hit]
    # scale (p - centre) of a point inside the box, or a splat radius (1 px = 2 / SIZE zoomed
    # units) beyond its side faces, whose splat reaches the border pixels
    assert np.all(np.abs(xyz) <= 1.0 + 2.0 / SIZE + 2e-3) and np.abs(xyz).max() > 0.8
    c = rd.render_views(cams, pts, rgb, valid, centre_depth=True).images[..., 6]
    raw = rd.render_views(cams, pts, rgb, valid).images[..., 6]
    drawn = np.asarray(raw) != rd.BG_DEPTH
    for vi in range(3):
        assert abs(float(np.asarray(c)[vi][drawn[vi]].mean())) < 1e-5
    assert np.all(np.asarray(c)[~drawn] == rd.BG_DEPTH)


def test_batched_by_vmap_equals_per_sample_and_no_recompilation():
    cams = rd.static_cameras(SIZE)
    clouds = [_cloud(s) for s in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *clouds)
    fn = jax.jit(jax.vmap(lambda p, c, ok: rd.render_views(cams, p, c, ok).images))
    out = fn(*batch)
    for i, cl in enumerate(clouds):
        np.testing.assert_array_equal(out[i], rd.render_views(cams, *cl).images)
    before = fn._cache_size()
    fn(*jax.tree.map(lambda x: x[::-1], batch))
    assert fn._cache_size() == before == 1
    # The jitted entry point does not recompile for new data either.
    rd.render_views(cams, *_cloud(7))
    n = rd.render_views._cache_size()
    rd.render_views(cams, *_cloud(8))
    assert rd.render_views._cache_size() == n


def test_dynamic_view_is_one_perspective_view():
    from cpjax import geometry as geo

    pts, rgb, valid = _cloud(2)
    c2w = geo.look_at((0.3, 0.0, 1.5), (0.2, 0.0, 0.8), up=(1.0, 0.0, 0.0))
    cam, v = rd.dynamic_view(pts, rgb, valid, c2w, 90.0, SIZE)
    assert v.images.shape == (1, SIZE, SIZE, 10) and float(cam.perspective) == 1.0
    np.testing.assert_allclose(np.asarray(v.images)[0, ..., 7], -1.0)  # one view: index -1
