"""Benchmark: episodes per second of the evaluation sweep (the policy in the loop of batched
MJX rollouts), on the tasks that exist.

    python benchmarks/eval_throughput.py                                   # gpu_small, 25 x 3 a task
    python benchmarks/eval_throughput.py --ckpt runs/gpu_small            # a trained policy (any variant)
    python benchmarks/eval_throughput.py --tasks all                      # every registered task
    python benchmarks/eval_throughput.py --config cpu_tiny --episodes 2 --seeds 1   # CPU smoke

Each task's episodes x seeds run as one jitted batch; all tasks' programs compile side by side
first (reported as `compile_s`, the wall time of the whole call less the runs), then each task's
run is timed on its own. Without --ckpt the policy is untrained (its first keypose is usually unreachable, which
would end every episode at once), so the sweep runs with `full_length`: all eval.max_steps
keyframe steps are simulated for every episode, the worst case a trained policy's sweep can
take. With --ckpt episodes end as in a real evaluation. Reports episodes/s a task and overall,
mean keyframe steps (until an episode ended, and simulated), and the projected time of
RLBench's 1,350-episode protocol (18 tasks x 25 episodes x 3 seeds) at the measured rate.
Impure; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402

from cpjax import config as cfgmod  # noqa: E402
from cpjax._cache import enable_compile_cache  # noqa: E402
from cpjax.nets import policy  # noqa: E402
from cpjax.sim.tasks import get_tasks  # noqa: E402
from cpjax.train import evaluate as ev  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="gpu_small")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--ckpt", default=None)
    ap.add_argument("--tasks", default=cfgmod.CORE_TASKS, help="comma-separated, or all")
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    enable_compile_cache()  # a carried cache (benchmarks/device_run.sh keepcache) skips XLA's compile
    vocab = ()  # the policy's instruction vocabulary; empty: this code's (`sim.tasks.vocabulary()`)
    if args.ckpt:
        from cpjax.train import checkpoint
        from cpjax.train.loop import CKPT_NAME
        from cpjax.train.state import init_state

        ckpt = Path(args.ckpt)
        if (ckpt / CKPT_NAME / "meta.json").exists():  # a run directory
            ckpt = ckpt / CKPT_NAME
        cfg = checkpoint.config_of(ckpt)
        state = checkpoint.restore(ckpt, init_state(cfg), cfg, only="net.")
        params, glc = state.params, state.frozen  # frozen: the GLC of variants D-F
        vocab = checkpoint.read_vocab(ckpt)
    else:
        cfg = cfgmod.apply_overrides(cfgmod.preset(args.config), args.set)
        if cfgmod.is_dual(cfg):
            raise SystemExit(f"error: variant {cfg.variant} needs a trained checkpoint (--ckpt): its GLC comes from pretraining")
        params, glc = policy.init_policy(jax.random.PRNGKey(0), cfg.net), None
    tasks = tuple(t.name for t in get_tasks(args.tasks))  # "all" or a comma list (aliases too)
    res = {"device": jax.devices()[0].device_kind, "config": cfg.name, "variant": cfg.variant, "trained": bool(args.ckpt),
           "episodes_per_task": args.episodes * args.seeds, "max_steps": cfg.eval.max_steps,
           "full_length": not args.ckpt, "tasks": {}}
    full = not args.ckpt
    t0 = time.perf_counter()
    r, _ = ev.evaluate(params, cfg, tasks, args.episodes, args.seeds, full_length=full, vocab=vocab, glc_params=glc)
    wall = time.perf_counter() - t0
    n = args.episodes * args.seeds
    total_s = sum(r[name]["seconds"] for name in tasks)
    total_n = n * len(tasks)
    for name in tasks:
        dt = r[name]["seconds"]
        # mean_steps: keyframe steps an episode took until it ended; with full_length every
        # episode is still simulated for all max_steps (simulated_steps), which is what is timed.
        steps = r[name]["mean_steps"]
        res["tasks"][name] = {"seconds": dt, "episodes_per_second": n / dt, "mean_steps": steps,
                              "simulated_steps": cfg.eval.max_steps if full else steps,
                              "success": r[name]["success_mean"]}
        print(json.dumps({name: res["tasks"][name]}), flush=True)
    res["compile_s"] = wall - total_s
    res["wall_s"] = wall
    res["episodes_per_second"] = total_n / total_s
    res["projected_1350_episodes_s"] = 1350 / res["episodes_per_second"]
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    print(json.dumps({k: res[k] for k in ("device", "compile_s", "episodes_per_second", "projected_1350_episodes_s")}))


if __name__ == "__main__":
    main()
