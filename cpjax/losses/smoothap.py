"""SmoothAP between two views' keypoint features, and the cyclic geometric consistency loss.

For the same M 3D keypoints seen in view p (query) and view q (target), with L2-normalised
features f^p, f^q and 3D positions p_i (the paper's eq. for SmoothAP(v_p -> v_q)):

    D_ij  = f_j^q . f_i^p - f_i^q . f_i^p      (how far target j outranks i's true match)
    G(x)  = sigmoid(x / tau)                    (a soft "j ranks above the positive")
    pos(i) = {i},  neg(i) = {j != i : valid j, ||p_i - p_j|| > zeta}
    AP_i  = (1 + sum_pos G(D_ij)) / (1 + sum_pos G(D_ij) + sum_neg G(D_ij))

and SmoothAP is the mean of AP_i over the valid i. Since D_ii = 0, the positive term is always
G(0) = 1/2, so AP_i = 1.5 / (1.5 + sum_neg G): in (0, 1], and 1 only when every negative
ranks far below the match. (Brown et al.'s SmoothAP leaves a positive's own term out, which
would give 1 / (1 + sum_neg G); we follow the paper's formula as written.) Keypoints closer
than zeta to i are neither positive nor negative: they are the same surface, not a mistake.

L_cgc = 1 - mean_p SmoothAP(v_p -> v_(p+1 mod N)): the closed loop v1 -> v2 -> ... -> vN -> v1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.geometry import normalize, safe_norm


class APResult(NamedTuple):
    """A SmoothAP value (or loss) with a flag telling whether any keypoint took part.

    value: float32 []; 0 when has_valid is False (nothing to rank: no signal, no gradient).
    has_valid: bool []; False when no keypoint was valid, so callers can leave it out of means.
    """

    value: jax.Array
    has_valid: jax.Array


def _unit(x: jax.Array) -> jax.Array:
    """L2-normalise rows, overflow-safe: scale by the row's max |x| first (normalisation is
    scale-invariant), so features like 1e30 don't square to inf; zero rows stay zero."""
    m = jnp.max(jnp.abs(x), axis=-1, keepdims=True)
    return normalize(x / jnp.where(m > 0, m, 1.0), axis=-1)


def smooth_ap(
    query: jax.Array,
    target: jax.Array,
    points: jax.Array,
    valid: jax.Array,
    tau: float = 0.01,
    zeta: float = 0.1,
) -> APResult:
    """SmoothAP(view p -> view q) over M keypoints.

    query:  (M, D) features of the keypoints in view p (any scale; L2-normalised here).
    target: (M, D) features of the same keypoints, same order, in view q.
    points: (M, 3) their 3D positions (metres; world or normalised cube, matching zeta).
    valid:  (M,) bool; an invalid keypoint is neither a query nor a negative.
    tau: sigmoid temperature; zeta: distance beyond which another keypoint is a negative.
    Returns APResult(value in (0, 1] (0 if no keypoint is valid), has_valid). Finite for any
    finite input, and so is its gradient: sigmoid is evaluated in its stable form and every
    division has a denominator >= 1.
    """
    q = _unit(query.astype(jnp.float32))  # [M, D]
    t = _unit(target.astype(jnp.float32))  # [M, D]
    sim = jnp.einsum("id,jd->ij", q, t)  # [M(query i), M(target j)]: f_i^p . f_j^q
    d = sim - jnp.diagonal(sim)[:, None]  # D_ij, with D_ii = 0
    g = jax.nn.sigmoid(d / tau)  # [M, M]

    m = valid.shape[0]
    eye = jnp.eye(m, dtype=bool)
    dist = safe_norm(points[:, None, :] - points[None, :, :], axis=-1)  # [M, M]
    neg = valid[None, :] & ~eye & (dist > zeta)  # [M, M]
    pos_sum = jnp.diagonal(g)  # [M], the single positive {i}
    neg_sum = jnp.sum(jnp.where(neg, g, 0.0), axis=1)  # [M]
    ap = (1.0 + pos_sum) / (1.0 + pos_sum + neg_sum)  # [M]

    n_valid = jnp.sum(valid)
    value = jnp.sum(jnp.where(valid, ap, 0.0)) / jnp.maximum(n_valid, 1)
    return APResult(value=value, has_valid=n_valid > 0)


def cycle_ap(
    feats: jax.Array,
    points: jax.Array,
    valid: jax.Array,
    tau: float = 0.01,
    zeta: float = 0.1,
) -> APResult:
    """SmoothAP(v_p -> v_(p+1) mod N) of every pair of the closed loop, the parts of L_cgc.

    feats (N, M, D), points (M, 3), valid (N, M) as `cgc_loss` takes them. Returns APResult
    with value [N] (pair p is v_p -> v_(p+1 mod N), over the keypoints valid in both) and
    has_valid [N].
    """
    nxt = jnp.roll(jnp.arange(feats.shape[0]), -1)  # [N]: p -> (p + 1) mod N
    pair_valid = valid & valid[nxt]  # [N, M]
    return jax.vmap(smooth_ap, in_axes=(0, 0, None, 0, None, None))(feats, feats[nxt], points, pair_valid, tau, zeta)


def cgc_loss(
    feats: jax.Array,
    points: jax.Array,
    valid: jax.Array,
    tau: float = 0.01,
    zeta: float = 0.1,
) -> APResult:
    """The cyclic geometric consistency loss L_cgc = 1 - mean_p SmoothAP(v_p -> v_(p+1) mod N).

    feats:  (N, M, D) features of the M keypoints in each of N views (keypoint i is the same
            3D point in every view).
    points: (M, 3) the keypoints' 3D positions.
    valid:  (N, M) bool, keypoint i seen in view n. Pair (p, p+1) uses the keypoints valid in
            both views.
    Returns APResult(loss in [0, 1), has_valid). The mean runs over the pairs that have a
    valid keypoint, so an empty pair does not pull the loss up to 1; with none at all the loss
    is 0 (no gradient) and has_valid is False. For a batch, vmap and weight by has_valid.
    """
    return loss_of_pairs(cycle_ap(feats, points, valid, tau, zeta))


def loss_of_pairs(per_pair: APResult) -> APResult:
    """L_cgc from `cycle_ap`'s per-pair SmoothAP (value and has_valid [..., N]): 1 - the mean
    over the pairs that have a valid keypoint, 0 (has_valid False) where none has one."""
    w = per_pair.has_valid.astype(jnp.float32)  # [..., N]
    n_pairs = jnp.sum(w, -1)
    mean_ap = jnp.sum(w * per_pair.value, -1) / jnp.maximum(n_pairs, 1.0)
    loss = jnp.where(n_pairs > 0, 1.0 - mean_ap, 0.0)
    return APResult(value=loss, has_valid=n_pairs > 0)
