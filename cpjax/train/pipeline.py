"""The pipeline of `python -m cpjax.train`: demos, training, validation, evaluation.

1. demos: train.episodes + train.val_episodes expert demonstrations of each of the config's
   tasks, generated into data/demos/<hash of tasks, count, seed, simulator config and code>
   unless already there (variants with the dynamic-view stream record every camera along
   motions: `config.demo_sim`);
   variants D-F: the gaze pretraining their GLC comes from (`gaze_presets.of_policy`), run
   into data/gaze/<hash> unless already there (`pretrain_gaze.ensure_pretrained`: D, E and F
   share it), with its own demos and videos;
2. training: train.steps jitted steps on the first train.episodes demos of each task,
   metrics.jsonl and an atomic checkpoint in --out;
3. validation (train.val_episodes > 0): the policy's keypose error at every keyframe of the
   held-out demos, validation.json and a table (cpjax.train.validate);
4. evaluation: eval.episodes x eval.seeds episodes a task with the policy in the loop (its
   programs compile in a thread while training runs, cpjax.train.evaluate.precompile);
   results.json and results.md (a Markdown table) in --out, the table on stdout, then one
   last line of JSON with the timings and the fraction of demos whose expert succeeded.
"""

from __future__ import annotations

import concurrent.futures as cf
import sys
import time
from pathlib import Path

import jax
from jax.experimental import multihost_utils

from cpjax import config as cfgmod
from cpjax import cli, io
from cpjax.errors import EXIT_DIVERGED, BadInput
from cpjax.sim.tasks import get_task, vocabulary
from cpjax.train import data, distributed, gaze_presets, loop, pretrain_gaze, validate
from cpjax.train.distributed import is_writer
from cpjax.train.evaluate import evaluate, precompile, progress_line, write_results
from cpjax.train.state import init_state


def config_of_args(name: str, overrides: list[str]) -> cfgmod.Config:
    """The preset `name` with `--set` overrides, validated (`cfgmod.validate`), its tasks
    known and their instructions within net.text_len; BadInput otherwise. Reads, writes and
    compiles nothing, so `run` refuses bad input before any work."""
    cfg = cfgmod.apply_overrides(cfgmod.preset(name), overrides)
    if not cfg.train.task_list:
        raise BadInput("no task given: train.tasks needs at least one name")
    if cfgmod.is_dual(cfg):
        gaze_presets.of_policy(cfg)  # ConfigError naming a gaze preset or override that does not fit
    cfgmod.check_instructions(cfg, [get_task(t) for t in cfg.train.task_list])
    return cfg


def _join(args) -> None:
    """Join a multi-process run when --coordinator is given (before JAX touches a device)."""
    if args.coordinator is None:
        if args.num_processes != 1 or args.process_id != 0:
            raise BadInput("--num-processes and --process-id need --coordinator HOST:PORT")
        return
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        raise BadInput(str(e)) from None


def run(args) -> int:
    """The whole pipeline for parsed command-line `args` (see the module docstring); its exit
    code. Impure: simulation, training, files, terminal output."""
    cfg = config_of_args(args.config, args.set)
    _join(args)
    tasks = cfg.train.task_list
    out = Path(args.out or f"runs/{cfg.name}")
    t0 = time.time()
    n_demos = cfg.train.episodes + cfg.train.val_episodes  # the held-out ones come last
    cache = Path(args.cache)
    sim = cfgmod.demo_sim(cfg)
    data_dir = Path(args.data) if args.data else cache / "demos" / data.demo_key(tasks, n_demos, cfg.train.demo_seed, sim)
    # Everything that would stop the run later is refused now, before demos are made: an
    # unwritable --out or --data, a --resume of another config, a checkpoint in the way.
    loop.check_start(cfg, out, args.resume)
    cli.check_dir(data_dir, "--data")
    counts = {}

    def demo_progress(task, n):
        counts[task] = counts.get(task, 0) + n
        sys.stderr.write(f"\rdemos {task}: {counts[task]}/{n_demos} ({time.time() - t0:.0f}s) ")
        sys.stderr.flush()

    # Process 0 first; the others then find its demos (shared disk) or make the same ones.
    for turn in (True, False):
        if is_writer() == turn:
            data.ensure_demos(data_dir, tasks, n_demos, cfg.train.demo_seed, sim, demo_progress)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"demos {turn}")
    if counts:
        sys.stderr.write("\n")
    t_demos = time.time() - t0
    expert = data.demo_success(data_dir, tasks)
    frozen, gaze_dir, t_gaze = None, None, 0.0
    if cfg.variant in cfgmod.PRETRAINED_VARIANTS and not args.resume:  # a resumed run's is in its checkpoint
        # As the demos: process 0 first; the others then find its run (shared disk) or make the same one.
        for turn in (True, False):
            if is_writer() == turn:
                try:
                    frozen, gaze_dir = pretrain_gaze.ensure_pretrained(gaze_presets.of_policy(cfg), cache)
                except loop.TrainError as e:
                    print(f"error: {e}", file=sys.stderr)
                    return EXIT_DIVERGED
            if jax.process_count() > 1:
                multihost_utils.sync_global_devices(f"gaze {turn}")
        t_gaze = time.time() - t0 - t_demos
    ahead = None if args.no_eval else _precompile_eval(cfg, tasks, args.video)
    try:
        res = loop.train(cfg, data_dir, out, resume=args.resume, frozen=frozen)
    except loop.TrainError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    t_train = time.time() - t0 - t_demos - t_gaze
    report = {"config": cfg.name, "out": str(out), "data": str(data_dir), "device": jax.devices()[0].device_kind,
              "devices": jax.device_count(), "steps": res.steps, "demo_seconds": round(t_demos, 1),
              "expert_success": expert, "variant": cfg.variant, "train_seconds": round(t_train, 1),
              "train_samples_per_second": round(res.samples_per_second, 1), "final_loss": res.last.get("total")}
    if gaze_dir is not None:
        report.update(gaze=str(gaze_dir), gaze_seconds=round(t_gaze, 1))
    if cfg.train.val_episodes:
        report["validation"] = _validate(res.state, cfg, data_dir, tasks, out, res.vocab)
    if not args.no_eval:
        t_eval = time.time()
        report["eval_compiled_ahead"] = _joined(ahead)
        results, videos = evaluate(res.state.params, cfg, tasks, cfg.eval.episodes, cfg.eval.seeds, args.video,
                                   progress_line, vocab=res.vocab, glc_params=res.state.frozen)
        if is_writer():
            print(write_results(out, results, videos))
        report["eval_seconds"] = round(time.time() - t_eval, 1)
        report["success"] = {k: r["success_mean"] for k, r in results.items()}
        report["average_success"] = sum(report["success"].values()) / len(results)
    report["total_seconds"] = round(time.time() - t0, 1)
    if is_writer():
        print(io.dumps(report))
    return 0


def _precompile_eval(cfg, tasks, video):
    """The evaluation's programs compiling in a thread while training runs
    (cpjax.train.evaluate.precompile, from the parameters' shapes): a Future of
    (programs compiled, seconds taken)."""
    shapes = jax.eval_shape(lambda: init_state(cfg))

    def run():
        t0 = time.time()
        n = precompile(shapes.params, cfg, tasks, cfg.eval.episodes, cfg.eval.seeds, video, vocab=vocabulary(),
                       glc_params=shapes.frozen)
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


def _validate(state, cfg, data_dir, tasks, out, vocab):
    """Held-out keypose error (cpjax.train.validate) on the demos after the training ones:
    validation.json and a table; the report's summary, or None (with a line saying why) when
    the dataset (--data) holds none after them."""
    n = cfg.train.val_episodes
    t0 = time.time()
    try:  # training has just verified these shards' checksums
        val = validate.validate(state.params, cfg, data_dir, tasks, cfg.train.episodes, n, vocab, verify=False,
                                glc_params=state.frozen)
    except data.DataError as e:
        sys.stderr.write(f"validation skipped: {e}\n")
        return None
    if is_writer():
        io.write_text(out / "validation.json", io.dumps(val, indent=1, sort_keys=True))
        print(validate.markdown_table(val))
    keys = ("samples", "translation_mm_median", "within_10mm", "stage1_mm_median", "rotation_within_10deg",
            "gripper_accuracy")
    return {"seconds": round(time.time() - t0, 1), **{t: {k: r[k] for k in keys} for t, r in val.items()}}
