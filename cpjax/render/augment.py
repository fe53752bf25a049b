"""SE(3) augmentation of a point cloud and its target keypose together (RVT-2 / PerAct's).

One rigid transform a sample: a yaw (rotation about the vertical axis) through the action's
translation, then a translation. It moves the cloud's points, the action translation and the
action orientation (the yaw composed on the left, in the world frame), so the target stays on
the same surface point of the augmented scene; the rotation bins are recomputed from the
augmented quaternion. As in RVT-2: shifts up to +-12.5 cm per axis, yaw up to +-45 degrees,
and the shift is drawn so the augmented target stays inside the scene bounds (RVT-2 redraws
until it does; here the draw is uniform over the allowed interval, with no loop). Points the
transform pushes out of the bounds become invalid.

`fold_yaw` then brings an augmented orientation back into the range a task's expert uses when
the task is symmetric under part of a turn (a half turn for a pusher, a quarter for a square
block): without it the same augmented scene is labelled with yaws 90 or 180 degrees apart,
depending on the draw.

Everything is in WORLD metres, before `normalise`. Augment before cropping (fuse with
bounds=None) so points the transform brings into the bounds are kept, as RVT-2 augments the
full cloud. Apply `transform` to anything else that must move with the scene, e.g. the wrist
camera's cam2world before building the dynamic view.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.render import cloud as cl

# Re-exported for the training loop: the rotation target of an (augmented) keypose.
quat_to_euler_bins = geo.quat_to_euler_bins

MAX_SHIFT = 0.125  # m per axis
MAX_YAW = math.radians(45.0)
NUM_ROT_BINS = 72


class Augmented(NamedTuple):
    """points: [N, 3] world metres. valid: bool [N]. translation: [3]. quat: [4] (w, x, y, z).
    rot_bins: int32 [3] Euler x, y, z bins of quat. transform: [4, 4] the world-frame rigid
    transform applied (points' = transform @ points)."""

    points: jax.Array
    valid: jax.Array
    translation: jax.Array
    quat: jax.Array
    rot_bins: jax.Array
    transform: jax.Array


def yaw_shift_transform(yaw: jax.Array, shift: jax.Array, pivot: jax.Array) -> jax.Array:
    """[4, 4]: p -> Rz(yaw) (p - pivot) + pivot + shift."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    r = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    t = pivot - r @ pivot + shift
    return jnp.eye(4, dtype=jnp.float32).at[:3, :3].set(r).at[:3, 3].set(t)


def fold_yaw(quat: jax.Array, period: jax.Array) -> jax.Array:
    """The orientation turned about the world z by the multiple of `period` that brings its
    extrinsic-xyz yaw into [-period / 2, period / 2). quat: [4] (w, x, y, z); period: radians
    (2 pi leaves every yaw as it is, up to the sign of the quaternion). Returns [4], w >= 0.

    Turning by k periods about the world z adds k periods to the yaw and keeps the other two
    angles (R = Rz(c) Ry(b) Rx(a)), so only the z bin changes.
    """
    yaw = geo.quat_to_euler_xyz(quat)[2]
    return _turned(quat, -jnp.floor((yaw + period / 2) / period) * period)


def move_pose(transform: jax.Array, position: jax.Array, quat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A pose carried by an augmentation's yaw-and-shift `transform` ([4, 4], Augmented.transform)
    as the scene is: position [3] world metres, quat [4] (w, x, y, z) turned about the world z
    (composed on the left, as the action's). Returns (position, quat), w >= 0."""
    yaw = jnp.arctan2(transform[1, 0], transform[0, 0])
    return transform[:3, :3] @ position + transform[:3, 3], _turned(quat, yaw)


def _turned(quat: jax.Array, yaw: jax.Array) -> jax.Array:
    """[4] unit quaternion `quat` turned by `yaw` about the world z (composed on the left), w >= 0."""
    q = geo.normalize(geo.quat_mul(geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), yaw), quat))
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def augment(key: jax.Array, points: jax.Array, action_translation: jax.Array, action_quat: jax.Array,
            valid: jax.Array | None = None, *, bounds=cl.SCENE_BOUNDS, max_shift: float = MAX_SHIFT,
            max_yaw: float = MAX_YAW, yaw_resolution: float | None = None, num_bins: int = NUM_ROT_BINS) -> Augmented:
    """Randomly yaw and shift a cloud and its target keypose together (one sample; vmap).

    key: PRNG key. points: [N, 3] world metres. action_translation: [3] world metres.
    action_quat: [4] (w, x, y, z). valid: bool [N] (default all valid). bounds: the scene
    bounds (static) that the target is kept inside and points are cropped to. max_shift:
    metres per axis; max_yaw: radians; yaw_resolution: optional radians to round the yaw to
    (e.g. one 5-degree bin, so bin-centred targets stay bin-centred). Returns `Augmented`.
    """
    cl.check_bounds(bounds)
    if not (max_shift >= 0 and max_yaw >= 0):
        raise ValueError(f"max_shift and max_yaw must be >= 0, got {max_shift!r}, {max_yaw!r}")
    if yaw_resolution is not None and not yaw_resolution > 0:
        raise ValueError(f"yaw_resolution must be > 0 or None, got {yaw_resolution!r}")
    valid = jnp.ones(jnp.shape(points)[:1], bool) if valid is None else valid
    return _augment(key, points, action_translation, action_quat, valid, tuple(float(b) for b in bounds),
                    float(max_shift), float(max_yaw), None if yaw_resolution is None else float(yaw_resolution),
                    int(num_bins))


@functools.partial(jax.jit, static_argnums=(5, 6, 7, 8, 9))
def _augment(key, points, action_translation, action_quat, valid, bounds, max_shift, max_yaw, yaw_resolution, num_bins):
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be [N, 3] (world metres), got shape {tuple(points.shape)}")
    if action_translation.shape != (3,):
        raise ValueError(f"action_translation must be [3], got shape {tuple(action_translation.shape)}")
    if action_quat.shape != (4,):
        raise ValueError(f"action_quat must be [4] (w, x, y, z), got shape {tuple(action_quat.shape)}")
    if valid.shape != points.shape[:1]:
        raise ValueError(f"valid must be [N] = {points.shape[:1]}, got shape {tuple(valid.shape)}")
    lo, hi = cl.check_bounds(bounds)
    k_shift, k_yaw = jax.random.split(key)
    t = jnp.asarray(action_translation, jnp.float32)

    # Shift interval per axis that keeps the target inside the bounds (empty -> no shift).
    a = jnp.maximum(-max_shift, jnp.asarray(lo, jnp.float32) - t)
    b = jnp.minimum(max_shift, jnp.asarray(hi, jnp.float32) - t)
    a, b = jnp.where(a <= b, a, 0.0), jnp.where(a <= b, b, 0.0)
    shift = a + jax.random.uniform(k_shift, (3,)) * (b - a)
    yaw = jax.random.uniform(k_yaw, (), minval=-max_yaw, maxval=max_yaw)
    if yaw_resolution:
        yaw = jnp.round(yaw / yaw_resolution) * yaw_resolution

    tf = yaw_shift_transform(yaw, shift, t)
    new_points = geo.transform_points(tf, jnp.asarray(points, jnp.float32))
    new_valid = valid & cl.in_bounds(new_points, bounds)
    quat = _turned(jnp.asarray(action_quat, jnp.float32), yaw)
    return Augmented(jnp.where(new_valid[:, None], new_points, 0.0), new_valid, t + shift, quat,
                     geo.quat_to_euler_bins(quat, num_bins), tf)
