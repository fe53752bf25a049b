"""Benchmark: LAMB step time and optimizer-state bytes, 32-bit against 8-bit moments.

    python benchmarks/optim.py                      # the 72M-parameter tree (GPU)
    python benchmarks/optim.py --params 2e6         # a CPU smoke check
    python benchmarks/optim.py --out results.json

The tree is transformer-like: 8 layers of attention (q, k, v, o) + MLP (4x) with biases and
layer norms, a position table and a token/patch embedding table sized so the total reaches
--params (width 512 at 72M, narrower for small sizes). One step = LAMB update + apply_updates
on fixed random gradients, jitted with params and state donated; the time is the median over
--iters calls after --warmup calls, each ended with block_until_ready. Impure (timing, I/O).
Writes JSON: device, sizes, per-variant step times and state bytes, and the 8-bit/32-bit ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cpjax.optim import apply_updates, lamb, lamb_8bit, tree_bytes, warmup_cosine  # noqa: E402

LAYERS = 8
MLP_RATIO = 4
POS_ROWS = 1024


def layer_shapes(d: int) -> dict[str, tuple[int, ...]]:
    """One pre-norm transformer block's parameter shapes at width d."""
    h = MLP_RATIO * d
    return {
        "ln1_scale": (d,), "ln1_bias": (d,),
        "wq": (d, d), "wk": (d, d), "wv": (d, d), "wo": (d, d),
        "bq": (d,), "bk": (d,), "bv": (d,), "bo": (d,),
        "ln2_scale": (d,), "ln2_bias": (d,),
        "w1": (d, h), "b1": (h,), "w2": (h, d), "b2": (d,),
    }  # fmt: skip


def tree_shapes(n_params: float) -> dict:
    """Leaf shapes summing to about n_params: width 512 from ~40M up, else the multiple of 64
    that leaves the 8 blocks ~35% of the budget; the embedding table takes the rest."""
    d = (
        512
        if n_params >= 40e6
        else max(64, 64 * int(math.sqrt(0.35 * n_params / (12 * LAYERS)) // 64))
    )
    per_layer = sum(math.prod(s) for s in layer_shapes(d).values())
    pos_rows = min(POS_ROWS, max(1, int(0.05 * n_params) // d))
    rest = n_params - LAYERS * per_layer - pos_rows * d - 2 * d
    vocab = max(1, int(rest) // d)
    return {
        "embed": (vocab, d),
        "pos": (pos_rows, d),
        "layers": [layer_shapes(d) for _ in range(LAYERS)],
        "final_ln": {"scale": (d,), "bias": (d,)},
    }


def random_tree(key: jax.Array, shapes: dict, scale: float) -> dict:
    """float32 normal(0, scale) leaves with the given shapes (one key a leaf)."""
    is_shape = lambda s: isinstance(s, tuple)  # noqa: E731
    leaves, treedef = jax.tree.flatten(shapes, is_leaf=is_shape)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten(
        [scale * jax.random.normal(k, s, jnp.float32) for k, s in zip(keys, leaves)]
    )


def bench(opt, params: dict, grads: dict, warmup: int, iters: int) -> dict:
    """Median step time (s) and state bytes for one optimizer. Consumes `params` (donated)."""
    state = opt.init(params)
    state_bytes = tree_bytes(state)

    def step(p, s, g):
        u, s = opt.update(g, s, p)
        return apply_updates(p, u), s

    step = jax.jit(step, donate_argnums=(0, 1))
    t0 = time.perf_counter()
    params, state = jax.block_until_ready(step(params, state, grads))
    compile_and_first = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        params, state = jax.block_until_ready(step(params, state, grads))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        params, state = jax.block_until_ready(step(params, state, grads))
        times.append(time.perf_counter() - t0)
    finite = bool(all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params)))
    qs = statistics.quantiles(times, n=10) if len(times) >= 2 else [times[0]] * 9
    return {
        "state_bytes": state_bytes,
        "step_time_s_median": statistics.median(times),
        "step_time_s_p10": qs[0],
        "step_time_s_p90": qs[-1],
        "first_call_s": compile_and_first,
        "params_finite_after": finite,
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", type=float, default=72e6, help="target parameter count")
    ap.add_argument("--iters", type=int, default=50, help="timed steps a variant")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps first (incl. compile)")
    ap.add_argument("--block-size", type=int, default=256)
    ap.add_argument("--out", type=str, default="-", help="JSON path, '-' for stdout")
    args = ap.parse_args(argv)

    shapes = tree_shapes(args.params)
    key_p, key_g = jax.random.split(jax.random.PRNGKey(0))
    params0 = random_tree(key_p, shapes, 0.02)
    grads = random_tree(key_g, shapes, 1e-3)
    n = sum(x.size for x in jax.tree.leaves(params0))
    sched = warmup_cosine(5.44e-3, 2000, 32500, floor=1e-5)  # the paper's schedule shape

    results = {}
    for name, opt in (
        ("lamb_32bit", lamb(sched, weight_decay=1e-4)),
        ("lamb_8bit", lamb_8bit(sched, weight_decay=1e-4, block_size=args.block_size)),
    ):
        params = jax.tree.map(jnp.copy, params0)  # bench donates its params
        results[name] = bench(opt, params, grads, args.warmup, args.iters)

    ratio = results["lamb_8bit"]["state_bytes"] / results["lamb_32bit"]["state_bytes"]
    dev = jax.devices()[0]
    report = {
        "benchmark": "optim",
        "device": dev.device_kind,
        "platform": dev.platform,
        "num_devices": jax.device_count(),
        "jax_version": jax.__version__,
        "python": platform.python_version(),
        "num_params": n,
        "num_leaves": len(jax.tree.leaves(params0)),
        "width": shapes["pos"][1],
        "param_bytes": tree_bytes(params0),
        "block_size": args.block_size,
        "iters": args.iters,
        "warmup": args.warmup,
        "results": results,
        "state_bytes_ratio_8bit_to_32bit": ratio,
        "state_ratio_target": 0.30,
        "state_ratio_ok": ratio <= 0.30,
        "step_time_ratio_8bit_to_32bit": results["lamb_8bit"]["step_time_s_median"]
        / results["lamb_32bit"]["step_time_s_median"],
    }
    text = json.dumps(report, indent=2)
    if args.out == "-":
        print(text)
    else:
        Path(args.out).write_text(text + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    return report


if __name__ == "__main__":
    main()
