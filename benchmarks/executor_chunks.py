"""Benchmark: one keypose step of a batch of environments (no recording: what evaluation
sweeps run) with the executor's substeps in chunks (`sim.control.CHUNK`, a scan of scans)
against one flat scan, on this machine's default backend.

    python benchmarks/executor_chunks.py [--tasks push_buttons,slide_block_to_color_target]
                                         [--config cpu_tiny] [--envs 75] [--chunks 0,25] [--out FILE]

chunk 0 is the flat scan (the executor's code before it chunked). Each (task, chunk) compiles
its own program, then the median of 3 timed calls is reported. Impure; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cpjax import config as cfgmod  # noqa: E402
from cpjax._cache import enable_compile_cache  # noqa: E402
from cpjax.sim import control, rollout  # noqa: E402
from cpjax.sim.tasks import get_task  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="push_buttons,slide_block_to_color_target")
    ap.add_argument("--config", default="cpu_tiny", choices=tuple(cfgmod.PRESETS))
    ap.add_argument("--envs", type=int, default=75)
    ap.add_argument("--chunks", default="0,25")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    enable_compile_cache()
    cfg = cfgmod.preset(a.config)
    sim = cfg.sim.without_recording()
    res = {"device": jax.devices()[0].device_kind, "config": a.config, "envs": a.envs, "steps": {}}
    real = control.CHUNK
    for name in a.tasks.split(","):
        task = get_task(name)
        world = task.world(sim.scene)
        keys = jax.random.split(jax.random.PRNGKey(0), a.envs)
        st = jax.jit(rollout.batched(lambda k, v: rollout.reset(world, task, k, v)))(keys, jnp.zeros(a.envs, jnp.int32))
        # A reachable keypose above the table (straight down), the same for every environment.
        act = jnp.tile(jnp.array([0.3, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0], jnp.float32), (a.envs, 1))
        for chunk in (int(c) for c in a.chunks.split(",")):
            control.CHUNK = chunk if chunk > 0 else 1 << 30  # gcd(n, 2^30) = n for these phases: one chunk
            try:
                f = jax.jit(rollout.batched(lambda x, y: rollout.step(world, task, x, y, sim)))
                jax.block_until_ready(f(st, act))
                times = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(st, act))
                    times.append(time.perf_counter() - t0)
            finally:
                control.CHUNK = real
            res["steps"][f"{name}:{chunk}"] = round(statistics.median(times), 3)
            print(json.dumps({"task": name, "chunk": chunk, "seconds": res["steps"][f"{name}:{chunk}"]}), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
