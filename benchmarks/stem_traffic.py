"""The policy's full-resolution stem, two ways: the 1x1 conv then group norm (the two-step
form), and folded into one affine map an image from the input's moments
(`layers.pointwise_group_norm`, what `mvt._stem` runs). For each, forward and gradient (with
respect to the stem's parameters, as in training): XLA's bytes accessed and compiled
temporaries a sample, and the time a call, on the default device.

    python benchmarks/stem_traffic.py --config paper --batch 8 --out stem.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _timing import timed  # noqa: E402  (benchmarks/, the script's own folder)
from cpjax import config as cfgmod  # noqa: E402
from cpjax.nets import layers, mvt, policy  # noqa: E402


def two_step_stem(p: mvt.MVTParams, x: jax.Array, patch: int) -> jax.Array:
    """`mvt._stem` with the first layer as written in RVT-2: conv, then group norm, GELU."""
    x = jax.nn.gelu(layers.group_norm(p.inp_norm, layers.conv(p.inp, x), groups=4))
    x = layers.conv(p.patch, x, stride=patch, padding="VALID")
    return jax.nn.gelu(layers.group_norm(p.patch_norm, x, groups=4))


def measure(stem, p, x, patch: int, n: int, reps: int) -> dict:
    def f(p, x):
        return jnp.sum(stem(p, x, patch).astype(jnp.float32) ** 2)

    out = {}
    for what, g in (("forward", f), ("gradient", jax.grad(f))):
        fn = jax.jit(g)
        c = fn.lower(p, x).compile()
        ca = c.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        ma = c.memory_analysis()
        out[what] = {"bytes_accessed_per_sample": float(ca.get("bytes accessed", 0.0)) / n if ca else None,
                     "temporaries_per_sample": ma.temp_size_in_bytes / n if ma else None,
                     "seconds": timed(fn, p, x, reps=reps)[1]}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--batch", type=int, default=8, help="samples (each 3 views)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    net = cfgmod.preset(args.config).net
    p = layers.cast(policy.init_policy(jax.random.PRNGKey(0), net).stage1, net.dtype)
    s = net.image_size
    x = jax.random.uniform(jax.random.PRNGKey(1), (3 * args.batch, s, s, mvt.VIEW_CHANNELS)).astype(net.dtype)
    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "config": args.config, "batch": args.batch,
           "dtype": str(jnp.dtype(net.dtype)), "image_size": s, "channels": net.im_channels,
           "two_step": measure(two_step_stem, p, x, net.patch, args.batch, args.reps),
           "folded": measure(mvt._stem, p, x, net.patch, args.batch, args.reps)}
    for what in ("forward", "gradient"):
        a, b = res["two_step"][what], res["folded"][what]
        res[f"{what}_speedup"] = a["seconds"] / b["seconds"]
        print(f"{what:8s} two-step {a['bytes_accessed_per_sample'] / 1e6:8.1f} MB/sample {1e3 * a['seconds']:8.2f} ms | "
              f"folded {b['bytes_accessed_per_sample'] / 1e6:8.1f} MB/sample {1e3 * b['seconds']:8.2f} ms | "
              f"{a['seconds'] / b['seconds']:.2f}x", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
