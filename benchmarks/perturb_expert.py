"""The expert under each of COLOSSEUM's factors (`cpjax.sim.perturb`): success over N episodes
a task and setting (none, each factor that applies, all), physics only (the expert reads the
true state, not the cameras, so no frame is rendered). Every setting of a task plays the same
episodes, in one compiled program a task (the factors' strengths are a per-episode input).

    python benchmarks/perturb_expert.py [--tasks reach_and_drag,...] [--factors mo_size,...] [--episodes 20] --out r.json

--factors: the table's factors (default every one; "all" is then all of those that apply).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

from cpjax.sim import control, perturb, rollout
from cpjax.sim.config import SimConfig
from cpjax.sim.generate import episode_keys
from cpjax.sim.tasks import get_tasks
from cpjax.train.robustness import PAPER_TASKS

CFG = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", default=",".join(PAPER_TASKS + ("slide_block_to_color_target",)))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--factors", default=",".join(perturb.FACTOR_NAMES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    factors = perturb.parse(a.factors).factors
    out = {}
    for task in get_tasks(a.tasks):
        rows, skipped = perturb.table_settings(task, factors)
        world = perturb.world(task)  # with the distractor slots
        keys, variations = episode_keys(a.seed, task, 0, a.episodes)
        n = len(rows)
        strengths = np.repeat(np.stack([s for _, s in rows]), a.episodes, axis=0)
        fn = jax.jit(rollout.batched(lambda k, v, s: rollout.demo(world, task, k, v, CFG, s)))
        t0 = time.time()
        d = fn(np.concatenate([np.asarray(keys)] * n), np.concatenate([np.asarray(variations)] * n), strengths)
        ok = (np.asarray(d.success) & ~np.asarray(d.failed)).reshape(n, a.episodes)
        out[task.name] = {"settings": {name: float(ok[i].mean()) for i, (name, _) in enumerate(rows)},
                          "not_applied": skipped, "episodes": a.episodes, "seconds": round(time.time() - t0, 1)}
        print(task.name, {k: f"{100 * v:.0f}%" for k, v in out[task.name]["settings"].items()}, file=sys.stderr)
    with open(a.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "tasks": out}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
