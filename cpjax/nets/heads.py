"""Action heads over stage 2's views: pooled view features, autoregressive rotation bins,
gripper and collision.

Each view contributes three feature vectors of its coarse feature map F [g, g, C]:
max over pixels (global), the heatmap-weighted sum sum(F * softmax(H)) (where the view looks),
and F bilinearly sampled at the point's projection (local: the ground truth while training,
the predicted point at inference, as in RVT-2). Rotation is predicted x first, then y given x,
then z given x and y; teacher forcing feeds the true bins while training.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.nets import layers
from cpjax.nets.mvt import NetConfig


class HeadParams(NamedTuple):
    trunk1: layers.Linear  # 3 V C -> H
    trunk2: layers.Linear  # H -> H
    rot_x: layers.Linear  # H -> R
    rot_y: layers.Linear  # H + R -> R
    rot_z: layers.Linear  # H + 2R -> R
    gripper: layers.Linear  # H -> 2
    collision: layers.Linear  # H -> 2


def init_heads(key: jax.Array, cfg: NetConfig, n_views: int = 3, extra: int = 0) -> HeadParams:
    """The heads over n_views static views' pooled features (3 C each) and `extra` more input
    features (the dynamic view's, `cpjax.nets.dynamic.pool`)."""
    ks = jax.random.split(key, 7)
    h, r = cfg.head_hidden, cfg.rot_bins
    return HeadParams(
        trunk1=layers.init_linear(ks[0], 3 * n_views * cfg.im_channels + extra, h),
        trunk2=layers.init_linear(ks[1], h, h),
        rot_x=layers.init_linear(ks[2], h, r),
        rot_y=layers.init_linear(ks[3], h + r, r),
        rot_z=layers.init_linear(ks[4], h + 2 * r, r),
        gripper=layers.init_linear(ks[5], h, 2),
        collision=layers.init_linear(ks[6], h, 2),
    )


def bilinear(fmap: jax.Array, uv: jax.Array) -> jax.Array:
    """Sample fmap [h, w, C] at uv (2,) (column, row; pixel centres at integers), clamped at
    the border. Returns [C].

    Not `render.heatmap.bilinear`: that one fades to 0 beyond the border (right for heatmap
    scores, where off-image means no evidence), while a feature read just off the view should
    be the border's. All C channels share one set of weights and indices."""
    h, w, _ = fmap.shape
    u = jnp.clip(uv[0], 0.0, w - 1.0)
    v = jnp.clip(uv[1], 0.0, h - 1.0)
    u0, v0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    u1, v1 = jnp.minimum(u0 + 1, w - 1), jnp.minimum(v0 + 1, h - 1)
    fu, fv = (u - u0)[None], (v - v0)[None]
    top = fmap[v0, u0] * (1 - fu) + fmap[v0, u1] * fu
    bot = fmap[v1, u0] * (1 - fu) + fmap[v1, u1] * fu
    return top * (1 - fv) + bot * fv


def pool_features(feats: jax.Array, heatmap: jax.Array, uv: jax.Array, patch: int) -> jax.Array:
    """feats [B, V, g, g, C], heatmap logits [B, V, S, S], uv [B, V, 2] full-resolution pixels
    -> [B, 3 V C]: per view max, heatmap-weighted sum and local features."""
    b, v, g, _, c = feats.shape
    prob = jax.nn.softmax(heatmap.reshape(b, v, -1), axis=-1).reshape(b, v, g, patch, g, patch)
    prob = jnp.sum(prob, axis=(3, 5)).astype(feats.dtype)  # [B, V, g, g], the heat of each patch
    glob = jnp.max(feats, axis=(2, 3))  # [B, V, C]
    weighted = jnp.einsum("bvij,bvijc->bvc", prob, feats)
    coarse_uv = (uv + 0.5) / patch - 0.5  # full-resolution pixel -> coarse pixel
    local = jax.vmap(jax.vmap(bilinear))(feats, coarse_uv.astype(feats.dtype))  # [B, V, C]
    return jnp.concatenate([glob, weighted, local], axis=-1).reshape(b, -1)


class HeadOut(NamedTuple):
    rot: jax.Array  # [B, 3, R] logits
    gripper: jax.Array  # [B, 2]
    collision: jax.Array  # [B, 2]


def heads(p: HeadParams, pooled: jax.Array, cfg: NetConfig, rot_bins: jax.Array | None = None) -> HeadOut:
    """pooled [B, 3 V C (+ the dynamic view's)]; rot_bins [B, 3] int for teacher forcing (None: each axis conditions
    on the previous axes' argmax, for inference)."""
    p = layers.cast(p, pooled.dtype)
    h = jax.nn.gelu(layers.linear(p.trunk1, pooled))
    h = jax.nn.gelu(layers.linear(p.trunk2, h))
    r = cfg.rot_bins
    onehot = lambda i: jax.nn.one_hot(i, r, dtype=h.dtype)  # noqa: E731
    lx = layers.linear(p.rot_x, h)
    bx = rot_bins[:, 0] if rot_bins is not None else jnp.argmax(lx, axis=-1)
    ly = layers.linear(p.rot_y, jnp.concatenate([h, onehot(bx)], axis=-1))
    by = rot_bins[:, 1] if rot_bins is not None else jnp.argmax(ly, axis=-1)
    lz = layers.linear(p.rot_z, jnp.concatenate([h, onehot(bx), onehot(by)], axis=-1))
    f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
    return HeadOut(f32(jnp.stack([lx, ly, lz], axis=1)), f32(layers.linear(p.gripper, h)),
                   f32(layers.linear(p.collision, h)))
