"""The training loop: a thin Python loop around the one jitted step that only logs, checkpoints
and guards against non-finite losses (impure: file I/O and terminal output)."""

from __future__ import annotations

import contextlib
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax

from cpjax import cli, io
from cpjax.progress import Progress
from cpjax.sim.tasks import vocabulary
from cpjax.train import checkpoint, data
from cpjax.train.distributed import is_writer, local_value, make_mesh, replicate
from cpjax.train.gaze_presets import dynamic_spec
from cpjax.train.state import TrainState, init_state
from cpjax.train.step import make_train_step

CKPT_NAME = "checkpoint"
METRICS_NAME = "metrics.jsonl"


class TrainError(RuntimeError):
    """Training stopped: a non-finite loss, gradient or update (the last checkpoint, always
    finite, is kept)."""


class TrainResult(NamedTuple):
    state: TrainState
    vocab: tuple[str, ...]  # the instruction vocabulary it trained with
    steps: int
    seconds: float  # wall time of the loop (compilation included)
    samples_per_second: float  # after the first (compiling) step
    last: dict


def _scalars(m: dict) -> dict:
    m = {k: local_value(v) for k, v in m.items()}
    return {k: (bool(v) if v.dtype == bool else float(v)) for k, v in m.items()}


def check_start(cfg, out_dir, resume: bool, allowed: tuple[str, ...] = checkpoint.RESUMABLE_DIFFERENCES,
                steps: tuple[str, int] | None = None) -> dict | None:
    """Refuse, before any work (demos, compilation), a run that could not start or finish
    writing: `out_dir` not a writable directory; with `resume`, no checkpoint there, one of
    another config (`checkpoint.check_config` with the differences `allowed`), or one already
    past the run's steps (`steps`: (field name, value), default ("train.steps",
    cfg.train.steps)); without it, a checkpoint already there. Returns the checkpoint's
    metadata when resuming. The gaze pretraining's command uses it too."""
    out = cli.check_dir(out_dir, "--out")
    ckpt = out / CKPT_NAME
    if not resume:
        if ckpt.exists():
            raise checkpoint.CheckpointError(f"{ckpt} exists: pass --resume to continue it, or choose another --out")
        return None
    meta = checkpoint.read_meta(ckpt)
    checkpoint.check_config(meta, cfg, ckpt, allowed)
    name, total = steps or ("train.steps", cfg.train.steps)
    if meta["step"] > total:
        raise checkpoint.CheckpointError(f"{ckpt} is at step {meta['step']}, past {name}={total}: "
                                         f"set {name} to at least that to resume it")
    return meta


def keep_logged_steps(log: Path, last: int) -> None:
    """metrics.jsonl without the lines of steps after `last` (the checkpoint a run resumes
    from): the steps a killed run logged after its last checkpoint are trained again."""
    if not log.exists():
        return
    lines = [x for x in log.read_text().splitlines() if x.strip()]
    kept = [x for x in lines if json.loads(x).get("step", 0) <= last]
    if len(kept) < len(lines):
        io.write_text(log, "".join(x + "\n" for x in kept))


def train(cfg, data_dir, out_dir, *, resume: bool = False, progress: bool = True, frozen=None) -> TrainResult:
    """Train `cfg` on the first train.episodes demos a task in `data_dir` (those after them
    are held out for validation); checkpoints and metrics.jsonl go to `out_dir`.

    resume: continue from out_dir/checkpoint (which must come from the same config, but for
    the step count and logging); with the same train.steps the continued run equals an
    uninterrupted one bit for bit (a larger train.steps stretches the cosine schedule), and
    metrics.jsonl keeps one line a logged step. Raises data.DataError,
    checkpoint.CheckpointError, TrainError.

    frozen: the pretrained GLC variants D-F freeze (`pretrain_gaze.ensure_pretrained`); a
    resumed run reads its own from the checkpoint.
    """
    out = Path(out_dir)
    check_start(cfg, out, resume)
    spec = dynamic_spec(cfg)
    if spec is not None and not spec.trainable and frozen is None and not resume:
        raise ValueError(f"variant {cfg.variant} freezes a pretrained GLC: pass it as frozen")
    state = init_state(cfg, frozen)
    ckpt = out / CKPT_NAME
    vocab = vocabulary()
    if resume:  # the instruction ids it learnt stay its own
        state = checkpoint.restore(ckpt, state, cfg)
        vocab = checkpoint.read_vocab(ckpt) or vocab
    samples, index, frames = data.load_training(data_dir, cfg, vocab, episodes=(0, cfg.train.episodes))
    mesh = make_mesh()
    writer = is_writer()  # in a multi-process run, process 0 writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        keep_logged_steps(out / METRICS_NAME, int(local_value(state.step)))
    state = replicate(state, mesh)
    samples, index, frames = replicate(samples, mesh), replicate(index, mesh), replicate(frames, mesh)
    step_fn = make_train_step(cfg, mesh, state.params)

    start = int(local_value(state.step))
    total = cfg.train.steps
    bar = Progress(total, "train", start, progress and writer)
    t0 = time.time()
    t_first, last = None, {}
    saved = start if resume else None  # the step the checkpoint on disk holds
    with (open(out / METRICS_NAME, "a") if writer else contextlib.nullcontext()) as log:
        for i in range(start, total):
            state, metrics = step_fn(state, samples, index, frames)
            if t_first is None:
                jax.block_until_ready(state.step)
                t_first = time.time()
            done = i + 1
            log_now, save_now = done % cfg.train.log_every == 0 or done == total, done % cfg.train.ckpt_every == 0 or done == total
            if log_now or save_now:
                last = _scalars(metrics)
                if not last["finite"]:  # the step kept the last finite state; it is not saved again
                    bar.close()
                    bad = sorted(k for k, v in last.items() if isinstance(v, float) and not math.isfinite(v))
                    what = (", ".join(f"{k} = {last[k]}" for k in bad)
                            or f"the update (loss {last['total']:.4g} and grad_norm {last['grad_norm']:.4g} finite, "
                               "the new parameters or optimizer state not)")
                    kept = (f"{ckpt} holds step {saved}, finite (checkpoints refuse inf and nan)" if saved is not None
                            else "no checkpoint was written yet")
                    raise TrainError(f"non-finite training step {int(local_value(state.step)) + 1}: {what}; stopped, {kept}")
            if log_now:
                if writer:
                    log.write(io.dumps({"step": done, "time": round(time.time() - t0, 3), **last}) + "\n")
                    log.flush()
                bar.show(done, f"loss {last['total']:.3f}" + (f" cgc {last['cgc']:.3f} kp {last['cgc1_keypoints']:.0f}"
                                                               if "cgc" in last else ""))
            if save_now:
                if writer:
                    checkpoint.save(ckpt, jax.tree.map(local_value, state), cfg, vocab=vocab)
                saved = done
    jax.block_until_ready(state)
    dt = time.time() - t0
    n_after = total - start - 1
    sps = n_after * cfg.train.batch / (time.time() - t_first) if (t_first and n_after > 0) else 0.0
    return TrainResult(state, vocab, total - start, dt, sps, last)
