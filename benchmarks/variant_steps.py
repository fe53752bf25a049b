"""The train step of each variant at a preset's sizes: compile time and seconds a step after it
(the mean of --iters steps), one process, the same demos (record_all, so every variant can
read them) and, for D-F, a freshly initialised GLC in the frozen GLC's place (the step's work
does not depend on its values).

    python benchmarks/variant_steps.py [--config cpu_tiny] [--variants A,B,C,D,E,F] [--episodes 4]
                                       [--data DIR] [--iters 10] --out r.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

from cpjax import config as cfgmod
from cpjax.nets import glc as glclib
from cpjax.sim.tasks import vocabulary
from cpjax.train import data, gaze_presets
from cpjax.train import state as statelib
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.step import make_train_step


def time_step(cfg, root, iters: int) -> dict:
    samples, index, frames = data.load_training(root, cfg, vocabulary(), episodes=(0, cfg.train.episodes))
    spec = gaze_presets.dynamic_spec(cfg)
    frozen = glclib.init_glc(jax.random.PRNGKey(1), spec.glc) if spec is not None and not spec.trainable else None
    mesh = make_mesh()
    state = statelib.init_state(cfg, frozen)
    step = make_train_step(cfg, mesh, state.params)
    state = replicate(state, mesh)
    samples, index, frames = replicate(samples, mesh), replicate(index, mesh), replicate(frames, mesh)
    t0 = time.time()
    state, _ = step(state, samples, index, frames)
    jax.block_until_ready(state.step)
    compile_s = time.time() - t0
    t0 = time.time()
    for _ in range(iters):
        state, _ = step(state, samples, index, frames)
    jax.block_until_ready(state.step)
    sec = (time.time() - t0) / iters
    return {"variant": cfg.variant, "batch": cfg.train.batch, "compile_s": round(compile_s, 1), "step_s": round(sec, 3),
            "samples_per_s": round(cfg.train.batch / sec, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="cpu_tiny", choices=tuple(cfgmod.PRESETS))
    ap.add_argument("--variants", default=",".join(cfgmod.VARIANTS))
    ap.add_argument("--task", default="push_buttons")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--data", default=None, help="a record_all demo dataset of --task (generated there if absent)")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    base = cfgmod.apply_overrides(cfgmod.preset(a.config), [f"train.tasks={a.task}", f"train.episodes={a.episodes}",
                                                            "sim.record_all=true"])
    root = a.data or f"data/demos/{data.demo_key((a.task,), a.episodes, 0, base.sim)}"
    data.ensure_demos(root, (a.task,), a.episodes, 0, base.sim)
    res = {"device": jax.devices()[0].device_kind, "config": a.config, "task": a.task, "runs": []}
    for v in a.variants.split(","):
        r = time_step(cfgmod.apply_overrides(base, [f"variant={v}"]), root, a.iters)
        res["runs"].append(r)
        print(json.dumps(r), flush=True)
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
