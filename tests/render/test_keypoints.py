"""Geometrically consistent keypoints: agreement with the rendered xyz channels, occlusion, NMS
(parity with a NumPy greedy NMS), empty clouds, one compilation, vmap, stage 2's zoomed views,
and the noisy mode's magnitudes and its zero-noise limit.

Scenes are one fixed-size cloud (so every render compiles once) whose parts are switched on
through `valid`: a plane x + y + z = 0 facing the cube's (1, 1, 1) corner, seen at 54.7 degrees
by all three static views, so most of it is co-visible; a box; a plate in front of the plane in
the front view only.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cpjax.render.keypoints as kpl
from cpjax import render as rd

S = 64
FOOT = 2.0 / S  # a static view's pixel in cube units (focal S / 2)
N_PLANE, N_BOX, N_PLATE = 6000, 3000, 3000
PLATE = (0.75, (-0.2, 0.35), (-0.35, 0.2))  # x, y range, z range: in front of the plane seen from +x
CFG = kpl.KeypointConfig(nms_radius=3)  # cell 1: exact greedy NMS
NOISE0 = dataclasses.replace(CFG, mode="noisy", depth_noise=0.0, rot_noise_deg=0.0, trans_noise=0.0)

_kp = jax.jit(kpl.keypoints, static_argnames="cfg")
_kp_batch = jax.jit(jax.vmap(functools.partial(kpl.keypoints, cfg=CFG), in_axes=(0, 0, None)))
_kp_batch_cams = jax.jit(jax.vmap(functools.partial(kpl.keypoints, cfg=CFG), in_axes=(0, 0, 0)))
_nms = jax.jit(kpl.grid_nms, static_argnums=(1, 2, 3))


def _cloud(plane=True, box=True, plate=False, seed=0):
    """(points [12000, 3] cube frame, rgb, valid) with the chosen parts valid."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.45, 0.45, (N_PLANE, 2))
    pl = np.concatenate([xy, -xy.sum(1, keepdims=True)], 1)
    b = rng.uniform(-1.0, 1.0, (N_BOX, 3))
    face = rng.integers(0, 3, N_BOX)
    b[np.arange(N_BOX), face] = np.sign(b[np.arange(N_BOX), face])  # on the box's faces
    bx = b * 0.15 + np.array([0.5, -0.55, -0.6])
    yz = rng.uniform([PLATE[1][0], PLATE[2][0]], [PLATE[1][1], PLATE[2][1]], (N_PLATE, 2))
    pt = np.concatenate([np.full((N_PLATE, 1), PLATE[0]), yz], 1)
    pts = np.concatenate([pl, bx, pt]).astype(np.float32)
    valid = np.repeat([plane, box, plate], [N_PLANE, N_BOX, N_PLATE])
    return jnp.asarray(pts), jnp.asarray(rng.uniform(0, 1, pts.shape), jnp.float32), jnp.asarray(valid)


def _views(**kw):
    pts, rgb, valid = _cloud(**kw)
    return rd.static_views(pts, rgb, valid, S).images


def _finite(out):
    for a in (out.points, out.uv):
        assert np.all(np.isfinite(np.asarray(a)))


def _check_against_render(out, images, to_cube, foot, tol):
    """Every valid keypoint's pixel in view j shows (xyz channels: the z-buffer's winner) a point
    within sqrt(tol^2 + 5) pixel footprints of it. Why: its depth agrees with the winner's within
    tol px (the co-visibility test); laterally, the keypoint lies within 0.5 px of that pixel's
    centre and the winner within 1.5 px along one axis and 0.5 along the other (its centre pixel
    one plus-kernel step away), so at most (2, 1) px apart: sqrt(5)."""
    img = np.asarray(images)
    uv, valid, p = np.asarray(out.uv), np.asarray(out.valid), np.asarray(out.points)
    bound = np.sqrt(tol**2 + 5.0) * foot + 1e-5
    for j in range(img.shape[0]):
        i = np.nonzero(valid[j])[0]
        col, row = np.floor(uv[j, i] + 0.5).astype(int).T
        assert np.all(img[j, row, col, 6] != rd.BG_DEPTH)  # a drawn pixel
        dist = np.linalg.norm(to_cube(img[j, row, col, :3]) - p[i], axis=-1)
        assert dist.max() <= bound, (j, dist.max(), bound)


def test_keypoints_agree_with_rendered_points():
    images = _views()
    out = _kp(jax.random.PRNGKey(0), images, rd.static_cameras(S), CFG)
    _finite(out)
    valid = np.asarray(out.valid)
    # The plane's top-view footprint is ~830 px and much of it co-visible: far more than 50
    # keypoints fit at radius 3; all of them valid everywhere (require_all, the paper's rule).
    assert int(out.count) > 50
    assert np.array_equal(valid, np.broadcast_to(valid[0], valid.shape)) and int(out.count) == valid[0].sum()
    assert np.all(valid[0, : int(out.count)]) and not np.any(valid[0, int(out.count):])  # valid ones first
    # View 0's pixel of a keypoint is the pixel centre it was unprojected from.
    uv0 = np.asarray(out.uv[0])[valid[0]]
    np.testing.assert_allclose(uv0, np.round(uv0), atol=1e-4)
    _check_against_render(out, images, lambda x: x, FOOT, CFG.depth_tol)


def _in_shadow(p, margin):
    """Plane points behind the plate in the front view (its pixel depends on cube y, z), at least
    `margin` inside the plate's edges (the plate's splat reaches a pixel beyond them)."""
    (y0, y1), (z0, z1) = PLATE[1], PLATE[2]
    return (p[:, 1] > y0 + margin) & (p[:, 1] < y1 - margin) & (p[:, 2] > z0 + margin) & (p[:, 2] < z1 - margin)


def test_occluded_points_are_not_valid():
    # The plate at x = 0.75 is at depth 0.25 in the front view (eye on x = 1); the plane behind
    # it at x <= 0.45, depth >= 0.55: a gap of 0.3 cube units = 9.6 px >> the 3 px tolerance.
    # It is seen edge-on by the top and right views, away from the plane (x <= 0.45), so it
    # hides plane points in the front view (index 1) only.
    cams = rd.static_cameras(S)
    key = jax.random.PRNGKey(1)
    margin = 3 * FOOT
    open_ = _kp(key, _views(box=False), cams, CFG)
    p = np.asarray(open_.points)
    shadow = _in_shadow(p, margin) & np.asarray(open_.valid[0])
    assert shadow.sum() >= 5 and np.all(np.asarray(open_.valid)[:, shadow])  # visible without the plate

    images = _views(box=False, plate=True)
    hidden = _kp(key, images, cams, CFG)
    p, valid = np.asarray(hidden.points), np.asarray(hidden.valid)
    assert not np.any(valid[1] & _in_shadow(p, margin))
    assert np.sum(valid[1] & ~_in_shadow(p, -margin)) > 20  # the rest of the plane still counts

    # Candidates co-visible in one other view suffice: the hidden points come back, valid in
    # the right view (2), not in the front view (1), and not counted as valid everywhere.
    some = _kp(key, images, cams, dataclasses.replace(CFG, require_all=False))
    p, valid = np.asarray(some.points), np.asarray(some.valid)
    sh = _in_shadow(p, margin) & valid[0]
    assert sh.sum() >= 5 and not np.any(valid[1, sh]) and np.all(valid[2, sh])
    assert int(some.count) == np.sum(np.all(valid, 0)) < valid[0].sum()
    _finite(some)


def _np_greedy(score, r):
    """Greedy NMS in float64 NumPy: visit candidates by decreasing score (ties: lower flat
    index first, the cell order of grid_nms at cell 1), keep one unless a kept one is closer
    than r."""
    flat = score.reshape(-1)
    order = sorted(np.nonzero(np.isfinite(flat))[0], key=lambda k: (-flat[k], k))
    kept = []
    for k in order:
        q = np.array(divmod(k, score.shape[1]), np.float64)
        if all(np.sum((q - np.array(divmod(o, score.shape[1]))) ** 2) >= r * r for o in kept):
            kept.append(k)
    return sorted(kept)


def test_nms_radius_and_parity_with_greedy():
    rng = np.random.default_rng(0)
    score = rng.uniform(size=(32, 32)).astype(np.float32)
    score[rng.uniform(size=(32, 32)) > 0.6] = -np.inf
    r = 4
    kept, row, col, _ = map(np.asarray, _nms(jnp.asarray(score), r, 1, 32))
    assert sorted((row[kept] * 32 + col[kept]).tolist()) == _np_greedy(score, r)  # cell 1 = greedy
    kept2, row2, col2, best2 = map(np.asarray, _nms(jnp.asarray(score), r, 2, 32))
    cw = np.full_like(score, -np.inf)  # greedy over the 2 x 2 cells' winners
    cw[row2[best2 > -np.inf], col2[best2 > -np.inf]] = best2[best2 > -np.inf]
    assert sorted((row2[kept2] * 32 + col2[kept2]).tolist()) == _np_greedy(cw, r)

    images = _views()
    for cfg in (CFG, dataclasses.replace(CFG, nms_radius=5, nms_cell=5)):
        out = _kp(jax.random.PRNGKey(2), images, rd.static_cameras(S), cfg)
        uv = np.asarray(out.uv[0])[np.asarray(out.valid[0])]
        d = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(uv)) * 1e9
        assert len(uv) > 10 and d.min() >= cfg.nms_radius - 1e-3


def test_empty_cloud_has_no_keypoints_and_no_nan():
    cams = rd.static_cameras(S)
    for images in (_views(plane=False, box=False), jnp.zeros((3, S, S, 10)).at[..., 6].set(rd.BG_DEPTH)):
        out = _kp(jax.random.PRNGKey(0), images, cams, CFG)
        assert int(out.count) == 0 and not np.any(np.asarray(out.valid))
        assert out.points.shape == (300, 3) and out.uv.shape == (3, 300, 2) and out.count.dtype == jnp.int32
        _finite(out)
        # Placeholders: the view box's centre (the cube's origin) and its pixel, the image centre.
        np.testing.assert_allclose(np.asarray(out.points), 0.0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out.uv), (S - 1) / 2.0, atol=1e-4)


def test_one_compilation_vmap_and_zoomed_views():
    cams = rd.static_cameras(S)
    a, b = _views(seed=3), _views(seed=4, box=False)
    ka, kb = jax.random.PRNGKey(5), jax.random.PRNGKey(6)
    oa = _kp(ka, a, cams, CFG)
    size = _kp._cache_size()
    ob = _kp(kb, b, cams, CFG)
    pts, rgb, valid = _cloud(seed=3)
    centres = jnp.array([[0.1, 0.1, -0.2], [-0.2, 0.0, 0.2]], jnp.float32)  # on the plane
    zoomed = [rd.zoomed_views(cams, pts, rgb, valid, c, 4.0) for c in centres]
    oz = [_kp(ka, v.images, zc, CFG) for zc, v in zoomed]
    assert _kp._cache_size() == size  # new data, keys and (zoomed) cameras: no recompilation

    batch = _kp_batch(jnp.stack([ka, kb]), jnp.stack([a, b]), cams)
    for i, o in enumerate((oa, ob)):
        assert np.array_equal(np.asarray(batch.valid[i]), np.asarray(o.valid)) and int(batch.count[i]) == int(o.count)
        np.testing.assert_allclose(np.asarray(batch.points[i]), np.asarray(o.points), atol=1e-6)
        np.testing.assert_allclose(np.asarray(batch.uv[i]), np.asarray(o.uv), atol=1e-4)

    # Stage 2: the x4 zoomed views of the plane, per-sample cameras batched too. Their xyz
    # channels hold 4 (p - centre) and a pixel is 2 / (S * 4) cube units.
    zc = jax.tree.map(lambda *x: jnp.stack(x), *[z[0] for z in zoomed])
    zb = _kp_batch_cams(jnp.stack([ka, ka]), jnp.stack([v.images for _, v in zoomed]), zc)
    for i, ((_, v), c, o) in enumerate(zip(zoomed, np.asarray(centres), oz)):
        assert int(o.count) > 50 and int(zb.count[i]) == int(o.count)
        _finite(o)
        _check_against_render(o, v.images, lambda x, c=c: x / 4.0 + c, FOOT / 4.0, CFG.depth_tol)
        assert np.all(np.abs(np.asarray(o.points)[np.asarray(o.valid[0])] - c) <= 0.25 + 2 * FOOT)  # in the box


def test_noisy_mode_magnitudes_and_zero_noise():
    cams = rd.static_cameras(S)
    images = _views()
    pts, rgb, valid = _cloud()
    zc, zv = rd.zoomed_views(cams, pts, rgb, valid, jnp.array([0.1, 0.1, -0.2]), 4.0)
    for imgs, c in ((images, cams), (zv.images, zc)):  # zero noise: the exact path, bit for bit
        ex, no = _kp(jax.random.PRNGKey(7), imgs, c, CFG), _kp(jax.random.PRNGKey(7), imgs, c, NOISE0)
        assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(ex, no))

    keys = jax.random.split(jax.random.PRNGKey(8), 8)
    img = np.asarray(images)

    def run(**noise):
        f = jax.vmap(functools.partial(kpl.keypoints, cfg=dataclasses.replace(NOISE0, **noise)), in_axes=(0, None, None))
        o = jax.jit(f)(keys, images, cams)
        _finite(o)
        return jax.tree.map(np.asarray, o)

    def truth(o, k):
        """The exact point of keypoint k's view-0 pixel, by hand: the top view's pixel (c, r)
        is x = (c - 31.5) / 32, y = -(r - 31.5) / 32, and its depth is 1 - z."""
        c, r = np.round(o.uv[k, 0]).astype(int).T
        return np.stack([(c - 31.5) / 32, -(r - 31.5) / 32, 1.0 - img[0, r, c, 6]], -1)

    # Depth only: view 0 is the reference camera, so a point moves along view 0's axis (z) by
    # the depth error, whose RMS over the image is depth_noise. At S = 64 the tolerance (3 px =
    # 0.094) is >> the error, so validity hardly filters it. 8 keys x ~13 error cells over the
    # plane: a loose +-40% bound.
    sigma = 0.02
    o = run(depth_noise=sigma)
    dz = []
    for k in range(len(keys)):
        ok = o.valid[k, 0]
        d = o.points[k][ok] - truth(o, k)[ok]
        np.testing.assert_allclose(d[:, :2], 0.0, atol=1e-6)
        dz.append(d[:, 2])
    rms = np.sqrt(np.mean(np.concatenate(dz) ** 2))
    assert 0.6 * sigma < rms < 1.4 * sigma, rms

    # Translation only: points exact; each moved view's pixels shift by its camera-frame shift
    # times the focal (32 px per unit), N(0, (0.05 / sqrt(3))^2) a component: 0.92 px RMS. The
    # true pixels by hand: front u = 32 y + 31.5, v = -32 z + 31.5; right u = -32 x + 31.5.
    st = 0.05
    o = run(trans_noise=st)
    du = []
    for k in range(len(keys)):
        ok = o.valid[k, 0]
        p = truth(o, k)
        np.testing.assert_allclose(o.points[k][ok], p[ok], atol=1e-6)
        true_uv = {1: np.stack([32 * p[:, 1], -32 * p[:, 2]], -1) + 31.5, 2: np.stack([-32 * p[:, 0], -32 * p[:, 2]], -1) + 31.5}
        for j in (1, 2):
            m = o.valid[k, j]
            shift = o.uv[k, j][m] - true_uv[j][m]
            np.testing.assert_allclose(shift, np.broadcast_to(shift[:1], shift.shape), atol=1e-4)  # one shift a view
            du.append(shift[0])
    rms = np.sqrt(np.mean(np.square(du)))
    expect = st / np.sqrt(3.0) * 32
    assert 0.5 * expect < rms < 1.5 * expect, (rms, expect)


def test_config_and_shape_checks():
    bad_values = ({"num": 0}, {"nms_radius": 0}, {"mode": "vggt"}, {"depth_tol": -1.0},
                  {"depth_noise": float("nan")}, {"require_all": 1})
    for bad in bad_values:
        with pytest.raises((ValueError, TypeError)):
            kpl.KeypointConfig(**bad)
    with pytest.raises(ValueError, match="cams must be a set of 3"):
        kpl.keypoints(jax.random.PRNGKey(0), jnp.zeros((3, S, S, 10)), rd.static_cameras(S // 2), CFG)
