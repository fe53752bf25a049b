"""Benchmark: training throughput and inference latency of the static-view policy.

    python benchmarks/train_throughput.py                         # the paper's sizes (GPU)
    python benchmarks/train_throughput.py --config cpu_tiny --batches 4 --infer-batches 1,4   # CPU smoke
    python benchmarks/train_throughput.py --out train.json

At each training batch size: the median time of the whole jitted train step (draw, fuse,
augment, render stage 1 and 2 views, both stages forward and backward, LAMB) and, separately
jitted, of its parts: view preparation alone, forward + backward on prepared inputs, and the
optimizer update; samples/s; model FLOPs a sample, counted analytically (matmuls and convs,
2 FLOPs a multiply-add; training = 3x forward) and by XLA's cost analysis of the forward;
utilisation of the device's dense bf16 peak. Inference: `cpjax.train.inputs.infer` (fusing and
rendering the views, both stages, the heatmap search, the heads) at each --infer-batches size.
The data are synthetic 4-camera RGB-D observations of 128x128 (65,536 points), like the
simulator's. Impure (timing, I/O); writes JSON with the device's name.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _timing import timed  # noqa: E402  (benchmarks/, the script's own folder)
from cpjax import config as cfgmod  # noqa: E402
from cpjax import geometry as geo  # noqa: E402
from cpjax import optim, schema  # noqa: E402
from cpjax.nets import policy, text  # noqa: E402
from cpjax.sim.tasks import vocabulary  # noqa: E402
from cpjax.train import data, distributed, inputs  # noqa: E402
from cpjax.train import state as statelib  # noqa: E402
from cpjax.train import step as steplib  # noqa: E402

# Dense bf16 peaks (no sparsity), FLOP/s, from NVIDIA's datasheets (SXM parts).
BF16_PEAK = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def peak_flops(kind: str) -> float | None:
    for name, peak in BF16_PEAK.items():
        if name in kind.upper():
            return peak
    return None


def forward_flops(cfg) -> dict:
    """Analytic forward FLOPs of one sample, per part (2 a multiply-add; softmax, norms and
    elementwise ops left out, as in the usual MFU accounting)."""
    n = cfg.net
    s, p, c, d, r = n.image_size, n.patch, n.im_channels, n.width, n.rot_bins
    v = policy.N_VIEWS
    g2 = (s // p) ** 2
    t_view, t_lang = v * g2, n.text_len
    mlp = lambda t: 2 * t * (d * 2 * n.mlp_ratio * d + n.mlp_ratio * d * d)  # noqa: E731  GEGLU
    block = lambda t, groups, tg: 2 * t * d * 3 * d + 2 * t * d * d + mlp(t) + groups * 2 * 2 * tg * tg * d  # noqa: E731
    stage = {
        "patchify": v * (2 * s * s * 10 * c + 2 * s * s * c * c) + 2 * t_view * 2 * c * d,
        "within_view": n.depth_view * block(t_view, v, g2),
        "joint": n.depth_joint * block(t_view + t_lang, 1, t_view + t_lang) + 2 * t_lang * d * d,
        "upsample": v * g2 * 2 * 9 * (2 * d * c + c + c * 9 * p * p) + v * s * s * 2 * 9,
        "features": 2 * t_view * d * c,
    }
    text_f = n.text_depth * block(t_lang, 1, t_lang)
    heads = 2 * (3 * v * c * n.head_hidden + n.head_hidden ** 2 + n.head_hidden * r * 3 + 3 * r * r + 4 * n.head_hidden)
    out = {f"stage_{k}": 2 * x for k, x in stage.items()}  # two stages, same sizes
    out.update(text=text_f, heads=heads)
    out["total"] = sum(out.values())
    return out


def synthetic_samples(n: int, hw: int = 128, seed: int = 0, text_len: int = 16, text_vocab: int = 1024) -> schema.Sample:
    """n observations of a plane at z = 0.8 through 4 cameras around the scene (65,536 points at
    128x128), random colours and actions inside the bounds; the hand's pose in the
    proprioception is the action's, the gripper state random."""
    rng = np.random.default_rng(seed)
    eyes = np.array([[1.3, 0.0, 1.6], [0.2, 0.9, 1.7], [0.2, -0.9, 1.7], [0.6, 0.0, 1.3]])
    K = geo.intrinsics(60.0, hw, hw).astype(np.float32)
    c2w = np.stack([geo.look_at(e, (0.25, 0.0, 0.8)) for e in eyes]).astype(np.float32)
    u, v = np.meshgrid(np.arange(hw) + 0.5, np.arange(hw) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = np.stack([np.clip((0.8 - c2w[c, 2, 3]) / (rays @ c2w[c, :3, :3].T)[..., 2], 0, None) for c in range(4)])
    translation = rng.uniform([0.0, -0.3, 0.8], [0.5, 0.3, 1.1], (n, 3))
    quat = geo.euler_xyz_to_quat(jnp.asarray(rng.uniform(-3, 3, (n, 3))))
    zeros = np.zeros((n, 1), np.float32)
    act = np.asarray(schema.pack_action(schema.Action(translation, quat, gripper_open=zeros, ignore_collision=zeros)))
    a = schema.action_parts(act)
    rgb = rng.integers(0, 255, (n, 4, hw, hw, 3), dtype=np.uint8)
    proprio = np.zeros((n, schema.PROPRIO_SIZE), np.float32)
    grip = proprio[:, schema.GRIPPER_STATE]  # gripper open, the two fingers, the keyframe index: random
    proprio[:, schema.GRIPPER_STATE] = rng.uniform(0, 1, grip.shape)
    proprio[:, schema.PROPRIO["hand_pos"]] = a.translation
    proprio[:, schema.PROPRIO["hand_quat"]] = a.quat
    tok, mask = text.tokenize(["push the maroon button, then the green button"] * n, text_len, text_vocab, vocabulary())
    obs = schema.Observation(
        rgb=rgb, depth=np.broadcast_to(depth.astype(np.float32), (n, 4, hw, hw)).copy(),
        intrinsics=np.broadcast_to(K, (n, 4, 3, 3)).copy(), cam2world=np.broadcast_to(c2w, (n, 4, 4, 4)).copy(),
        proprio=proprio)
    return schema.Sample(obs, action=act, tokens=tok, token_mask=mask, task=np.zeros(n, np.int32))


SCOPES = ("prepare", "optimizer", "text", "heads", "patchify", "within_view", "joint", "upsample")


def kernel_spelling(instruction: str) -> str:
    """An HLO instruction's name as XLA names its kernel ('.' and '-' as '_')."""
    return re.sub(r"[.\-]", "_", instruction)


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name, in `kernel_spelling` -> the op_name metadata (JAX's scopes) of that
    instruction in a compiled module's text."""
    out = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?op_name="([^"]*)"', hlo_text, re.MULTILINE):
        out[kernel_spelling(m.group(1))] = m.group(2)
    return out


def kernel_kind(name: str) -> str:
    n = name.lower()
    for kind, keys in (("attention", ("sdpa", "flash", "fmha", "fort_native")), ("copy", ("memcpy", "memset")),
                       ("gemm", ("gemm", "xmma", "nvjet", "cutlass", "cublas", "matmul", "triton_dot")),
                       ("conv", ("conv", "implicit_", "winograd")), ("reduce", ("reduce", "reduction")),
                       ("fusion", ("fusion",))):
        if any(k in n for k in keys):
            return kind
    return "other"


def op_scope(op_name: str) -> tuple[str, str]:
    """(where, pass) of an op_name: where = stage1/stage2 and the innermost of SCOPES named
    in it ("loss" if none); pass = backward under a transpose, else forward."""
    stage = next((s for s in ("stage1", "stage2") if s in op_name), "")
    inner = [s for s in SCOPES if re.search(rf"\b{s}\b", op_name)]
    where = "/".join(x for x in (stage, inner[-1] if inner else ("" if stage else "loss")) if x)
    return where or "loss", "backward" if "transpose(" in op_name else "forward"


def kernel_table(trace_dir: Path, hlo_text: str = "", top: int = 60) -> dict:
    """Device time summed over a `jax.profiler` trace's perfetto JSON, for the kernels of the
    GPU streams (events with a duration on a thread whose name says stream): by kernel name,
    largest first, each with the JAX op it comes from (the event's hlo_op, or its own name,
    looked up in `hlo_text`, the compiled step), and summed by kind (GEMM, attention, ...) and
    by where in the step (stage, scope, forward or backward)."""
    import gzip

    files = sorted(trace_dir.rglob("*.trace.json.gz"))
    if not files:
        return {"kernels": []}
    ev = json.loads(gzip.decompress(files[-1].read_bytes()))
    ev = ev["traceEvents"] if isinstance(ev, dict) else ev
    names = {(e.get("pid"), e.get("tid")): e.get("args", {}).get("name", "") for e in ev
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
    ops = hlo_op_names(hlo_text) if hlo_text else {}
    total: dict[str, list] = {}
    args_seen: set[str] = set()
    for e in ev:
        if e.get("ph") == "X" and "stream" in names.get((e.get("pid"), e.get("tid")), "").lower():
            args = e.get("args", {})
            args_seen.update(args)
            hlo = str(args.get("hlo_op", "")) or e["name"]
            row = total.setdefault(e["name"], [0.0, 0, ops.get(kernel_spelling(hlo), "")])
            row[0] += float(e.get("dur", 0.0))
            row[1] += 1
    if not total:  # an unfamiliar trace layout: say which threads it has
        return {"kernels": [{"kernel": f"(no stream threads; threads: {sorted(set(names.values()))[:30]})", "us": 0.0}]}
    by_kind: dict[str, float] = {}
    by_where: dict[str, float] = {}
    rows = []
    for k, (us, calls, op) in sorted(total.items(), key=lambda kv: -kv[1][0]):
        where, pas = op_scope(op) if op else ("(unmapped)", "")
        kind = kernel_kind(k)
        by_kind[kind] = by_kind.get(kind, 0.0) + us
        place = f"{where} {pas}".strip()
        by_where[place] = by_where.get(place, 0.0) + us
        rows.append({"kernel": k[:120], "us": round(us, 1), "calls": calls, "kind": kind, "where": where,
                     "pass": pas, "op": op[-160:]})
    srt = lambda d: {k: round(v, 1) for k, v in sorted(d.items(), key=lambda kv: -kv[1])}  # noqa: E731
    return {"all_kernels_us": round(sum(r[0] for r in total.values()), 1), "by_kind_us": srt(by_kind),
            "by_where_us": srt(by_where), "event_args": sorted(args_seen)[:20], "kernels": rows[:top]}


def profile_steps(step, state, samples, index, steps: int = 3):
    """(state, kernel time table) of `steps` more calls of a compiled train step, traced."""
    import tempfile

    try:  # the compiled step's text names each kernel's op (a persistent-cache hit, not a compile)
        hlo = step.lower(state, samples, index).compile().as_text()
    except Exception:  # noqa: BLE001  the table still has the kernel names
        hlo = ""
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(steps):
                state, _ = step(state, samples, index)
            jax.block_until_ready(state)
        return state, kernel_table(Path(tmp), hlo)


def bench_train(cfg, batch: int, iters: int, samples, index, parts: bool = True, profile: bool = False) -> dict:
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch=batch, warmup=1))
    mesh = distributed.make_mesh()
    state = distributed.replicate(statelib.init_state(cfg), mesh)
    step = steplib.make_train_step(cfg, mesh, state.params)
    t0 = time.perf_counter()
    state, _ = step(state, samples, index)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    # The whole step, donated state threaded through.
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        state, m = step(state, samples, index)
        jax.block_until_ready(state)
        ts.append(time.perf_counter() - t)
    t_step = statistics.median(ts)
    head = {"batch": batch, "step_s": t_step, "samples_per_second": batch / t_step, "compile_s": compile_s,
            "final_loss": float(m["total"])}
    if profile:
        try:
            state, head["profile_3_steps"] = profile_steps(step, state, samples, index)
        except Exception as e:  # noqa: BLE001  the profiler is optional (CUPTI may be missing)
            head["profile_error"] = f"{type(e).__name__}: {e}"[:300]
    if not parts:
        return head

    # Parts, jitted apart (their sum exceeds the fused step a little).
    idx = jnp.arange(batch) % samples.action.shape[0]
    batch_s = data.gather(samples, idx)
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    prep_fn = jax.jit(jax.vmap(lambda k, s: steplib.prepare_one(k, s, cfg)))
    prep = prep_fn(keys, batch_s)
    grad_fn = jax.jit(jax.value_and_grad(lambda p, b, q: steplib.loss_fn(p, b, q, cfg)[0]))
    opt = statelib.make_optimizer(cfg, state.params)
    grads = grad_fn(state.params, batch_s, prep)[1]
    opt_fn = jax.jit(lambda g, s, p: optim.apply_updates(p, opt.update(g, s, p)[0]))
    fwd = jax.jit(lambda p, b, q: steplib.loss_fn(p, b, q, cfg)[0])
    xla_flops = None
    try:
        ca = fwd.lower(state.params, batch_s, prep).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        xla_flops = float(ca.get("flops", 0.0)) / batch if ca else None
    except Exception:  # noqa: BLE001  cost analysis is optional across JAX versions
        pass
    parts = {
        "prepare_views_s": timed(prep_fn, keys, batch_s, reps=iters)[1],
        "forward_backward_s": timed(grad_fn, state.params, batch_s, prep, reps=iters)[1],
        "optimizer_s": timed(opt_fn, grads, state.opt_state, state.params, reps=iters)[1],
    }
    return {**head, "xla_forward_flops_per_sample": xla_flops, **parts}


def bench_infer(cfg, batch: int, iters: int, samples) -> dict:
    params = policy.init_policy(jax.random.PRNGKey(0), cfg.net)
    s = data.gather(samples, jnp.arange(batch) % samples.action.shape[0])
    fn = jax.jit(lambda p, s: inputs.infer(p, s.obs, s.tokens, s.token_mask, cfg))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, s))
    compile_s = time.perf_counter() - t0
    t = timed(fn, params, s, reps=iters)[1]
    return {"batch": batch, "latency_s": t, "latency_ms": 1e3 * t, "samples_per_second": batch / t,
            "compile_s": compile_s}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--batches", default="24,64,128")
    ap.add_argument("--infer-batches", default="1,512")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-parts", action="store_true", help="time the whole step only, not its parts apart")
    ap.add_argument("--profile", type=int, default=0, metavar="BATCH",
                    help="at this one of --batches, also trace 3 steps and write device time by kernel")
    args = ap.parse_args(argv)
    if args.profile:  # the profile's second compile of the step (for its text) is then a cache hit
        from cpjax._cache import enable_compile_cache

        enable_compile_cache()
    cfg = cfgmod.apply_overrides(cfgmod.preset(args.config), args.set)
    dev = jax.devices()[0]
    res = {"device": dev.device_kind, "devices": jax.device_count(), "jax": jax.__version__, "config": cfg.name,
           "net": dataclasses.asdict(cfg.net), "lamb_8bit": cfg.train.lamb_8bit,
           "params": policy.num_params(policy.init_policy(jax.random.PRNGKey(0), cfg.net, cfgmod.cgc_stages(cfg)))}
    flops = forward_flops(cfg)
    res["analytic_forward_flops_per_sample"] = flops
    peak = peak_flops(dev.device_kind)
    res["bf16_peak_flops"] = peak
    n_data = 256
    samples = distributed.replicate(jax.tree.map(jnp.asarray, synthetic_samples(n_data, text_len=cfg.net.text_len,
                                                                                 text_vocab=cfg.net.text_vocab)),
                                    distributed.make_mesh())
    index = data.TaskIndex(jnp.array([0], jnp.int32), jnp.array([n_data], jnp.int32))
    out = Path(args.out) if args.out else None

    def save():
        if out:
            out.write_text(json.dumps(res, indent=1))

    res["train"] = []
    for b in [int(x) for x in args.batches.split(",") if x]:
        r = bench_train(cfg, b, args.iters, samples, index, parts=not args.no_parts, profile=b == args.profile)
        r["model_flops_per_second"] = 3 * flops["total"] * r["samples_per_second"]
        r["mfu"] = r["model_flops_per_second"] / peak if peak else None
        res["train"].append(r)
        print(json.dumps(r), flush=True)
        save()
    res["inference"] = []
    for b in [int(x) for x in args.infer_batches.split(",") if x]:
        r = bench_infer(cfg, b, args.iters, samples)
        res["inference"].append(r)
        print(json.dumps(r), flush=True)
        save()
    print(json.dumps({"device": res["device"], "forward_gflops_per_sample": flops["total"] / 1e9,
                      "train": [(r["batch"], round(r["samples_per_second"], 1), r["mfu"]) for r in res["train"]],
                      "inference_ms": [(r["batch"], round(r["latency_ms"], 2)) for r in res["inference"]]}))


if __name__ == "__main__":
    main()
