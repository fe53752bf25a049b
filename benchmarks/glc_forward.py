"""GLC's forward time (the dynamic-view stream's inference) against the paper's figure.

The paper (appendix, "Time Efficiency"): the dynamic-view stream takes 2.48e-3 min = 149 ms at
batch 512 on an NVIDIA A800, averaged over 20 trials. This times `glc.glc` at a GLC size (default
paper: MViT-B, 8 frames of 256 x 256 RGB-D) on random clips, float32 and bfloat16, the batch
run whole or, where it does not fit, in equal chunks under lax.map (the chunk is reported).

    python benchmarks/glc_forward.py [--size paper] [--batch 512] [--chunks 1,2,4,8] [--iters 20] --out r.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import numpy as np

from cpjax.nets import glc as glclib

PAPER_MS = 149.0  # 2.48e-3 min at batch 512 on an A800 (the paper's appendix)


def forward(cfg: glclib.GLCConfig, chunks: int):
    """jit(params, clips [B, F, S, S, C]) -> saliency, the batch in `chunks` sequential parts."""
    def one(p, x):
        return glclib.glc(p, x, cfg).saliency

    def fn(p, x):
        if chunks == 1:
            return one(p, x)
        parts = x.reshape(chunks, x.shape[0] // chunks, *x.shape[1:])
        return jax.lax.map(lambda c: one(p, c), parts).reshape(x.shape[0], *cfg.saliency_shape[1:])

    return jax.jit(fn)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="paper", choices=tuple(glclib.GLC_SIZES))
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--chunks", default="1,2,4,8", help="tried in order until one fits")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--dtypes", default="bf16,f32")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    res = {"device": jax.devices()[0].device_kind, "size": a.size, "batch": a.batch, "paper_ms": PAPER_MS,
           "paper_device": "NVIDIA A800", "runs": []}
    for dt in a.dtypes.split(","):
        cfg = dataclasses.replace(glclib.GLC_SIZES[a.size], in_channels=4, bf16=(dt == "bf16"))
        params = glclib.init_glc(jax.random.PRNGKey(0), cfg)
        x = jax.random.uniform(jax.random.PRNGKey(1), (a.batch, cfg.frames, cfg.image_size, cfg.image_size, 4))
        for chunks in (int(c) for c in a.chunks.split(",")):
            if a.batch % chunks:
                continue
            fn = forward(cfg, chunks)
            try:
                t = time.perf_counter()
                jax.block_until_ready(fn(params, x))
                compile_s = time.perf_counter() - t
            except Exception as e:  # noqa: BLE001  (out of memory: try smaller chunks)
                print(f"{dt} chunks {chunks}: {type(e).__name__}: {str(e).splitlines()[0][:200]}", file=sys.stderr)
                continue
            times = []
            for _ in range(a.iters):
                t = time.perf_counter()
                jax.block_until_ready(fn(params, x))
                times.append(time.perf_counter() - t)
            ms = 1e3 * float(np.mean(times))
            run = {"dtype": dt, "chunks": chunks, "compile_s": round(compile_s, 1), "mean_ms": round(ms, 1),
                   "median_ms": round(1e3 * float(np.median(times)), 1), "vs_paper": round(ms / PAPER_MS, 2)}
            res["runs"].append(run)
            print(json.dumps(run), flush=True)
            with open(a.out, "w") as f:  # after every run: a job killed at its time limit keeps what it measured
                json.dump(res, f, indent=1)
            break
        del params, x
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    return 0 if res["runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
