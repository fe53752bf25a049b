"""Check: does cuDNN's fused attention give the policy XLA's outputs and gradients?

    python benchmarks/attention_check.py [--config gpu_small] [--impl cudnn] [--batch 8] [--out F]

`net.attention=auto` takes cuDNN's fused kernel on a GPU in bf16, with the instruction's
padding passed as a key length (`layers.attention`). The CPU tests cover XLA's path only, so
this runs the same parameters and inputs through both implementations on the device:
`policy.forward_train` (both stages, teacher forcing) and the gradient of a loss of its
outputs, in the config's precision. It reports the largest differences, relative to each
output's size, and how often the two agree on each view's heatmap peak and each rotation
axis's bin. Beside them, in the same run, the same differences between XLA's attention in
bf16 and in float32 (`xla_bf16_vs_float32`): the size rounding alone gives. A key-length
or layout error gives differences far above that, and peaks that disagree. The instructions are the core
tasks' (different lengths, so padding differs within the batch). Writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cpjax import config as cfgmod  # noqa: E402
from cpjax import schema  # noqa: E402
from cpjax.nets import policy, text  # noqa: E402
from cpjax.sim.tasks import vocabulary  # noqa: E402

INSTRUCTIONS = ("push the maroon button, then the green button, then the navy button", "push the red button",
                "slide the block to pink target", "stack 2 red blocks")


def inputs(net, batch: int, key):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    s = net.image_size
    views1 = jax.random.uniform(k1, (batch, policy.N_VIEWS, s, s, 10), minval=-1.0, maxval=1.0)
    views2 = jax.random.uniform(k2, (batch, policy.N_VIEWS, s, s, 10), minval=-1.0, maxval=1.0)
    proprio = jax.random.uniform(k3, (batch, schema.PROPRIO_SIZE)).at[:, schema.PROPRIO["hand_quat"]].set(
        jnp.array([0.0, 1.0, 0.0, 0.0]))
    tok, mask = text.tokenize([INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(batch)], net.text_len,
                              net.text_vocab, vocabulary())
    uv2 = jax.random.uniform(k4, (batch, policy.N_VIEWS, 2), minval=0.0, maxval=s - 1.0)
    rot = jnp.zeros((batch, 3), jnp.int32)
    return views1, views2, proprio, jnp.asarray(tok), jnp.asarray(mask), uv2, rot


def compare(cfg, impl: str, batch: int, seed: int = 0) -> dict:
    net = cfg.net
    params = policy.init_policy(jax.random.PRNGKey(seed), net)
    args = inputs(net, batch, jax.random.PRNGKey(seed + 1))

    def run(attention, bf16=net.bf16):
        n = dataclasses.replace(net, attention=attention, bf16=bf16)

        def loss(p):
            out = policy.forward_train(p, *args, n)
            return sum(jnp.mean(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(out)), out

        (_, out), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
        return out, grads

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-12))

    out_x, g_x = run("xla")
    out_c, g_c = run(impl)
    res = differences(out_x, g_x, out_c, g_c, rel)
    if net.bf16:  # the yardstick: XLA's attention in bf16 against float32, same inputs
        out_f, g_f = run("xla", bf16=False)
        res["xla_bf16_vs_float32"] = differences(out_f, g_f, out_x, g_x, rel)
    return {"device": jax.devices()[0].device_kind, "config": cfg.name, "impl": impl, "batch": batch,
            "bf16": net.bf16, **res}


def differences(out_x, g_x, out_c, g_c, rel) -> dict:
    """Relative max differences of outputs and gradients, and peak agreement, of two runs."""

    outputs = {f: rel(getattr(out_x, f), getattr(out_c, f)) for f in out_x._fields if getattr(out_x, f) is not None
               and not isinstance(getattr(out_x, f), tuple)}
    heads = {f"head.{f}": rel(getattr(out_x.head, f), getattr(out_c.head, f)) for f in out_x.head._fields}
    peaks = {}
    for f in ("heat1", "heat2"):
        a, b = np.asarray(getattr(out_x, f)), np.asarray(getattr(out_c, f))
        a, b = a.reshape(a.shape[0], a.shape[1], -1), b.reshape(b.shape[0], b.shape[1], -1)
        peaks[f] = float(np.mean(np.argmax(a, -1) == np.argmax(b, -1)))
    rot_x, rot_c = np.asarray(out_x.head.rot), np.asarray(out_c.head.rot)
    peaks["rot_bins"] = float(np.mean(np.argmax(rot_x, -1) == np.argmax(rot_c, -1)))
    leaves_x = [np.asarray(x, np.float64) for x in jax.tree.leaves(g_x)]
    leaves_c = [np.asarray(x, np.float64) for x in jax.tree.leaves(g_c)]
    grad_rel = max(rel(a, b) for a, b in zip(leaves_x, leaves_c))
    diff = np.sqrt(sum(np.sum(np.square(a - b)) for a, b in zip(leaves_x, leaves_c)))
    norm = np.sqrt(sum(np.sum(np.square(a)) for a in leaves_x))
    return {"relative_max_diff": {**outputs, **heads}, "peak_agreement": peaks,
            "grad_relative_max_diff_worst_leaf": grad_rel, "grad_relative_norm_diff": float(diff / max(norm, 1e-12))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="gpu_small")
    ap.add_argument("--impl", default="cudnn", choices=("cudnn", "xla"))
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.impl == "cudnn" and jax.default_backend() != "gpu":
        sys.exit("attention_check: cuDNN attention needs a GPU (--impl xla runs the check on this machine)")
    cfg = cfgmod.apply_overrides(cfgmod.preset(args.config), args.set)
    res = compare(cfg, args.impl, args.batch)
    print(json.dumps(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
