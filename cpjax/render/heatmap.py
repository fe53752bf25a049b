"""Heatmaps <-> 3D: Gaussian targets at a point's projections, and the best 3D point of a set
of per-view heatmaps.

Translation is predicted as one heatmap a view (non-negative maps, e.g. a softmax over each
view's pixels). A candidate 3D point scores the mean over views of the heatmap values at its
projections (bilinear, 0 off the image or behind the camera); the prediction is the best
candidate of a G^3 grid spanning the views' box (G = the image size by default, so candidates
sit on pixel centres, as RVT-2's 224^3 grid).

RVT-2 materialises all G^3 = 11M candidates. Here the three orthographic views are
axis-aligned (top: x, y; front: y, z; right: x, z), so the score is A[x, y] + B[y, z] +
C[x, z] with the three terms sampled on G^2 grids only. The maximum over z of each (x, y)
column, M[x, y] = max_z (A[x, y] + B[y, z]) + C[x, z], is one fused reduction (XLA never
writes its G^3 input), the argmax of M gives (x, y) and a length-G argmax gives z; ties go to
the lowest flat (x, y, z) index, as a brute-force argmax. It is the brute force's winner: the
tests compare with a float64 NumPy brute force (XLA may contract multiply-adds differently in
different programs, so scores agree to float32 rounding, not bit for bit).

The dynamic (perspective) view does not factorise. It refines: the `top_k` best columns of
M are scored in full with all four views, and the result carries a certificate: no column
outside the top-k can beat it when M's (k+1)-th value plus the dynamic map's maximum (with a
relative slack of 1e-5 for rounding) is below the best four-view score; then the answer is
the brute-force G^3 search's. Peaked maps (a trained model's) certify with a few columns;
flat, noisy maps may not, and then the answer is the best of the top-k columns.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.render import cameras as camlib

SIGMA = 1.5  # px, RVT-2's target width
TOP_K = 64  # columns of the orthographic search re-scored with the dynamic view


def gaussian_heatmap(
    uv: jax.Array, height: int, width: int, sigma: float = 1.5, cutoff: float = 3.0
) -> jax.Array:
    """Per-view translation targets: a Gaussian at each projected point, normalised to sum 1.

    uv: (..., 2) pixel coordinates (u = column, v = row; pixel centres at integers).
    sigma: in pixels (1.5 in RVT-2); values beyond `cutoff` sigmas are zeroed so far pixels
    carry no target mass. Returns (..., H, W) float32; all zeros when the point lies more than
    `cutoff` sigmas outside the image (such a view then adds nothing to the loss).
    """
    cols = jnp.arange(width, dtype=jnp.float32)
    rows = jnp.arange(height, dtype=jnp.float32)
    du = cols - uv[..., 0, None]  # [..., W]
    dv = rows - uv[..., 1, None]  # [..., H]
    d2 = dv[..., :, None] ** 2 + du[..., None, :] ** 2  # [..., H, W]
    hm = jnp.where(d2 <= (cutoff * sigma) ** 2, jnp.exp(-d2 / (2.0 * sigma**2)), 0.0)
    total = jnp.sum(hm, axis=(-2, -1), keepdims=True)
    return hm / jnp.where(total > 0, total, 1.0)


def _as_set(cams: camlib.VirtualCamera) -> camlib.VirtualCamera:
    return jax.tree.map(lambda a: a[None], cams) if cams.rot.ndim == 2 else cams


def bilinear(heatmap: jax.Array, uv: jax.Array) -> jax.Array:
    """Bilinear samples (...) of a map [H, W] at pixels uv (..., 2) (column, row; centres at
    integers); pixels outside the map count as 0, so the value fades out over the border."""
    h, w = heatmap.shape
    finite = jnp.all(jnp.isfinite(uv), -1)
    uv = jnp.where(finite[..., None], jnp.clip(uv, -2.0, jnp.array([w + 1.0, h + 1.0])), -2.0)
    u0, v0 = jnp.floor(uv[..., 0]), jnp.floor(uv[..., 1])
    fu, fv = uv[..., 0] - u0, uv[..., 1] - v0
    c0, r0 = u0.astype(jnp.int32), v0.astype(jnp.int32)

    def at(r, c):
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        return jnp.where(ok, heatmap[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)], 0.0)

    top = (1.0 - fu) * at(r0, c0) + fu * at(r0, c0 + 1)
    bottom = (1.0 - fu) * at(r0 + 1, c0) + fu * at(r0 + 1, c0 + 1)
    return (1.0 - fv) * top + fv * bottom


def project_point(cams: camlib.VirtualCamera, point: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(uv [V, 2] pixels, depth [V]) of one cube point [3] in every camera of a set (or one)."""
    return jax.vmap(camlib.project, (0, None))(_as_set(cams), jnp.asarray(point, jnp.float32))


@functools.partial(jax.jit, static_argnames=("sigma",))
def heatmap_targets(cams: camlib.VirtualCamera, point: jax.Array, sigma: float = SIGMA) -> jax.Array:
    """Translation targets [V, H, W]: a Gaussian (sigma px) at the point's projection in each
    view, normalised to sum 1 (`gaussian_heatmap`, 3-sigma cut-off).

    point: [3] in the CUBE frame (`cloud.normalise` a world translation first). A view gets
    all zeros when the point projects more than 3 sigma off its image or lies behind a
    perspective camera. A single camera gives V = 1.
    """
    cams = _as_set(cams)
    uv, depth = project_point(cams, point)
    hm = gaussian_heatmap(uv, cams.height, cams.width, sigma)
    seen = (cams.perspective < 0.5) | (depth > cams.near)
    return jnp.where(seen[:, None, None], hm, 0.0)


def candidate_grid(cams: camlib.VirtualCamera, grid: int) -> jax.Array:
    """Candidate coordinates [3, G] along cube x, y, z: G cell centres across the box of the
    orthographic set (top, front, right) (the cube, or the zoomed box), pixel-aligned when G
    equals the image size."""
    top, front = camlib.camera_at(cams, 0), camlib.camera_at(cams, 1)
    centre = camlib.unproject(top, top.centre, 0.5 * (top.near + top.far))  # [3]
    half = jnp.stack([top.width / (2.0 * top.focal[0] * top.scale),
                      top.height / (2.0 * top.focal[1] * top.scale),
                      front.height / (2.0 * front.focal[1] * front.scale)])
    q = ((2.0 * np.arange(grid) + 1.0) / grid - 1.0).astype(np.float32)  # cell centres in [-1, 1]
    return centre[:, None] + half[:, None] * q[None, :]


def _view_values(cam, heatmap, pts):
    """Heatmap values of cube points pts (..., 3) in one view: bilinear, 0 behind the camera."""
    uv, depth = camlib.project(cam, pts)
    val = bilinear(heatmap, uv)
    return jnp.where((cam.perspective < 0.5) | (depth > cam.near), val, 0.0)


def _plane(g, axes, third):
    """Points [G, G, 3] spanning cube axes `axes` of grid g [3, G], the other axis at `third`."""
    a, b = axes
    n = g.shape[1]
    cols = [None, None, None]
    cols[a] = jnp.broadcast_to(g[a][:, None], (n, n))
    cols[b] = jnp.broadcast_to(g[b][None, :], (n, n))
    (c,) = {0, 1, 2} - {a, b}
    cols[c] = jnp.full((n, n), third[c])
    return jnp.stack(cols, -1)


class PointSearch(NamedTuple):
    """The best grid candidate. point: [3] cube frame. score: [] mean heatmap value over the
    views. index: int32 [3] (x, y, z) grid index. certified: bool [], the answer provably
    equals the brute-force search (always true without a dynamic view)."""

    point: jax.Array
    score: jax.Array
    index: jax.Array
    certified: jax.Array


def _check(cams, heatmaps, dyn_cam, dyn_heatmap):
    if cams.rot.shape != (3, 3, 3):
        raise ValueError(f"cams must be the 3 orthographic views (static_cameras or zoom), got {cams.rot.shape[:-2]} cameras")
    if heatmaps.shape != (3, cams.height, cams.width):
        raise ValueError(f"heatmaps must be [3, H, W] = {(3, cams.height, cams.width)}, got shape {tuple(heatmaps.shape)}")
    if (dyn_cam is None) != (dyn_heatmap is None):
        raise ValueError("dyn_cam and dyn_heatmap go together: pass both or neither")
    if dyn_cam is not None and dyn_heatmap.shape != (dyn_cam.height, dyn_cam.width):
        raise ValueError(f"dyn_heatmap must be [H, W] = {(dyn_cam.height, dyn_cam.width)}, got shape {tuple(dyn_heatmap.shape)}")


@functools.partial(jax.jit, static_argnames=("grid", "top_k"))
def search(cams: camlib.VirtualCamera, heatmaps: jax.Array, dyn_cam: camlib.VirtualCamera | None = None,
           dyn_heatmap: jax.Array | None = None, *, grid: int | None = None, top_k: int = TOP_K) -> PointSearch:
    """The best of G^3 candidates (see the module docstring), without a G^3 tensor.

    cams: the orthographic set [3] from `static_cameras` or `zoom` (top, front, right).
    heatmaps: [3, H, W] non-negative. dyn_cam, dyn_heatmap: optional perspective view and its
    [H', W'] map. grid: G (static; default the image height). top_k: (x, y) columns re-scored
    with the dynamic view (static). Memory O(G^2 + top_k G) a sample.
    """
    _check(cams, heatmaps, dyn_cam, dyn_heatmap)
    g_n = cams.height if grid is None else int(grid)
    g = candidate_grid(cams, g_n)  # [3, G]
    centre = g[:, g_n // 2]
    terms = [_view_values(camlib.camera_at(cams, v), heatmaps[v].astype(jnp.float32), _plane(g, ax, centre))
             for v, ax in enumerate(camlib.VIEW_AXES)]
    a, b, c = terms  # [x, y], [y, z], [x, z]
    col_max = jnp.max((a[:, :, None] + b[None, :, :]) + c[:, None, :], axis=2)  # [x, y], fused
    n_views = 3

    if dyn_cam is None:
        flat = jnp.argmax(col_max.reshape(-1))
        xi, yi = flat // g_n, flat % g_n
        zi = jnp.argmax((a[xi, yi] + b[yi]) + c[xi]).astype(jnp.int32)
        best = col_max[xi, yi]
        certified = jnp.bool_(True)
    else:
        n_views = 4
        k = min(int(top_k), g_n * g_n)
        vals, cols = jax.lax.top_k(col_max.reshape(-1), min(k + 1, g_n * g_n))
        cols = cols[:k]
        cx, cy = cols // g_n, cols % g_n
        s3 = (a[cx, cy][:, None] + b[cy]) + c[cx]  # [k, z]: the brute force's association
        pts = jnp.stack([jnp.broadcast_to(g[0][cx][:, None], s3.shape), jnp.broadcast_to(g[1][cy][:, None], s3.shape),
                         jnp.broadcast_to(g[2][None, :], s3.shape)], -1)
        s4 = s3 + _view_values(dyn_cam, dyn_heatmap.astype(jnp.float32), pts)
        best = jnp.max(s4)
        flat_idx = cols[:, None] * g_n + jnp.arange(g_n)[None, :]  # (x * G + y) * G + z
        pick = jnp.min(jnp.where(s4 == best, flat_idx, g_n**3))
        xi, yi, zi = pick // (g_n * g_n), (pick // g_n) % g_n, pick % g_n
        if k < g_n * g_n:
            # Any other candidate scores <= its column max + the dynamic map's max (bilinear
            # samples are convex combinations of pixels, or 0); a relative slack covers
            # rounding (the maps are non-negative).
            d_max = jnp.maximum(jnp.max(dyn_heatmap.astype(jnp.float32)), 0.0)
            certified = (vals[k] + d_max) * (1.0 + 1e-5) + 1e-30 < best
        else:
            certified = jnp.bool_(True)
    index = jnp.stack([xi, yi, zi]).astype(jnp.int32)
    point = jnp.stack([g[0][xi], g[1][yi], g[2][zi]])
    return PointSearch(point, best / n_views, index, certified)


def heatmaps_to_point(cams: camlib.VirtualCamera, heatmaps: jax.Array, dyn_cam: camlib.VirtualCamera | None = None,
                      dyn_heatmap: jax.Array | None = None, *, grid: int | None = None,
                      top_k: int = TOP_K) -> tuple[jax.Array, jax.Array]:
    """(point [3] in the CUBE frame, score []) of the best candidate: `search` without the
    bookkeeping. Denormalise the point (cloud.denormalise) for world metres."""
    res = search(cams, heatmaps, dyn_cam, dyn_heatmap, grid=grid, top_k=top_k)
    return res.point, res.score


@functools.partial(jax.jit, static_argnames=("grid",))
def brute_force_search(cams: camlib.VirtualCamera, heatmaps: jax.Array, dyn_cam: camlib.VirtualCamera | None = None,
                       dyn_heatmap: jax.Array | None = None, *, grid: int | None = None) -> PointSearch:
    """Reference, RVT-2's way: score every one of the G^3 candidates in every view (O(G^3)
    memory). Same result type as `search` (certified always true)."""
    _check(cams, heatmaps, dyn_cam, dyn_heatmap)
    g_n = cams.height if grid is None else int(grid)
    g = candidate_grid(cams, g_n)
    pts = jnp.stack(jnp.meshgrid(g[0], g[1], g[2], indexing="ij"), -1)  # [G, G, G, 3]
    total = None
    for v in range(3):
        val = _view_values(camlib.camera_at(cams, v), heatmaps[v].astype(jnp.float32), pts)
        total = val if total is None else total + val
    n_views = 3
    if dyn_cam is not None:
        total = total + _view_values(dyn_cam, dyn_heatmap.astype(jnp.float32), pts)
        n_views = 4
    flat = jnp.argmax(total.reshape(-1))
    idx = jnp.stack(jnp.unravel_index(flat, total.shape)).astype(jnp.int32)
    point = jnp.stack([g[0][idx[0]], g[1][idx[1]], g[2][idx[2]]])
    return PointSearch(point, total.reshape(-1)[flat] / n_views, idx, jnp.bool_(True))


__all__ = ["SIGMA", "TOP_K", "PointSearch", "bilinear", "brute_force_search", "candidate_grid", "heatmap_targets",
           "heatmaps_to_point", "project_point", "search"]
