"""The re-planning expert (`rollout.replan_run`) under each mid-motion displacement
(`cpjax.sim.displace`): success over N episodes a setting (none, target, base) and the keyframes
it took, physics only (the expert reads the true state). Every setting plays the same
episodes, in one compiled program (the setting is a per-episode input). A task without
displacements or a re-planning expert (stack_two_blocks_between_bottles) runs its expert's
plan (`rollout.demo`, undisplaced) instead.

    python benchmarks/displace_expert.py [--task stack_two_blocks] [--episodes 20] [--max-steps 10] --out r.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import control, displace, rollout
from cpjax.sim.config import SimConfig
from cpjax.sim.generate import episode_keys
from cpjax.sim.tasks import get_task

CFG = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="stack_two_blocks")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    task = get_task(a.task)
    world = task.world()
    settings = ("none", *sorted(task.displaceable, key=displace.SETTINGS.index))
    keys, variations = episode_keys(a.seed, task, 0, a.episodes)
    n = len(settings)
    codes = np.repeat(np.array([displace.check(task, s) for s in settings], np.int32), a.episodes)
    if getattr(task, "replan", None) is not None:
        fn = jax.jit(rollout.batched(lambda k, v, c: rollout.replan_run(world, task, k, v, CFG, a.max_steps, c)))
    else:  # the plan made at reset, as the demos are
        def plan(k, v, c):
            dm = rollout.demo(world, task, k, v, CFG)
            return rollout.ReplanOut(dm.success, dm.n_keyframes, dm.failed, jnp.bool_(False))

        fn = jax.jit(rollout.batched(plan))
    t0 = time.time()
    res = fn(jnp.asarray(np.tile(keys, (n, 1))), jnp.asarray(np.tile(variations, n)), jnp.asarray(codes))
    res = jax.tree.map(lambda x: np.asarray(x).reshape(n, a.episodes), res)
    dt = time.time() - t0
    out = {"task": task.name, "episodes": a.episodes, "max_steps": a.max_steps, "seed": a.seed,
           "expert": "plan" if getattr(task, "replan", None) is None else "replan",
           "device": jax.devices()[0].device_kind, "seconds_with_compile": round(dt, 1), "settings": {}}
    for i, s in enumerate(settings):
        out["settings"][s] = {"success": float(res.success[i].mean()), "displaced": float(res.displaced[i].mean()),
                              "failed_actions": int(res.failed[i].sum()),
                              "steps": {str(k): int(v) for k, v in zip(*np.unique(res.steps[i], return_counts=True))}}
        print(f"{task.name} {s}: {100 * res.success[i].mean():.0f}% of {a.episodes}, steps "
              f"{out['settings'][s]['steps']}", file=sys.stderr)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
