"""What recording along motions costs: expert demos a second and bytes a demo with nothing
recorded along motions, the wrist camera only (sim.record_wrist, the policy presets' default)
and every camera (sim.record_all, the gaze pretraining's), one compiled program each.

    python benchmarks/motion_frames.py [--config cpu_tiny] [--task push_buttons] [--episodes 8] --out r.json

Bytes a demo are those of the arrays a demo's shard holds (`generate.demo_to_arrays`), which
the dataset writes uncompressed; demos/s times the batches after the compiling one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax

from cpjax import config as cfgmod
from cpjax.sim import generate
from cpjax.sim.tasks import get_task

MODES = {"none": {"record_wrist": False, "record_all": False}, "wrist": {"record_wrist": True, "record_all": False},
         "all": {"record_wrist": False, "record_all": True}}


def measure(task, sim, episodes: int) -> dict:
    t = time.perf_counter()
    fn = generate.demo_programs([task], sim, episodes)[0]
    compile_s = time.perf_counter() - t
    next(generate.demo_shards(task, sim, sim.batch, 0, fn))  # one batch, untimed
    t = time.perf_counter()
    n, nbytes = 0, 0
    for shard in generate.demo_shards(task, sim, episodes, 1, fn):  # host arrays: each batch has finished
        n += len(shard["episode"])
        nbytes += sum(a.nbytes for a in shard.values())
    seconds = time.perf_counter() - t
    return {"compile_s": round(compile_s, 1), "demos": n, "seconds": round(seconds, 1),
            "demos_per_s": round(n / seconds, 3), "mb_per_demo": round(nbytes / n / 1e6, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="cpu_tiny")
    ap.add_argument("--task", default="push_buttons")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--modes", default="none,wrist,all")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    base = cfgmod.preset(a.config).sim
    task = get_task(a.task)
    res = {"device": jax.devices()[0].device_kind, "config": a.config, "task": a.task, "batch": base.batch,
           "image_size": base.scene.image_size, "record_every": base.control.record_every, "modes": {}}
    for mode in a.modes.split(","):
        res["modes"][mode] = measure(task, dataclasses.replace(base, **MODES[mode]), a.episodes)
        print(mode, json.dumps(res["modes"][mode]), flush=True)
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
