"""`python -m cpjax.train`: the whole pipeline in one command.

    python -m cpjax.train [--config cpu_tiny|gpu_small|paper] [--set section.field=value ...]
                          [--out runs/NAME] [--data DIR] [--resume] [--no-eval] [--video N]
                          [--coordinator HOST:PORT --num-processes N --process-id I]

1. demos: train.episodes + train.val_episodes expert demonstrations of each of the config's
   tasks, generated into data/demos/<hash of tasks, count, seed, simulator config and code>
   unless already there;
2. training: train.steps jitted steps on the first train.episodes demos of each task,
   metrics.jsonl and an atomic checkpoint in --out;
3. validation (train.val_episodes > 0): the policy's keypose error at every keyframe of the
   held-out demos, validation.json and a table (cpjax.train.validate);
4. evaluation: eval.episodes x eval.seeds episodes a task with the policy in the loop (its
   programs compile in a thread while training runs, cpjax.train.evaluate.precompile);
   results.json and results.md (a Markdown table) in --out, the table on stdout, then one
   last line of JSON with the timings and the fraction of demos whose expert succeeded.

Several hosts: run the same command on each with process 0's address as --coordinator, the
host count and each host's own id (cpjax.train.distributed); all their devices train one
data-parallel step and share the evaluation's environments, and process 0 writes the files.

Bad input (unknown preset, field, task or variant, malformed value, a missing or corrupt
dataset shard, a checkpoint from another config) prints one line naming it and exits 2; a
non-finite loss stops training with a diagnostic and exit 3, keeping the last good checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

EXIT_BAD_INPUT, EXIT_DIVERGED = 2, 3


class BadInput(Exception):
    """A user error: one line, exit code 2."""


def _guarded(cmd, args) -> int:
    """Run a command with the compilation cache on; bad input becomes one line and exit 2."""
    from cpjax._cache import enable_compile_cache

    enable_compile_cache()
    try:
        return cmd(args)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _config(name: str, overrides: list[str]):
    from cpjax import config as cfgmod

    try:
        cfg = cfgmod.apply_overrides(cfgmod.preset(name), overrides)
    except cfgmod.ConfigError as e:
        raise BadInput(str(e)) from None
    _check_tasks(cfg.train.task_list)
    return cfg


def _check_tasks(tasks):
    from cpjax.sim.tasks import get_task

    if not tasks:
        raise BadInput("no task given: train.tasks needs at least one name")
    for t in tasks:
        try:
            get_task(t)
        except ValueError as e:
            raise BadInput(str(e)) from None


def config_from_checkpoint(ckpt: Path):
    """The Config a checkpoint was trained with (its preset plus every field as an override)."""
    from cpjax import config as cfgmod
    from cpjax.train import checkpoint

    try:
        meta = checkpoint.read_meta(ckpt)
    except checkpoint.CheckpointError as e:
        raise BadInput(str(e)) from None
    flat = meta["config"]
    sets = [f"{k}={v}" for k, v in flat.items() if k != "name"]
    try:
        return cfgmod.apply_overrides(cfgmod.preset(flat.get("name", "")), sets)
    except cfgmod.ConfigError as e:
        raise BadInput(f"{ckpt}: {e}") from None


def _write_results(out: Path, results: dict, videos: dict, fps: int = 2):
    from cpjax.sim import media
    from cpjax.train.evaluate import markdown_table

    table = markdown_table(results)
    tmp = out / ".results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1, sort_keys=True))
    tmp.replace(out / "results.json")
    (out / "results.md").write_text(table + "\n")
    for task, clips in videos.items():
        (out / "videos").mkdir(exist_ok=True)
        for j, frames in enumerate(clips):
            media.write_mp4(out / "videos" / f"{task}_{j}.mp4", frames, fps=fps)
    return table


def _eval_progress(task, seconds):
    sys.stderr.write(f"evaluate {task}: {seconds:.1f}s\n")


def _join(args) -> None:
    """Join a multi-process run when --coordinator is given (before JAX touches a device)."""
    if args.coordinator is None:
        if args.num_processes != 1 or args.process_id != 0:
            raise BadInput("--num-processes and --process-id need --coordinator HOST:PORT")
        return
    from cpjax.train import distributed

    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        raise BadInput(str(e)) from None


def cmd_train(args) -> int:
    cfg = _config(args.config, args.set)
    _join(args)
    import jax
    from jax.experimental import multihost_utils

    from cpjax.train import checkpoint, data, loop
    from cpjax.train.distributed import is_writer
    from cpjax.train.evaluate import evaluate

    tasks = cfg.train.task_list
    out = Path(args.out or f"runs/{cfg.name}")
    t0 = time.time()
    n_demos = cfg.train.episodes + cfg.train.val_episodes  # the held-out ones come last
    data_dir = Path(args.data) if args.data else Path("data/demos") / data.demo_key(
        tasks, n_demos, cfg.train.demo_seed, cfg.sim)
    counts = {}

    def demo_progress(task, n):
        counts[task] = counts.get(task, 0) + n
        sys.stderr.write(f"\rdemos {task}: {counts[task]}/{n_demos} ({time.time() - t0:.0f}s) ")
        sys.stderr.flush()

    from cpjax.sim import dataset

    try:
        # Process 0 first; the others then find its demos (shared disk) or make the same ones.
        for turn in (True, False):
            if is_writer() == turn:
                data.ensure_demos(data_dir, tasks, n_demos, cfg.train.demo_seed, cfg.sim, demo_progress)
            if jax.process_count() > 1:
                multihost_utils.sync_global_devices(f"demos {turn}")
    except dataset.DatasetError as e:
        raise BadInput(str(e)) from None
    if counts:
        sys.stderr.write("\n")
    t_demos = time.time() - t0
    try:
        expert = data.demo_success(data_dir, tasks)
    except data.DataError as e:
        raise BadInput(str(e)) from None
    ahead = None if args.no_eval else _precompile_eval(cfg, tasks, args.video)
    try:
        res = loop.train(cfg, data_dir, out, resume=args.resume)
    except (data.DataError, checkpoint.CheckpointError) as e:
        raise BadInput(str(e)) from None
    except loop.TrainError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    t_train = time.time() - t0 - t_demos
    report = {"config": cfg.name, "out": str(out), "data": str(data_dir), "device": jax.devices()[0].device_kind,
              "devices": jax.device_count(), "steps": res.steps, "demo_seconds": round(t_demos, 1),
              "expert_success": expert, "train_seconds": round(t_train, 1),
              "train_samples_per_second": round(res.samples_per_second, 1), "final_loss": res.last.get("total")}
    if cfg.train.val_episodes:
        report["validation"] = _validate(res.state.params, cfg, data_dir, tasks, out)
    if not args.no_eval:
        t_eval = time.time()
        report["eval_compiled_ahead"] = _joined(ahead)
        results, videos = evaluate(res.state.params, cfg, tasks, cfg.eval.episodes, cfg.eval.seeds, args.video,
                                   _eval_progress)
        if is_writer():
            print(_write_results(out, results, videos))
        report["eval_seconds"] = round(time.time() - t_eval, 1)
        report["success"] = {k: r["success_mean"] for k, r in results.items()}
        report["average_success"] = sum(report["success"].values()) / len(results)
    report["total_seconds"] = round(time.time() - t0, 1)
    if is_writer():
        print(json.dumps(report))
    return 0


def _precompile_eval(cfg, tasks, video):
    """The evaluation's programs compiling in a thread while training runs
    (cpjax.train.evaluate.precompile, from the parameters' shapes): a Future of
    (programs compiled, seconds taken)."""
    import concurrent.futures as cf

    import jax

    from cpjax.nets import policy
    from cpjax.train.evaluate import precompile

    shapes = jax.eval_shape(lambda k: policy.init_policy(k, cfg.net), jax.random.PRNGKey(0))

    def run():
        t0 = time.time()
        n = precompile(shapes, cfg, tasks, cfg.eval.episodes, cfg.eval.seeds, video)
        return n, time.time() - t0

    ex = cf.ThreadPoolExecutor(1, thread_name_prefix="precompile")
    try:
        return ex.submit(run)
    finally:
        ex.shutdown(wait=False)  # the thread ends with its work; the interpreter joins it at exit


def _joined(ahead):
    """Wait for `_precompile_eval`; its summary for the report. If it failed, say so in one
    line: the evaluation then compiles its programs itself (and meets the error, if any)."""
    try:
        n, seconds = ahead.result()
    except Exception as e:  # noqa: BLE001 (the evaluation compiles them again and reports)
        sys.stderr.write(f"evaluation programs not compiled ahead ({type(e).__name__}: {e}); compiling them now\n")
        return None
    return {"programs": n, "seconds": round(seconds, 1)}


def _validate(params, cfg, data_dir, tasks, out):
    """Held-out keypose error (cpjax.train.validate) on the demos after the training ones:
    validation.json and a table; the report's summary, or None (with a line saying why) when
    the dataset (--data) holds none after them."""
    from cpjax.train import data, validate
    from cpjax.train.distributed import is_writer

    n = cfg.train.val_episodes
    t0 = time.time()
    try:  # training has just verified these shards' checksums
        val = validate.validate(params, cfg, data_dir, tasks, cfg.train.episodes, n, verify=False)
    except data.DataError as e:
        sys.stderr.write(f"validation skipped: {e}\n")
        return None
    if is_writer():
        tmp = out / ".validation.json.tmp"
        tmp.write_text(json.dumps(val, indent=1, sort_keys=True))
        tmp.replace(out / "validation.json")
        print(validate.markdown_table(val))
    keys = ("samples", "translation_mm_median", "within_10mm", "stage1_mm_median", "rotation_within_10deg",
            "gripper_accuracy")
    return {"seconds": round(time.time() - t0, 1), **{t: {k: r[k] for k in keys} for t, r in val.items()}}


def run_evaluate_cli(argv=None) -> int:
    """`python -m cpjax.train.evaluate --ckpt DIR ...` (see cpjax/train/evaluate.py)."""
    p = argparse.ArgumentParser(prog="python -m cpjax.train.evaluate", description="evaluate a checkpoint")
    p.add_argument("--ckpt", required=True, help="a checkpoint directory (RUN/checkpoint) or a run directory")
    p.add_argument("--tasks", default=None, help="comma-separated (default: the tasks it was trained on)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--video", type=int, default=0, help="write this many rollouts a task as mp4")
    p.add_argument("--out", default=None, help="where results go (default: the run directory)")
    return _guarded(_evaluate, p.parse_args(argv))


def _evaluate(args) -> int:
    import jax

    from cpjax.train import checkpoint, loop
    from cpjax.train.evaluate import evaluate
    from cpjax.train.step import init_state

    ckpt = Path(args.ckpt)
    if (ckpt / loop.CKPT_NAME / "meta.json").exists():
        ckpt = ckpt / loop.CKPT_NAME
    cfg = config_from_checkpoint(ckpt)
    tasks = tuple(t.strip() for t in (args.tasks or cfg.train.tasks).split(",") if t.strip())
    _check_tasks(tasks)
    episodes = args.episodes or cfg.eval.episodes
    seeds = args.seeds or cfg.eval.seeds
    if episodes < 1 or seeds < 1 or args.video < 0:
        raise BadInput(f"--episodes and --seeds must be >= 1 and --video >= 0, got {episodes}, {seeds}, {args.video}")
    try:
        # Only the network's fields matter to evaluation: a checkpoint that predates a training
        # field (its config lacks it) still evaluates.
        state = checkpoint.restore(ckpt, init_state(cfg), cfg, only="net.")
    except checkpoint.CheckpointError as e:
        raise BadInput(str(e)) from None
    t0 = time.time()
    results, videos = evaluate(state.params, cfg, tasks, episodes, seeds, args.video, _eval_progress)
    out = Path(args.out) if args.out else ckpt.parent
    out.mkdir(parents=True, exist_ok=True)
    print(_write_results(out, results, videos))
    n = episodes * seeds * len(tasks)
    dt = time.time() - t0
    print(json.dumps({"ckpt": str(ckpt), "episodes": n, "seconds": round(dt, 1), "episodes_per_second": round(n / dt, 2),
                      "device": jax.devices()[0].device_kind,
                      "average_success": sum(r["success_mean"] for r in results.values()) / len(results)}))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpjax.train", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu_tiny", help="preset: cpu_tiny (default), gpu_small, paper")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override, e.g. train.steps=50")
    p.add_argument("--out", default=None, help="run directory (default runs/<config>)")
    p.add_argument("--data", default=None, help="demo dataset directory (generated there if absent)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation sweep")
    p.add_argument("--video", type=int, default=0, help="write this many evaluation rollouts a task as mp4")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="multi-host: process 0's address")
    p.add_argument("--num-processes", type=int, default=1, help="multi-host: how many processes (hosts)")
    p.add_argument("--process-id", type=int, default=0, help="multi-host: this process's id, 0..N-1")
    return _guarded(cmd_train, p.parse_args(argv))


if __name__ == "__main__":
    import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)

    sys.exit(main())
