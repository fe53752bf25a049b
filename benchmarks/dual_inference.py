"""Inference time of a static-only policy (variant A) against the dual-stream one (F) at each
batch: `cpjax.train.inputs.infer` (fusing the cameras, both stages' views and, for F, both
stages' dynamic views rendered from the clip, GLC twice, the four-view searches, the heads),
one jitted program a variant and batch, on synthetic observations (four cameras on a plane,
the clip its frames repeated; the work does not depend on what the cameras see).

The paper (appendix, "Time Efficiency", batch 512 on an A800): static-view stream 82 ms,
dynamic-view stream 149 ms, action head 244 ms.

    python benchmarks/dual_inference.py [--config cpu_tiny] [--batches 1,8] [--iters 5] --out r.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import config as cfgmod
from cpjax import geometry as geo
from cpjax.nets.dynamic import ClipFrames
from cpjax.schema import PROPRIO_SIZE, Observation
from cpjax.train import gaze_presets, inputs, ring
from cpjax.train.state import init_state

PAPER_MS = {"static": 82.0, "dynamic": 149.0, "head": 244.0}  # batch 512, NVIDIA A800


def observation(size: int) -> Observation:
    """Four size x size cameras looking at a plane at z = 0.8 m across the scene."""
    eyes = np.array([[1.3, 0.0, 1.6], [0.2, 0.9, 1.7], [0.2, -0.9, 1.7], [0.6, 0.0, 1.3]])
    k = geo.intrinsics(60.0, size, size)
    c2w = np.stack([geo.look_at(e, (0.25, 0.0, 0.8)) for e in eyes]).astype(np.float32)
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    depth = np.stack([np.maximum((0.8 - c2w[c, 2, 3]) / (rays @ c2w[c, :3, :3].T)[..., 2], 0.0) for c in range(4)])
    rgb = np.random.default_rng(0).integers(0, 255, (4, size, size, 3), dtype=np.uint8)
    proprio = np.zeros(PROPRIO_SIZE, np.float32)
    proprio[4:7], proprio[7] = (0.25, 0.0, 1.3), 1.0
    return Observation(rgb, depth.astype(np.float32), np.broadcast_to(k, (4, 3, 3)).astype(np.float32), c2w, proprio)


def clip_of(ob: Observation, spec, record_every: int) -> ClipFrames:
    """The clip of an episode's first keyframe: its observation T times (`ring.ring_start`'s)."""
    return ring.ring_start(ob.rgb, ob.depth, ob.intrinsics, ob.cam2world, jax.random.PRNGKey(0), spec.glc.frames,
                           spec.ego, record_every)


def time_variant(cfg, batch: int, iters: int) -> dict:
    spec = gaze_presets.dynamic_spec(cfg)
    state = init_state(cfg)
    glc = None if spec is None or spec.trainable else state.frozen
    ob = observation(cfg.sim.scene.image_size)
    obs = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (batch, *np.shape(x))), ob)
    tokens, mask = jnp.zeros((batch, cfg.net.text_len), jnp.int32), jnp.ones((batch, cfg.net.text_len), bool)
    frames = None
    if spec is not None:
        one = clip_of(ob, spec, cfg.sim.control.record_every)
        frames = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), one)
    fn = jax.jit(lambda p, o, t, m, f, g: inputs.infer(p, o, t, m, cfg, f, g).action)
    t0 = time.time()
    jax.block_until_ready(fn(state.params, obs, tokens, mask, frames, glc))
    compile_s = time.time() - t0
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(state.params, obs, tokens, mask, frames, glc))
        times.append(1000 * (time.perf_counter() - t0))
    return {"variant": cfg.variant, "batch": batch, "compile_s": round(compile_s, 1),
            "median_ms": round(float(np.median(times)), 2), "min_ms": round(float(np.min(times)), 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="cpu_tiny", choices=tuple(cfgmod.PRESETS))
    ap.add_argument("--variants", default="A,F")
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    res = {"device": jax.devices()[0].device_kind, "config": a.config, "paper_ms_batch512_a800": PAPER_MS, "runs": []}
    for b in (int(x) for x in a.batches.split(",")):
        for v in a.variants.split(","):
            cfg = cfgmod.apply_overrides(cfgmod.preset(a.config), [f"variant={v}"])
            r = time_variant(cfg, b, a.iters)
            res["runs"].append(r)
            print(json.dumps(r), flush=True)
            with open(a.out, "w") as f:  # after every run: a killed job keeps what it measured
                json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
