"""Point splatting with a z-buffer: the nearest point wins each pixel (RVT-2's point renderer).

`render(cam, points, feats, valid)` is one jitted, loop-free pass for one camera:

1. project the points and keep those drawn (valid, finite, depth in [near, far], within
   `radius` pixels of the image);
2. pack (quantised depth, point index) into one uint32 key, depth in the high bits, and
   scatter-min the keys into a padded key image at each point's centre pixel;
3. min-filter the key image with the splat kernel: the winner of a pixel is the minimum key
   over the points whose splat covers it, and the minimum over a union is the minimum of the
   per-pixel minima, so scattering once and filtering (a few shifted minima of a dense image)
   equals scattering every point into every kernel pixel, with kernel-size times fewer
   scattered updates;
4. gather the winners' features and exact (float) depths; empty pixels get the background.

Ties are well defined: keys order by quantised depth, then by point index (lower wins). The
depth quantum is (far - near) / (2^(32 - b) - 2) with b = bits of the largest index: 65,536
points leave 16 bits, 3e-5 cube units (15 um) for the static views.

Pixels: centres at integers (cameras.py); a point's centre pixel is round-half-up of its uv.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.render import cameras as camlib

EMPTY = np.uint32(0xFFFFFFFF)  # key of a pixel no point reached
BG_FEAT = 0.0  # RVT-2's default colour
BG_DEPTH = -1.0  # RVT-2's default depth: every drawn depth is >= near > -1 for our cameras
KERNELS = ("plus", "square")


def kernel_offsets(radius: int = 1, kernel: str = "plus") -> tuple[tuple[int, int], ...]:
    """(row, column) offsets of a splat: "plus" is the L1 ball (radius 1: RVT-2's plus-shaped
    3x3), "square" the (2 radius + 1)^2 block; radius 0 is the centre pixel only."""
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 0:
        raise ValueError(f"radius must be an int >= 0 (pixels), got {radius!r}")
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    r = int(radius)
    return tuple((dr, dc) for dr in range(-r, r + 1) for dc in range(-r, r + 1)
                 if kernel == "square" or abs(dr) + abs(dc) <= r)


def key_bits(num_points: int) -> tuple[int, int]:
    """(index bits, depth bits) of the packed uint32 key for `num_points` points."""
    ib = max(1, int(num_points - 1).bit_length())
    if 32 - ib < 8:
        raise ValueError(f"points: at most 2^24 points a render, got {num_points}")
    return ib, 32 - ib


def _min_filter(img: jax.Array, r: int, kernel: str, h: int, w: int) -> jax.Array:
    """Minimum over the kernel of a padded [h + 2r, w + 2r] image -> [h, w]."""
    if kernel == "square":  # separable: rows then columns
        rows = functools.reduce(jnp.minimum, [img[:, r + dc : r + dc + w] for dc in range(-r, r + 1)])
        return functools.reduce(jnp.minimum, [rows[r + dr : r + dr + h] for dr in range(-r, r + 1)])
    return functools.reduce(jnp.minimum, [img[r + dr : r + dr + h, r + dc : r + dc + w]
                                          for dr, dc in kernel_offsets(r, kernel)])


def winners(cam: camlib.VirtualCamera, points: jax.Array, valid: jax.Array, *, radius: int = 1,
            kernel: str = "plus") -> tuple[jax.Array, jax.Array, jax.Array]:
    """The z-buffer of one camera: (index int32 [H, W] of the winning point, 0 where empty;
    hit bool [H, W]; depth float32 [N] of every point). points: [N, 3] cube frame."""
    kernel_offsets(radius, kernel)  # validates
    n = points.shape[0]
    ib, db = key_bits(n)
    h, w, r = cam.height, cam.width, int(radius)
    hp, wp = h + 2 * r, w + 2 * r

    uv, depth = camlib.project(cam, points)
    col = jnp.floor(uv[:, 0] + 0.5)
    row = jnp.floor(uv[:, 1] + 0.5)
    ok = (valid & jnp.isfinite(depth) & (depth >= cam.near) & (depth <= cam.far)
          & (col >= -r) & (col <= w - 1 + r) & (row >= -r) & (row <= h - 1 + r))  # NaN: False
    # Cast only in-range values: float -> int of huge or NaN values is not defined.
    ci = jnp.where(ok, col, 0.0).astype(jnp.int32) + r
    ri = jnp.where(ok, row, 0.0).astype(jnp.int32) + r
    pix = jnp.where(ok, ri * wp + ci, hp * wp)  # out of range: dropped by the scatter

    levels = (1 << db) - 1
    qscale = (levels - 1) / (cam.far - cam.near)
    q = jnp.clip(jnp.floor((jnp.where(ok, depth, cam.near) - cam.near) * qscale), 0.0, levels - 1)
    key = (q.astype(jnp.uint32) << np.uint32(ib)) | jnp.arange(n, dtype=jnp.uint32)

    buf = jnp.full((hp * wp,), EMPTY, jnp.uint32).at[pix].min(key, mode="drop")
    best = _min_filter(buf.reshape(hp, wp), r, kernel, h, w)
    hit = best != EMPTY
    idx = jnp.where(hit, best & np.uint32((1 << ib) - 1), 0).astype(jnp.int32)
    return idx, hit, depth


def splat(cam: camlib.VirtualCamera, points: jax.Array, feats: jax.Array, valid: jax.Array, *, radius: int = 1,
          kernel: str = "plus", bg_feat: float = BG_FEAT, bg_depth: float = BG_DEPTH) -> tuple[jax.Array, jax.Array]:
    """`render` and its hit mask: (image [H, W, C + 1], hit bool [H, W]). Not jitted."""
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {tuple(points.shape)}")
    if feats.ndim != 2 or feats.shape[0] != points.shape[0]:
        raise ValueError(f"feats must be [N, C] with N = {points.shape[0]}, got shape {tuple(feats.shape)}")
    if valid.shape != points.shape[:1]:
        raise ValueError(f"valid must be [N] = {points.shape[:1]}, got shape {tuple(valid.shape)}")
    idx, hit, depth = winners(cam, points, valid, radius=radius, kernel=kernel)
    f = jnp.where(hit[..., None], feats.astype(jnp.float32)[idx], bg_feat)
    d = jnp.where(hit, depth[idx], bg_depth)
    return jnp.concatenate([f, d[..., None]], -1), hit


@functools.partial(jax.jit, static_argnames=("radius", "kernel"))
def render(cam: camlib.VirtualCamera, points: jax.Array, feats: jax.Array, valid: jax.Array, *,
           radius: int = 1, kernel: str = "plus", bg_feat: float = BG_FEAT, bg_depth: float = BG_DEPTH) -> jax.Array:
    """Splat a point cloud into one camera: [H, W, C + 1], the winner's features then its depth.

    cam: one `VirtualCamera`. points: [N, 3] cube frame. feats: [N, C] (float32 out). valid:
    bool [N]. radius, kernel: the splat in pixels (static; default RVT-2's plus-shaped 3x3).
    Pixels no drawn point reaches get bg_feat in every feature channel and bg_depth as depth.
    Depth is in the camera's units (cube units x zoom; see cameras.py). vmap over cameras
    and samples.
    """
    return splat(cam, points, feats, valid, radius=radius, kernel=kernel, bg_feat=bg_feat, bg_depth=bg_depth)[0]
