"""The evaluation's clip buffer: the last T recorded instants of every camera, kept in the
rollout state so a dual-stream policy reads its dynamic clip with the policy in the loop.

A fixed-size ring (static shapes, one jitted program): it starts as the first observation T
times, and after each executed motion the motion's recorded frames are appended and the
oldest dropped, so before keyframe k it holds what `cpjax.train.data.load_clip_frames` gives
the training sample of keyframe k: the T instants up to the observation, oldest first, the
first observation repeated where there are fewer. The virtual camera follows the wrist along
the same instants (`render.egocentric.virtual_poses`, continued from the ring's last pose),
turned by the episode's look offset. It holds the cameras' pixels at the egocentric camera's
stride (`render.egocentric.subsample_cameras`), as the training clips' table does. Written
for one environment; vmap it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cpjax.nets.dynamic import ClipFrames
from cpjax.render import egocentric as eg

LOOK_TAG = 26  # an evaluation episode's look offset: its key folded with this (training: egocentric.video_key)


def ring_start(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, key: jax.Array,
               length: int, ego: eg.EgoConfig, record_every: int) -> ClipFrames:
    """The ring before keyframe 0: the first observation (rgb uint8 [4, H, W, 3], depth
    [4, H, W], intrinsics [4, 3, 3], cam2world [4, 4, 4]) `length` times, its virtual pose
    the wrist's target (no lag yet). key: the episode's (its look offset)."""
    cam2world = jnp.asarray(cam2world, jnp.float32)
    rgb, depth, intrinsics = eg.subsample_cameras(rgb, jnp.asarray(depth, jnp.float32), intrinsics, ego.stride)
    virtual = eg.virtual_poses(cam2world[None, eg.WRIST], record_every, ego, jax.random.fold_in(key, LOOK_TAG))
    rep = lambda x: jnp.broadcast_to(x[None], (length, *x.shape))  # noqa: E731
    return ClipFrames(rep(rgb), rep(jnp.asarray(depth, jnp.float32)), rep(intrinsics), rep(cam2world), rep(virtual[0]))


def ring_push(ring: ClipFrames, rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array,
              key: jax.Array, ego: eg.EgoConfig, record_every: int, stride: int | None = None) -> ClipFrames:
    """The ring after a motion whose recorded frames are rgb uint8 [M, 4, H, W, 3], depth
    [M, 4, H, W], intrinsics [M, 4, 3, 3], cam2world [M, 4, 4, 4] (`rollout.MotionFrames`, in
    time order): the last `length` of the ring's frames and these. stride: the subsampling
    still to do to reach the egocentric camera's pixels (default ego.stride, for full frames;
    1 for frames the simulator already cast at ego.stride, sim.record_stride)."""
    length = ring.rgb.shape[0]
    cam2world = jnp.asarray(cam2world, jnp.float32)
    stride = ego.stride if stride is None else stride
    rgb, depth, intrinsics = eg.subsample_cameras(rgb, jnp.asarray(depth, jnp.float32), intrinsics, stride)
    start = ring.virtual[-1, :3, 3]  # where the follow was
    virtual = eg.virtual_poses(cam2world[:, eg.WRIST], record_every, ego, jax.random.fold_in(key, LOOK_TAG), start=start)
    new = ClipFrames(rgb, jnp.asarray(depth, jnp.float32), intrinsics, cam2world, virtual)
    return jax.tree.map(lambda old, x: jnp.concatenate([old, x.astype(old.dtype)])[-length:], ring, new)


__all__ = ["LOOK_TAG", "ring_push", "ring_start"]
