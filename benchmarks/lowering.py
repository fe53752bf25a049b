"""Benchmark: Python time to trace and lower a task's demo and evaluation programs.

    python benchmarks/lowering.py [--tasks push_buttons,stack_blocks] [--config gpu_small] [--out lowering.json]

Every demo and evaluation program is traced and lowered in Python, one after another, before
XLA compiles them side by side (`cpjax._compile`), so this time adds up over the 18 tasks. Each
task runs in a fresh process (no trace of an earlier program is reused), timing the demo
program's lowering, then the evaluation program's tracing and lowering to MLIR in the same
process, as the pipeline does. Nothing is compiled or run. Impure (timing); writes JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(task_name: str, config: str) -> dict:
    import jax
    import jax.numpy as jnp

    from cpjax import config as cfgmod
    from cpjax.nets import policy, text
    from cpjax.sim import rollout
    from cpjax.sim.tasks import get_task, vocabulary
    from cpjax.train import evaluate as ev

    cfg = cfgmod.preset(config)
    task = get_task(task_name)
    world = task.world(cfg.sim.scene)
    e = 8
    keys, var = jax.random.split(jax.random.PRNGKey(0), e), jnp.zeros(e, jnp.int32)
    t0 = time.perf_counter()
    rollout.demo_fn(world, task, cfg.sim).lower(keys, var)
    t1 = time.perf_counter()
    params = policy.init_policy(jax.random.PRNGKey(0), cfg.net)
    tok, mask = text.tokenize([task.instruction(0)] * e, cfg.net.text_len, cfg.net.text_vocab, vocabulary())
    t2 = time.perf_counter()
    traced = ev.eval_fn(world, task, cfg).trace(params, None, keys, var, jnp.asarray(tok), jnp.asarray(mask))
    t3 = time.perf_counter()
    traced.lower()
    t4 = time.perf_counter()
    return {"task": task_name, "demo_lower_s": t1 - t0, "eval_trace_s": t3 - t2, "eval_mlir_s": t4 - t3}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="push_buttons,stack_blocks")
    ap.add_argument("--config", default="gpu_small")
    ap.add_argument("--out", default=None)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # the child process's task
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one, args.config)))
        return
    rows = []
    for name in [t for t in args.tasks.split(",") if t]:
        out = subprocess.run([sys.executable, __file__, "--one", name, "--config", args.config], check=True,
                             capture_output=True, text=True, cwd=ROOT).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"config": args.config, "tasks": rows}, indent=1))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))  # run from a checkout, uninstalled
    main()
