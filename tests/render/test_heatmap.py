"""Heatmaps <-> 3D: Gaussian targets, the factorised search against a float64 NumPy brute force
over every candidate (and against the JAX brute force), the dynamic view's certificate, exact
recovery of planted points, and no G^3 buffer at RVT-2's 224^3."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import geometry as geo
from cpjax import render as rd

SIZE = 12  # 12^3 = 1728 candidates: brute force stays tiny


def _dyn(size=SIZE):
    c2w = geo.look_at((0.45, -0.25, 1.4), (0.2, 0.05, 0.85), up=(1.0, 0.0, 0.0))
    return rd.dynamic_camera(c2w, 90.0, size)


def _cam_sets():
    st = rd.static_cameras(SIZE)
    return {"static": st, "zoomed": rd.zoom(st, jnp.array([0.1, -0.2, 0.05]), 2.0)}


_search = jax.jit(rd.search, static_argnames=("grid", "top_k"))
_brute = rd.brute_force_search


def _np_project(cam, pts):
    """The camera model of cameras.py in float64: p_cam = scale R p + t, then pinhole / ortho."""
    a = lambda x: np.asarray(x, np.float64)  # noqa: E731
    pc = a(cam.scale) * pts @ a(cam.rot).T + a(cam.trans)
    z = pc[..., 2]
    den = np.maximum(z, 1e-6) if float(cam.perspective) > 0.5 else 1.0
    f, c = a(cam.focal), a(cam.centre)
    return np.stack([f[0] * pc[..., 0] / den + c[0], f[1] * pc[..., 1] / den + c[1]], -1), z


def _np_bilinear(h, uv):
    h = np.asarray(h, np.float64)
    u0, v0 = np.floor(uv[..., 0]), np.floor(uv[..., 1])
    fu, fv = uv[..., 0] - u0, uv[..., 1] - v0
    out = np.zeros(uv.shape[:-1])
    for dr, dc, w in ((0, 0, (1 - fv) * (1 - fu)), (0, 1, (1 - fv) * fu), (1, 0, fv * (1 - fu)), (1, 1, fv * fu)):
        r, c = (v0 + dr).astype(int), (u0 + dc).astype(int)
        ok = (r >= 0) & (r < h.shape[0]) & (c >= 0) & (c < h.shape[1])
        out += np.where(ok, w * h[np.clip(r, 0, h.shape[0] - 1), np.clip(c, 0, h.shape[1] - 1)], 0.0)
    return out


def _np_brute(cams, hm, dyn=None, hd=None, grid=SIZE):
    """(index (3,), score) over all G^3 candidates, each projected into every view."""
    g = np.asarray(rd.candidate_grid(cams, grid), np.float64)
    pts = np.stack(np.meshgrid(g[0], g[1], g[2], indexing="ij"), -1)
    views = [(rd.camera_at(cams, v), hm[v]) for v in range(3)] + ([(dyn, hd)] if dyn is not None else [])
    total = np.zeros(pts.shape[:-1])
    for cam, h in views:
        uv, z = _np_project(cam, pts)
        val = _np_bilinear(h, uv)
        if float(cam.perspective) > 0.5:
            val = np.where(z > float(cam.near), val, 0.0)
        total += val
    flat = np.argmax(total)
    return np.array(np.unravel_index(flat, total.shape)), total.reshape(-1)[flat] / len(views)


def _assert_same(fast, idx, score):
    assert list(np.asarray(fast.index)) == list(idx)
    np.testing.assert_allclose(float(fast.score), score, rtol=1e-6)


def test_candidate_grid_sits_on_pixel_centres():
    for cams in _cam_sets().values():
        g = rd.candidate_grid(cams, SIZE)
        pts = jnp.stack(jnp.meshgrid(g[0], g[1], g[2], indexing="ij"), -1)
        uv, _ = jax.vmap(rd.project, (0, None))(cams, pts)
        np.testing.assert_allclose(uv, np.round(uv), atol=1e-4)
        assert float(jnp.min(uv)) > -1e-3 and float(jnp.max(uv)) < SIZE - 1 + 1e-3


def test_targets_peak_at_the_projection_and_sum_to_one():
    cams = rd.static_cameras(64)
    p = jnp.array([0.3, -0.45, 0.2])
    hm = np.asarray(rd.heatmap_targets(cams, p))
    uv, _ = rd.project_point(cams, p)
    assert hm.shape == (3, 64, 64)
    np.testing.assert_allclose(hm.sum((1, 2)), 1.0, rtol=1e-5)
    for v in range(3):
        r, c = np.unravel_index(np.argmax(hm[v]), hm[v].shape)
        assert (c, r) == tuple(np.round(np.asarray(uv[v])).astype(int))
    # Behind the dynamic camera: no target. In front: a normalised one.
    dyn = _dyn(64)
    behind = rd.unproject(dyn, jnp.array([31.5, 31.5]), jnp.float32(-0.3))
    assert float(rd.heatmap_targets(dyn, behind).sum()) == 0.0
    front = rd.unproject(dyn, jnp.array([20.0, 40.0]), jnp.float32(0.8))
    assert np.isclose(float(rd.heatmap_targets(dyn, front).sum()), 1.0, rtol=1e-5)


@pytest.mark.parametrize("cam_set", ["static", "zoomed"])
@pytest.mark.parametrize("grid", [SIZE, 9])  # pixel-aligned, and not
def test_factorised_equals_brute_force(cam_set, grid):
    cams = _cam_sets()[cam_set]
    for seed in range(4):
        hm = jax.random.uniform(jax.random.PRNGKey(seed), (3, SIZE, SIZE))
        fast = _search(cams, hm, grid=grid)
        _assert_same(fast, *_np_brute(cams, np.asarray(hm), grid=grid))
        _assert_same(fast, np.asarray(_brute(cams, hm, grid=grid).index), float(_brute(cams, hm, grid=grid).score))
        assert bool(fast.certified)
        g = rd.candidate_grid(cams, grid)
        np.testing.assert_allclose(fast.point, g[jnp.arange(3), fast.index], atol=1e-6)


def test_flat_maps_pick_the_first_candidate():
    # All-zero maps (e.g. an empty scene): every score is exactly 0, the first candidate wins.
    res = _search(rd.static_cameras(SIZE), jnp.zeros((3, SIZE, SIZE)))
    assert list(np.asarray(res.index)) == [0, 0, 0] and float(res.score) == 0.0


@pytest.mark.parametrize("cam_set", ["static", "zoomed"])
def test_dynamic_view_exhaustive_top_k_equals_brute_force(cam_set):
    cams, dyn = _cam_sets()[cam_set], _dyn()
    for seed in range(3):
        k1, k2 = jax.random.split(jax.random.PRNGKey(10 + seed))
        hm, hd = jax.random.uniform(k1, (3, SIZE, SIZE)), jax.random.uniform(k2, (SIZE, SIZE))
        fast = _search(cams, hm, dyn, hd, top_k=SIZE * SIZE)
        _assert_same(fast, *_np_brute(cams, np.asarray(hm), dyn, np.asarray(hd)))
        assert bool(fast.certified)


def test_dynamic_view_certificate_is_sound():
    """Whenever the top-k search certifies its answer, the answer is the brute force's; on
    peaked maps (a trained model's) it certifies with few columns."""
    cams, dyn = rd.static_cameras(SIZE), _dyn()
    grid = rd.candidate_grid(cams, SIZE)
    n_cert = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        p = grid[jnp.arange(3), jnp.asarray(rng.integers(2, SIZE - 2, 3))]
        noise = 0.02 * seed  # from clean to noisy maps
        hm = rd.heatmap_targets(cams, p) + noise * jax.random.uniform(k1, (3, SIZE, SIZE))
        hd = rd.heatmap_targets(dyn, p)[0] + noise * jax.random.uniform(k2, (SIZE, SIZE))
        fast = _search(cams, hm, dyn, hd, top_k=4)
        if bool(fast.certified):
            n_cert += 1
            _assert_same(fast, *_np_brute(cams, np.asarray(hm), dyn, np.asarray(hd)))
    assert n_cert >= 2


@pytest.mark.parametrize("cam_set", ["static", "zoomed"])
@pytest.mark.parametrize("with_dyn", [False, True])
def test_planted_point_recovered_exactly(cam_set, with_dyn):
    cams = _cam_sets()[cam_set]
    grid = rd.candidate_grid(cams, SIZE)
    dyn = _dyn()
    rng = np.random.default_rng(4)
    done = 0
    while done < 3:
        idx = rng.integers(0, SIZE, 3)
        p = grid[jnp.arange(3), jnp.asarray(idx)]
        uv, depth = rd.project(dyn, p)
        if with_dyn and not (float(depth) > 0.1 and np.all((np.asarray(uv) > 1.5) & (np.asarray(uv) < SIZE - 2.5))):
            continue  # the dynamic view must see the point (its target is cut at the border)
        done += 1
        hm = rd.heatmap_targets(cams, p)
        args = (dyn, rd.heatmap_targets(dyn, p)[0]) if with_dyn else ()
        res = _search(cams, hm, *args)
        assert list(np.asarray(res.index)) == list(idx)
        np.testing.assert_allclose(res.point, p, atol=1e-6)  # the planted candidate itself
        assert bool(res.certified)
        point, score = rd.heatmaps_to_point(cams, hm, *args)
        np.testing.assert_allclose(point, p, atol=1e-6)
        assert float(score) == float(res.score)


def test_planted_point_at_rvt2_size_and_no_cube_tensor():
    """G = 224 (RVT-2's 11M candidates), batched: the compiled program's temporaries stay far
    below one [224, 224, 224] float32 tensor (45 MB a sample), and a planted point comes back."""
    size, batch = 224, 2
    cams, dyn = rd.static_cameras(size), _dyn(size)
    grid = rd.candidate_grid(cams, size)
    idx = jnp.array([[150, 40, 97], [3, 211, 120]])
    pts = jax.vmap(lambda i: grid[jnp.arange(3), i])(idx)
    hm = jax.vmap(lambda p: rd.heatmap_targets(cams, p))(pts)
    hd = jax.vmap(lambda p: rd.heatmap_targets(dyn, p)[0])(pts)
    fn = jax.jit(jax.vmap(lambda h, d: rd.search(cams, h, dyn, d)))
    compiled = fn.lower(hm, hd).compile()
    mem = compiled.memory_analysis()
    assert mem is not None and mem.temp_size_in_bytes < 0.25 * batch * size**3 * 4
    res = compiled(hm, hd)
    assert np.array_equal(res.index, idx) and bool(np.all(res.certified))
    np.testing.assert_allclose(res.point, pts, atol=1e-6)


def test_bad_inputs_name_the_argument():
    cams = rd.static_cameras(SIZE)
    with pytest.raises(ValueError, match="heatmaps"):
        rd.search(cams, jnp.zeros((3, SIZE, SIZE + 1)))
    with pytest.raises(ValueError, match="cams"):
        rd.search(rd.camera_at(cams, 0), jnp.zeros((3, SIZE, SIZE)))
    with pytest.raises(ValueError, match="dyn_heatmap"):
        rd.search(cams, jnp.zeros((3, SIZE, SIZE)), _dyn(), jnp.zeros((SIZE, 3)))
    with pytest.raises(ValueError, match="together"):
        rd.search(cams, jnp.zeros((3, SIZE, SIZE)), _dyn())

