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

from cpjax.progress import Progress
from cpjax.sim.tasks import vocabulary
from cpjax.train import checkpoint, data
from cpjax.train.distributed import is_writer, local_value, make_mesh, replicate
from cpjax.train.state import TrainState, init_state
from cpjax.train.step import make_train_step

CKPT_NAME = "checkpoint"
METRICS_NAME = "metrics.jsonl"


class TrainError(RuntimeError):
    """Training stopped: a non-finite loss or gradient (the last good checkpoint is kept)."""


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


def train(cfg, data_dir, out_dir, *, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train `cfg` on the first train.episodes demos a task in `data_dir` (those after them
    are held out for validation); checkpoints and metrics.jsonl go to `out_dir`.

    resume: continue from out_dir/checkpoint (which must come from the same config, but for
    the step count and logging); with the same train.steps the continued run equals an
    uninterrupted one bit for bit (a larger train.steps stretches the cosine schedule).
    Raises data.DataError, checkpoint.CheckpointError, TrainError.
    """
    out = Path(out_dir)
    state = init_state(cfg)
    ckpt = out / CKPT_NAME
    vocab = vocabulary()
    if resume:  # the instruction ids it learnt stay its own
        state = checkpoint.restore(ckpt, state, cfg)
        vocab = checkpoint.read_vocab(ckpt) or vocab
    elif ckpt.exists():
        raise checkpoint.CheckpointError(f"{ckpt} exists: pass --resume to continue it, or choose another --out")
    samples, index = data.load_samples(data_dir, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, vocab,
                                       episodes=(0, cfg.train.episodes))
    mesh = make_mesh()
    writer = is_writer()  # in a multi-process run, process 0 writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    state = replicate(state, mesh)
    samples, index = replicate(samples, mesh), replicate(index, mesh)
    step_fn = make_train_step(cfg, mesh, state.params)

    start = int(local_value(state.step))
    total = cfg.train.steps
    bar = Progress(total, "train", start, progress and writer)
    t0 = time.time()
    t_first, last = None, {}
    with (open(out / METRICS_NAME, "a") if writer else contextlib.nullcontext()) as log:
        for i in range(start, total):
            state, metrics = step_fn(state, samples, index)
            if t_first is None:
                jax.block_until_ready(state.step)
                t_first = time.time()
            done = i + 1
            if done % cfg.train.log_every == 0 or done == total:
                last = _scalars(metrics)
                if not last["finite"]:
                    bar.close()
                    bad = sorted(k for k, v in last.items() if isinstance(v, float) and not math.isfinite(v))
                    raise TrainError(f"non-finite training step {int(local_value(state.step)) + 1}: {', '.join(bad) or 'loss'} "
                                     f"= {', '.join(str(last[k]) for k in bad)}; stopped, the last good checkpoint "
                                     f"is {ckpt if ckpt.exists() else 'none (none was written yet)'}")
                if writer:
                    log.write(json.dumps({"step": done, "time": round(time.time() - t0, 3), **last}) + "\n")
                    log.flush()
                bar.show(done, f"loss {last['total']:.3f}")
            if writer and (done % cfg.train.ckpt_every == 0 or done == total):
                checkpoint.save(ckpt, jax.tree.map(local_value, state), cfg, vocab=vocab)
    jax.block_until_ready(state)
    dt = time.time() - t0
    n_after = total - start - 1
    sps = n_after * cfg.train.batch / (time.time() - t_first) if (t_first and n_after > 0) else 0.0
    return TrainResult(state, vocab, total - start, dt, sps, last)
