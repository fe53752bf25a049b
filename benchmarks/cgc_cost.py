"""Benchmark: what L_cgc costs a train step (variant B against A, same data, one process).

    python benchmarks/cgc_cost.py --config cpu_tiny --batch 8          # CPU
    python benchmarks/cgc_cost.py --config gpu_small --batch 64 --out cgc.json
    python benchmarks/cgc_cost.py --config paper --batch 64 --set net.remat=true

For each of A, B (L_cgc on stage 1) and B with the stage-2 term, the median time of the whole
jitted train step (`benchmarks/train_throughput.py`'s `bench_train`: draw, views, keypoints,
both stages forward and backward, LAMB) over --iters steps, rounds interleaved (A, B, B2, A,
...) so that drift in the machine's speed falls on all three alike, and the ratio of each to A.
Also, jitted apart, the keypoints of a batch's stage-1 views alone. The data are
train_throughput's synthetic observations (a plane through four 128x128 cameras). Writes JSON
naming the device.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _timing import timed  # noqa: E402
from train_throughput import synthetic_samples  # noqa: E402
from cpjax import config as cfgmod  # noqa: E402
from cpjax.render import cameras as camlib  # noqa: E402
from cpjax.render import keypoints as kplib  # noqa: E402
from cpjax.train import data, distributed  # noqa: E402
from cpjax.train import state as statelib  # noqa: E402
from cpjax.train import step as steplib  # noqa: E402

VARIANTS = {"A": [], "B": ["variant=B"], "B_stage2": ["variant=B", "train.cgc_stage2=true"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="cpu_tiny")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--iters", type=int, default=10, help="timed steps a variant, in --rounds rounds")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    base = cfgmod.apply_overrides(cfgmod.preset(args.config), args.set + [f"train.batch={args.batch}", "train.warmup=1"])
    mesh = distributed.make_mesh()
    n_data = 64
    samples = distributed.replicate(jax.tree.map(jnp.asarray, synthetic_samples(
        n_data, text_len=base.net.text_len, text_vocab=base.net.text_vocab)), mesh)
    index = data.TaskIndex(jnp.array([0], jnp.int32), jnp.array([n_data], jnp.int32))

    runs = {}
    for name, sets in VARIANTS.items():
        cfg = cfgmod.apply_overrides(base, sets)
        state = distributed.replicate(statelib.init_state(cfg), mesh)
        step = steplib.make_train_step(cfg, mesh, state.params)
        t0 = time.perf_counter()
        state, m = step(state, samples, index)
        jax.block_until_ready(state)
        runs[name] = {"step": step, "state": state, "times": [], "compile_s": time.perf_counter() - t0}
    per_round = max(1, args.iters // args.rounds)
    for _ in range(args.rounds):
        for r in runs.values():
            for _ in range(per_round):
                t = time.perf_counter()
                r["state"], m = r["step"](r["state"], samples, index)
                jax.block_until_ready(r["state"])
                r["times"].append(time.perf_counter() - t)
            r["metrics"] = {k: float(v) for k, v in m.items() if k.startswith("cgc")}

    res = {"device": jax.devices()[0].device_kind, "devices": jax.device_count(), "jax": jax.__version__,
           "config": base.name, "batch": args.batch, "net": dataclasses.asdict(base.net), "variants": {}}
    a = statistics.median(runs["A"]["times"])
    for name, r in runs.items():
        t = statistics.median(r["times"])
        res["variants"][name] = {"step_s": t, "samples_per_second": args.batch / t, "vs_A": t / a,
                                 "compile_s": r["compile_s"], "steps_timed": len(r["times"]), **r["metrics"]}

    # The keypoints of a batch's stage-1 views alone (what the step adds before the network).
    cfg_b = cfgmod.apply_overrides(base, VARIANTS["B"])
    batch = data.gather(samples, jnp.arange(args.batch) % n_data)
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    views = jax.jit(jax.vmap(lambda k, s: steplib.prepare_one(k, s, cfgmod.apply_overrides(base, [])).views1))(keys, batch)
    cams = camlib.static_cameras(base.net.image_size)
    kp = jax.jit(jax.vmap(lambda k, v: kplib.keypoints(k, v, cams, steplib.keypoint_config(cfg_b))))
    res["keypoints_stage1_s"] = timed(kp, keys, views, reps=args.iters)[1]
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
