"""The model's input images: a camera set's 10-channel views of a cube-frame point cloud.

Channels (DESIGN.md, RVT-2's): xyz (3, the view set's frame), rgb in [0, 1] (3), depth (1),
then pixel location (3): view index, row, column, each spread over [-1, 1] (RVT's
`add_pixel_loc`). Background pixels hold 0 features and depth -1 (zbuffer.BG_*).

  static_views    the three orthographic views of the cube (stage 1)
  zoomed_views    the same views re-rendered around a point, the cloud scaled by 4 (stage 2);
                  xyz is then scale * (p - point), in [-1, 1] inside the zoomed box
  dynamic_view    the perspective egocentric view at the wrist camera (dynamic-view stream)

One sample at a time; vmap over the batch.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import zbuffer

CHANNELS = ("x", "y", "z", "r", "g", "b", "depth", "view", "row", "col")
NUM_CHANNELS = len(CHANNELS)


class Views(NamedTuple):
    """images: float32 [V, H, W, 10]. blank: bool [V], no point was drawn in the view (an
    empty or fully cropped cloud gives all-blank views, never NaN)."""

    images: jax.Array
    blank: jax.Array


def pixel_location(num_views: int, height: int, width: int) -> np.ndarray:
    """The 3 pixel-location channels [V, H, W, 3] (view index, row, column in [-1, 1])."""
    view = np.linspace(-1.0, 1.0, num_views, dtype=np.float32)
    row = np.linspace(-1.0, 1.0, height, dtype=np.float32)
    col = np.linspace(-1.0, 1.0, width, dtype=np.float32)
    v, r, c = np.meshgrid(view, row, col, indexing="ij")
    return np.stack([v, r, c], -1)


def _check_cloud(points, rgb, valid):
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be [N, 3] (cube frame), got shape {tuple(points.shape)}")
    if rgb.shape != points.shape:
        raise ValueError(f"rgb must be [N, 3] = {tuple(points.shape)}, got shape {tuple(rgb.shape)}")
    if valid.shape != points.shape[:1]:
        raise ValueError(f"valid must be [N] = {points.shape[:1]}, got shape {tuple(valid.shape)}")


@functools.partial(jax.jit, static_argnames=("radius", "kernel", "centre_depth"))
def render_views(cams: camlib.VirtualCamera, points: jax.Array, rgb: jax.Array, valid: jax.Array, *,
                 xyz: jax.Array | None = None, radius: int = 1, kernel: str = "plus",
                 centre_depth: bool = False) -> Views:
    """10-channel views [V, H, W, 10] of a cloud in a camera set (a single camera: V = 1).

    points: [N, 3] cube frame. rgb: [N, 3] in [0, 1]. valid: bool [N]. xyz: [N, 3] the
    coordinates written into the xyz channels (default: points). radius, kernel: the splat
    (static). centre_depth: subtract each view's mean drawn depth (RVT-2's renderer option
    normalize_output; background stays -1); off by default so depth keeps its camera units
    and is unambiguous against the background.
    """
    _check_cloud(points, rgb, valid)
    cams = jax.tree.map(lambda a: a[None], cams) if cams.rot.ndim == 2 else cams
    feats = jnp.concatenate([points if xyz is None else xyz, rgb], -1).astype(jnp.float32)
    img, hit = jax.vmap(lambda c: zbuffer.splat(c, points, feats, valid, radius=radius, kernel=kernel))(cams)
    if centre_depth:
        d = img[..., -1]
        n = jnp.sum(hit, axis=(1, 2))
        mean = jnp.sum(jnp.where(hit, d, 0.0), axis=(1, 2)) / jnp.maximum(n, 1)
        img = img.at[..., -1].set(jnp.where(hit, d - mean[:, None, None], zbuffer.BG_DEPTH))
    loc = pixel_location(cams.rot.shape[0], cams.height, cams.width)
    return Views(jnp.concatenate([img, loc], -1), ~jnp.any(hit, axis=(1, 2)))


def static_views(points: jax.Array, rgb: jax.Array, valid: jax.Array, size: int = camlib.DEFAULT_SIZE,
                 **kw) -> Views:
    """Stage 1: `render_views` of `static_cameras(size)` (top, front, right), [3, size, size, 10]."""
    return render_views(camlib.static_cameras(size), points, rgb, valid, **kw)


def zoomed_views(cams: camlib.VirtualCamera, points: jax.Array, rgb: jax.Array, valid: jax.Array,
                 centre: jax.Array, scale: float = 4.0, **kw) -> tuple[camlib.VirtualCamera, Views]:
    """Stage 2: (the zoomed cameras, their views) of `cams` around `centre` ([3], cube frame,
    e.g. stage 1's `heatmaps_to_point`), the cloud scaled by `scale` about it as in RVT-2; the
    xyz channels hold scale * (p - centre)."""
    zc = camlib.zoom(cams, centre, scale)
    xyz = jnp.asarray(scale, jnp.float32) * (points - jnp.asarray(centre, jnp.float32))
    return zc, render_views(zc, points, rgb, valid, xyz=xyz, **kw)


def dynamic_view(points: jax.Array, rgb: jax.Array, valid: jax.Array, wrist_cam2world: jax.Array,
                 fov: float = 90.0, size: int = camlib.DEFAULT_SIZE, bounds=cl.SCENE_BOUNDS,
                 **kw) -> tuple[camlib.VirtualCamera, Views]:
    """The egocentric view: (the perspective camera at the wrist pose (world metres, OpenCV
    cam2world [4, 4]) with field of view `fov` degrees, its views [1, size, size, 10])."""
    cam = camlib.dynamic_camera(wrist_cam2world, fov, size, bounds)
    return cam, render_views(cam, points, rgb, valid, **kw)
