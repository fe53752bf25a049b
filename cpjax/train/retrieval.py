"""Cross-view retrieval of keypoint features: what L_cgc trains, measured on held-out demos.

For every held-out sample, stage 1's views as inference builds them (no augmentation), their
exact keypoints (`step.keypoint_config`, the training rule) and the features there. For each
pair v_p -> v_(p+1) of the closed loop and each keypoint i valid in both views (a query), the
gallery is every keypoint valid in v_(p+1), ranked by the cosine of its feature with the
query's:

- top-1: the gallery's best is keypoint i itself;
- top-1 within zeta: the best lies within train.cgc_zeta of i in 3D (the same surface, which
  L_cgc neither rewards nor punishes: its negatives are farther than zeta);
- AP: L_cgc's ranking made hard, 1 / (1 + the negatives, keypoints farther than zeta, that
  outrank i), the limit of SmoothAP as tau -> 0 with its single positive.

Means run over queries, per pair, then over the three pairs (the loop). Two feature sets: the
encoder's output sampled at the keypoints (`encoder`, in every variant), and, for a variant
trained with L_cgc, the feature conv's output on it (`conv`, what L_cgc reads). Impure only in
the CLI: `python -m cpjax.train.retrieval --ckpt RUN --data DIR` prints one line of JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import cli
from cpjax import config as cfgmod
from cpjax.geometry import normalize
from cpjax.nets import mvt, policy
from cpjax.render import cameras as camlib
from cpjax.render import keypoints as kplib
from cpjax.train import checkpoint, data, inputs
from cpjax.train.loop import CKPT_NAME
from cpjax.train.state import init_state
from cpjax.train.step import keypoint_config


def pair_retrieval(query: jax.Array, gallery: jax.Array, points: jax.Array, q_valid: jax.Array,
                   g_valid: jax.Array, zeta: float) -> jax.Array:
    """One pair's sums over its queries: float32 [4] = (queries, top-1 hits, top-1 hits
    within zeta, sum of AP). query, gallery [M, D] the keypoints' features in the two views;
    points [M, 3]; q_valid [M] valid in both views; g_valid [M] valid in the gallery's view."""
    sim = normalize(query, -1) @ normalize(gallery, -1).T  # [M(query), M(gallery)]
    sim = jnp.where(g_valid[None, :], sim, -jnp.inf)
    best = jnp.argmax(sim, -1)  # [M]
    m = query.shape[0]
    dist = jnp.linalg.norm(points[:, None] - points[None, :], axis=-1)  # [M, M]
    own = jnp.diagonal(sim)
    neg = g_valid[None, :] & (dist > zeta) & ~jnp.eye(m, dtype=bool)
    ap = 1.0 / (1.0 + jnp.sum(neg & (sim > own[:, None]), -1))
    qf = q_valid.astype(jnp.float32)
    hit = (best == jnp.arange(m)).astype(jnp.float32)
    near = (dist[jnp.arange(m), best] <= zeta).astype(jnp.float32)
    return jnp.stack([jnp.sum(qf), jnp.sum(qf * hit), jnp.sum(qf * near), jnp.sum(qf * ap)])


def loop_retrieval(feats: jax.Array, kp: kplib.Keypoints, zeta: float) -> jax.Array:
    """One sample's sums for the pairs (v1 -> v2, v2 -> v3, v3 -> v1): float32 [3, 4], as
    `pair_retrieval`. feats [3, M, D]."""
    nxt = jnp.array([1, 2, 0])
    return jax.vmap(pair_retrieval, (0, 0, None, 0, 0, None))(
        feats, feats[nxt], kp.points, kp.valid & kp.valid[nxt], kp.valid[nxt], zeta)


def _batch_sums(params, obs, tokens, mask, keep, key, cfg) -> dict:
    """{feature set: [3, 4] sums over the batch's samples where `keep` [B]}: views without
    augmentation, exact keypoints, stage 1's encoder output (and the conv's on it, given
    params.cgc1)."""
    net = cfg.net
    inp = jax.vmap(lambda o: inputs.views(o, cfg))(obs)
    kcfg = dataclasses.replace(keypoint_config(cfg), mode="exact")
    cams = camlib.static_cameras(net.image_size)
    b = tokens.shape[0]
    kp = jax.vmap(lambda k, im: kplib.keypoints(k, im, cams, kcfg))(jax.random.split(key, b), inp.views.images)
    lang = policy.encode(params, tokens, mask, net)
    enc = mvt.mvt(params.stage1, inp.views.images, policy.proprio_input(inp.proprio, net), lang, mask, net).encoded
    sets = {"encoder": policy.sample_features(enc, kp.uv, net.patch)}
    if params.cgc1 is not None:
        sets["conv"] = policy.keypoint_features(params.cgc1, enc, kp.uv, net.patch)
    zeta = cfg.train.cgc_zeta
    w = keep.astype(jnp.float32)[:, None, None]
    return {k: jnp.sum(w * jax.vmap(lambda f, p: loop_retrieval(f, p, zeta))(f, kp), 0) for k, f in sets.items()}


def summarise(sums: np.ndarray) -> dict:
    """The figures of [3, 4] sums: per pair and over the loop (the mean of the pairs)."""
    n = np.maximum(sums[:, 0], 1.0)
    per = {"top1": sums[:, 1] / n, "top1_within_zeta": sums[:, 2] / n, "ap": sums[:, 3] / n}
    out = {k: round(float(np.mean(v)), 4) for k, v in per.items()}
    out["pairs"] = {name: {k: round(float(v[p]), 4) for k, v in per.items()} | {"queries": int(sums[p, 0])}
                    for p, name in enumerate(("v1->v2", "v2->v3", "v3->v1"))}
    return out


def retrieval(params, cfg, samples, batch: int = 16, seed: int = 0) -> dict:
    """{feature set: summarise(...)} over every sample (host arrays [N, ...]) in batches of
    `batch` (the last padded with repeats, which are not counted); the keypoints' scores are
    drawn from `seed`, the same for every checkpoint."""
    fn = jax.jit(lambda p, o, t, m, w, k: _batch_sums(p, o, t, m, w, k, cfg))
    n = int(samples.tokens.shape[0])
    total = None
    for lo in range(0, n, batch):
        at = np.arange(lo, lo + batch)
        chunk = jax.tree.map(lambda x: jnp.asarray(x[np.minimum(at, n - 1)]), samples)
        sums = fn(params, chunk.obs, chunk.tokens, chunk.token_mask, jnp.asarray(at < n),
                  jax.random.fold_in(jax.random.PRNGKey(seed), lo))
        total = sums if total is None else jax.tree.map(jnp.add, total, sums)
    return {k: summarise(np.asarray(v)) for k, v in total.items()}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.train.retrieval",
                                description="cross-view keypoint retrieval of a checkpoint's features on held-out demos")
    p.add_argument("--ckpt", required=True, help="a checkpoint directory (RUN/checkpoint) or a run directory")
    p.add_argument("--data", required=True, help="the demo dataset")
    p.add_argument("--first", type=cfgmod.integer, default=None,
                   help="first held-out demo a task (default: the checkpoint's train.episodes)")
    p.add_argument("--count", type=cfgmod.integer, default=None, help="demos a task (default: train.val_episodes)")
    return p


def _main(args) -> int:
    ckpt = Path(args.ckpt)
    if (ckpt / CKPT_NAME / "meta.json").exists():
        ckpt = ckpt / CKPT_NAME
    cfg = checkpoint.config_of(ckpt)
    first = cfg.train.episodes if args.first is None else cfgmod.check_flag("--first", args.first, cfgmod.Range(0))
    count = cfg.train.val_episodes if args.count is None else args.count
    cfgmod.check_flag("--count", count, cfgmod.EPISODES)
    state = checkpoint.restore(ckpt, init_state(cfg), cfg, only="net.")
    samples, _ = data.load_samples(args.data, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab,
                                   checkpoint.read_vocab(ckpt), episodes=(first, first + count))
    out = {"ckpt": str(ckpt), "variant": cfg.variant, "samples": int(samples.tokens.shape[0]),
           **retrieval(state.params, cfg, samples)}
    print(json.dumps(out))
    return 0


def main(argv=None) -> int:
    return cli.run(_main, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
