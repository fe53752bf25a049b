"""The world point cloud: fuse RGB-D cameras, crop to the scene bounds, normalise to the cube.

Two frames appear in cpjax/render:
  world   metres, RLBench's frame (DESIGN.md), what cameras and actions are given in;
  cube    the scene bounds mapped into [-1, 1]^3 by one isotropic scale about their centre:
          cube = (world - centre) / half, half = the largest extent / 2. With the default
          SCENE_BOUNDS every extent is 1 m, so one cube unit is 0.5 m and the cube is exactly
          the bounds. Virtual cameras, renders and heatmaps all live in the cube frame.

Every function works on one sample; `jax.vmap` over a batch.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import geometry as geo
from cpjax.schema import SCENE_BOUNDS


class Cloud(NamedTuple):
    """A point cloud of N points (N fixed: invalid points are masked, never removed).

    xyz: float32 [N, 3] positions (world metres from `fuse`; `to_cube` gives cube units).
    rgb: float32 [N, 3] colours in [0, 1]. valid: bool [N], a camera hit inside the bounds.
    """

    xyz: jax.Array
    rgb: jax.Array
    valid: jax.Array


def check_bounds(bounds, name: str = "bounds") -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of a static 6-tuple (x_min, y_min, z_min, x_max, y_max, z_max);
    ValueError naming `name` if it is not 6 finite numbers with min < max."""
    b = np.asarray(bounds, np.float64)
    if b.shape != (6,) or not np.all(np.isfinite(b)) or not np.all(b[:3] < b[3:]):
        raise ValueError(f"{name} must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max) with min < max, got {bounds!r}")
    return b[:3], b[3:]


def cube_frame(bounds=SCENE_BOUNDS) -> tuple[np.ndarray, float]:
    """(centre (3,) metres, half-extent metres) of the world -> cube map of `bounds`."""
    lo, hi = check_bounds(bounds)
    return ((lo + hi) / 2.0).astype(np.float32), float(np.max(hi - lo) / 2.0)


def normalise(points: jax.Array, bounds=SCENE_BOUNDS) -> jax.Array:
    """World metres (..., 3) -> cube units (..., 3); the bounds land inside [-1, 1]^3."""
    centre, half = cube_frame(bounds)
    return (points - centre) * np.float32(1.0 / half)


def denormalise(points: jax.Array, bounds=SCENE_BOUNDS) -> jax.Array:
    """Cube units (..., 3) -> world metres (..., 3), the inverse of `normalise`."""
    centre, half = cube_frame(bounds)
    return points * np.float32(half) + centre


def in_bounds(points: jax.Array, bounds=SCENE_BOUNDS) -> jax.Array:
    """bool (...): the world point (..., 3) is finite and inside `bounds` (inclusive)."""
    lo, hi = check_bounds(bounds)
    lo, hi = lo.astype(np.float32), hi.astype(np.float32)
    return jnp.all((points >= lo) & (points <= hi), axis=-1)  # NaN compares False: out


def crop(cloud: Cloud, bounds=SCENE_BOUNDS) -> Cloud:
    """The cloud with points outside `bounds` (or not finite) marked invalid; the positions of
    invalid points are zeroed so no NaN or inf can reach a render or a reduction."""
    valid = cloud.valid & in_bounds(cloud.xyz, bounds)
    return Cloud(jnp.where(valid[:, None], cloud.xyz, 0.0), cloud.rgb, valid)


def to_cube(cloud: Cloud, bounds=SCENE_BOUNDS) -> Cloud:
    """The cloud with its positions normalised into the cube frame (invalid points at 0)."""
    return Cloud(jnp.where(cloud.valid[:, None], normalise(cloud.xyz, bounds), 0.0), cloud.rgb, cloud.valid)


def is_empty(cloud: Cloud) -> jax.Array:
    """bool scalar: no valid point (the views of such a cloud are blank)."""
    return ~jnp.any(cloud.valid)


def fuse(rgb: jax.Array, depth: jax.Array, K: jax.Array, cam2world: jax.Array, bounds=SCENE_BOUNDS) -> Cloud:
    """One world point cloud from C RGB-D cameras (the simulator's `Frames` / `Observation`).

    rgb: [C, H, W, 3], uint8 (0..255) or float in [0, 1]. depth: [C, H, W] metres along the
    optical axis, 0 where nothing was hit. K: [C, 3, 3] intrinsics. cam2world: [C, 4, 4]
    OpenCV camera-to-world. Pixel centres sit at (col + 0.5, row + 0.5), the simulator's rule.
    bounds: crop to these world bounds (None: keep every hit, e.g. to augment before cropping).
    Returns a `Cloud` of N = C * H * W points in world metres, in camera-major, row-major
    order; valid = hit (depth > 0, finite) and inside the bounds. 4 cameras at 128x128 give
    65,536 points.
    """
    if depth.ndim != 3:
        raise ValueError(f"depth must be [C, H, W], got shape {tuple(depth.shape)}")
    c, h, w = depth.shape
    if rgb.shape != (c, h, w, 3):
        raise ValueError(f"rgb must be [C, H, W, 3] = {(c, h, w, 3)} to match depth, got shape {tuple(rgb.shape)}")
    if K.shape != (c, 3, 3):
        raise ValueError(f"K must be [C, 3, 3] = {(c, 3, 3)}, got shape {tuple(K.shape)}")
    if cam2world.shape != (c, 4, 4):
        raise ValueError(f"cam2world must be [C, 4, 4] = {(c, 4, 4)}, got shape {tuple(cam2world.shape)}")
    depth = jnp.asarray(depth, jnp.float32)
    xyz = jax.vmap(geo.unproject_depth)(jnp.asarray(K, jnp.float32), jnp.asarray(cam2world, jnp.float32), depth)
    colour = jnp.asarray(rgb, jnp.float32) / 255.0 if rgb.dtype == np.uint8 else jnp.asarray(rgb, jnp.float32)
    hit = (depth > 0) & jnp.isfinite(depth)
    cloud = Cloud(xyz.reshape(-1, 3), jnp.clip(colour.reshape(-1, 3), 0.0, 1.0), hit.reshape(-1))
    if bounds is None:
        ok = cloud.valid & jnp.all(jnp.isfinite(cloud.xyz), axis=-1)
        return Cloud(jnp.where(ok[:, None], cloud.xyz, 0.0), cloud.rgb, ok)
    return crop(cloud, bounds)
