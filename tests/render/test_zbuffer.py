"""The z-buffer: every pixel's winner equals a NumPy z-buffer's, for every camera type and splat.

The reference loops over points and kernel pixels and keeps, per pixel, the smallest
(quantised depth, point index) key, the rule zbuffer.py documents (depth quantum
(far - near) / (2^(32 - b) - 2), b = index bits; ties to the lower index). It is fed the
renderer's own projections so it tests the buffer, not the projection (test_cameras.py does).
The clouds include exact duplicates (ties), invalid points and points beyond the depth range.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import geometry as geo
from cpjax import render as rd
from cpjax.render import zbuffer

SIZE = 32
N = 400


@functools.partial(jax.jit, static_argnames=("radius", "kernel"))
def _render_set(cams, points, feats, valid, radius, kernel):
    return jax.vmap(lambda c: rd.render(c, points, feats, valid, radius=radius, kernel=kernel))(cams)


_project_set = jax.jit(jax.vmap(rd.project, (0, None)))


def _cloud(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1.1, 1.1, (N, 3)).astype(np.float32)  # some beyond the cube: clipped by near/far
    pts[300:340] = pts[10:50]  # exact duplicates: equal depth, the lower index must win
    valid = rng.uniform(size=N) > 0.1
    valid[10:50] = True
    return pts, valid


def _cameras(seed):
    rng = np.random.default_rng(seed)
    st = rd.static_cameras(SIZE)
    zc = rd.zoom(st, jnp.asarray(rng.uniform(-0.5, 0.5, 3), jnp.float32), 2.0)
    eye = np.array([0.3, -0.2, 1.45])  # world metres, above the table, looking down and forward
    c2w = geo.look_at(eye, (0.25, 0.05, 0.8), up=(1.0, 0.0, 0.0))
    dyn = rd.dynamic_camera(c2w, 100.0, SIZE)
    return {"static": st, "zoomed": zc, "dynamic": rd.stack_cameras([dyn])}


def _numpy_zbuffer(uv, depth, valid, near, far, offsets):
    """Winner index [H, W] (-1: empty) of one camera, by brute force over points."""
    ib = max(1, (N - 1).bit_length())
    levels = (1 << (32 - ib)) - 1
    qscale = np.float32(levels - 1) / np.float32(np.float32(far) - np.float32(near))
    best = np.full((SIZE, SIZE), np.iinfo(np.int64).max, np.int64)
    for i in range(N):
        d = np.float32(depth[i])
        if not valid[i] or not (near <= d <= far):
            continue
        col = int(np.floor(np.float32(uv[i, 0]) + np.float32(0.5)))
        row = int(np.floor(np.float32(uv[i, 1]) + np.float32(0.5)))
        q = int(np.clip(np.floor((d - np.float32(near)) * qscale), 0, levels - 1))
        key = (q << ib) | i
        for dr, dc in offsets:
            r, c = row + dr, col + dc
            if 0 <= r < SIZE and 0 <= c < SIZE and key < best[r, c]:
                best[r, c] = key
    return np.where(best == np.iinfo(np.int64).max, -1, best & ((1 << ib) - 1))


@pytest.mark.parametrize("camera_type", ["static", "zoomed", "dynamic"])
@pytest.mark.parametrize("radius, kernel", [(0, "plus"), (1, "plus"), (2, "square")])
def test_winners_equal_numpy_zbuffer(camera_type, radius, kernel):
    pts, valid = _cloud(0)
    cams = _cameras(1)[camera_type]
    feats = np.arange(N, dtype=np.float32)[:, None]  # the point index as the feature
    img = np.asarray(_render_set(cams, jnp.asarray(pts), jnp.asarray(feats), jnp.asarray(valid), radius, kernel))
    uv, depth = (np.asarray(a) for a in _project_set(cams, jnp.asarray(pts)))
    offsets = zbuffer.kernel_offsets(radius, kernel)
    for v in range(img.shape[0]):
        cam = rd.camera_at(cams, v)
        ref = _numpy_zbuffer(uv[v], depth[v], valid, float(cam.near), float(cam.far), offsets)
        hit = img[v, ..., 1] != rd.BG_DEPTH
        got = np.where(hit, img[v, ..., 0], -1).astype(np.int64)
        assert np.array_equal(got, ref), f"view {v}: {np.sum(got != ref)} pixels differ"
        assert 0.01 < hit.mean() < 1.0  # a real test: some pixels drawn, some background
        # The depth channel is the winner's exact depth; the background is (0, -1).
        assert np.array_equal(img[v, ..., 1][hit], depth[v][ref[hit]])
        assert np.all(img[v, ..., 0][~hit] == rd.BG_FEAT)
    # The duplicates (300..339 copy 10..49) never win: the lower index does.
    assert not np.isin(img[..., 0][img[..., 1] != rd.BG_DEPTH], np.arange(300, 340)).any()


def test_nearest_point_wins_and_background_is_defined():
    # Hand-made: three points on the top view's centre pixel ray at cube z = 0.5, 0.9, -0.3:
    # the top camera looks down from z = +1, so z = 0.9 (depth 0.1) wins; depth is 1 - z.
    cams = rd.static_cameras(SIZE)
    c = 0.5 / SIZE  # cube coordinate of a pixel centre next to the middle: u = 16
    pts = jnp.array([[c, -c, 0.5], [c, -c, 0.9], [c, -c, -0.3]], jnp.float32)
    feats = jnp.array([[10.0], [20.0], [30.0]])
    img = rd.render(rd.camera_at(cams, 0), pts, feats, jnp.ones(3, bool), radius=0)
    assert img.shape == (SIZE, SIZE, 2)
    assert float(img[16, 16, 0]) == 20.0 and np.isclose(float(img[16, 16, 1]), 0.1)
    assert np.count_nonzero(np.asarray(img[..., 1]) != rd.BG_DEPTH) == 1
    assert float(img[0, 0, 0]) == rd.BG_FEAT and float(img[0, 0, 1]) == rd.BG_DEPTH


def test_plus_kernel_shape():
    assert set(zbuffer.kernel_offsets(1, "plus")) == {(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)}
    assert len(zbuffer.kernel_offsets(2, "square")) == 25 and zbuffer.kernel_offsets(0) == ((0, 0),)
    with pytest.raises(ValueError, match="radius"):
        zbuffer.kernel_offsets(-1)
    with pytest.raises(ValueError, match="kernel"):
        zbuffer.kernel_offsets(1, "disc")


def test_bad_shapes_name_the_argument():
    cam = rd.camera_at(rd.static_cameras(SIZE), 0)
    pts = jnp.zeros((5, 3))
    with pytest.raises(ValueError, match="points"):
        rd.render(cam, jnp.zeros((5, 2)), jnp.zeros((5, 1)), jnp.ones(5, bool))
    with pytest.raises(ValueError, match="feats"):
        rd.render(cam, pts, jnp.zeros((4, 1)), jnp.ones(5, bool))
    with pytest.raises(ValueError, match="valid"):
        rd.render(cam, pts, jnp.zeros((5, 1)), jnp.ones(4, bool))
