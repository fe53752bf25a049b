"""`python -m cpjax.train.pretrain_gaze`: the dynamic-view stream's position-aware pretraining
(the paper's Section 3.3), from nothing to a pretrained GLC and its error table.

    python -m cpjax.train.pretrain_gaze [--config cpu_tiny|gpu_small|paper] [--set field=value ...]
                                        [--out runs/gaze_NAME] [--data DIR] [--videos DIR] [--resume]

1. demos with every camera along every motion (sim.record_all), generated and cached as
   `cpjax.train` does (--data, default data/demos/<hash>);
2. egocentric videos from the dynamic virtual camera, two a demo (`cpjax.train.videos`;
   --videos, default data/videos/<hash>), generated and cached;
3. GLC trained on the first `episodes` demos' clips a task (`cpjax.train.gaze`: 8 sorted
   random frames a clip, GLC's KL to a Gaussian at the end-effector, LAMB with warm-up and
   cosine), with a progress bar, metrics.jsonl, an atomic checkpoint every ckpt_every steps
   and at the end (--resume continues it bit for bit), and the NaN guard;
4. its quality on the next `val_episodes` demos' clips (`evaluate`): the end-effector pixel
   error of the saliency argmax (median, p90, within 2 / 5 / 10% of the image width) against
   the image centre and the training clips' mean end-effector pixel, on the virtual videos and
   on the raw wrist camera's (where the label hardly moves), per task and overall; report.json
   in --out and the same JSON as the last line on stdout.

Optimizer: LAMB (`cpjax.optim.lamb`), as the policy's: per-layer trust ratios make one
learning rate work for GLC's convolutions, attention and decoder at every size, and it is
the optimizer whose behaviour is already measured here; the paper gives only "15 epochs".

Bad input (unknown preset, field or task, a malformed or out-of-range value, a corrupt
dataset, a checkpoint of another config) prints one line and exits 2; a non-finite step stops
training with exit 3, keeping the last good checkpoint.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli, io
from cpjax.errors import EXIT_DIVERGED
from cpjax.nets import glc as glclib
from cpjax.progress import Progress
from cpjax.train import checkpoint, data, gaze, loop
from cpjax.train import videos as vid
from cpjax.train.gaze_presets import (  # noqa: F401  (re-exported: the command's presets and checks)
    LOOK,
    PRESETS,
    RANGES,
    RESUMABLE,
    PretrainConfig,
    config_of_args,
    pretrain_key,
    videos_key,
)

CKPT_NAME = loop.CKPT_NAME  # the same layout as a policy run
METRICS_NAME = loop.METRICS_NAME
REPORT_NAME = "report.json"
THRESHOLDS = (0.02, 0.05, 0.10)  # "within 2 / 5 / 10% of the image width"


# ----------------------------------------------------------------------------- evaluation


def windows(length: int, k: int) -> np.ndarray:
    """Every frame of a clip of `length` valid frames exactly once, in ceil(length / k)
    windows of k sorted frames spread over the clip as training draws them (window j: frames
    j, j + g, j + 2g, ... for g windows; a short window repeats its last frame): int [g, k]."""
    g = max(1, math.ceil(length / k))
    idx = np.arange(g)[:, None] + g * np.arange(k)[None]
    last = np.minimum(np.arange(g) + g * ((length - 1 - np.arange(g)) // g), length - 1)
    return np.minimum(idx, last[:, None])


def predict(params, clips: vid.Clips, g: glclib.GLCConfig, batch: int) -> np.ndarray:
    """The saliency argmax of every valid frame in input pixels: float32 [N, F, 2] (NaN on
    padding). One compile: windows of g.frames frames go through in batches of `batch`."""
    # The argmax on the saliency grid, back to input pixels: to_saliency_pixels's map with the
    # two sizes swapped.
    fwd = jax.jit(lambda p, x: gaze.to_saliency_pixels(gaze.argmax_pixels(glclib.glc(p, x, g).saliency),
                                                       g.saliency_shape[2], g.image_size))
    rows = [(i, w) for i, n in enumerate(clips.lengths) for w in windows(int(n), g.frames)]
    out = np.full((*clips.uv.shape[:2], 2), np.nan, np.float32)
    for s in range(0, len(rows), batch):
        part = rows[s:s + batch]
        pad = part + [part[-1]] * (batch - len(part))
        x = np.stack([clips.video[i, w] for i, w in pad])
        pred = np.asarray(fwd(params, jnp.asarray(x)))[:len(part)]  # [b, k, 2] input pixels
        for (i, w), p in zip(part, pred):
            out[i, w] = p
    return out


def error_stats(err: np.ndarray, width: int) -> dict:
    """Median, p90 and the fractions within 2 / 5 / 10% of the width, of pixel errors [n]."""
    if err.size == 0:
        return {"frames": 0}
    out = {"frames": int(err.size), "median": float(np.median(err)), "p90": float(np.percentile(err, 90))}
    out.update({f"within_{round(100 * t)}pct": float(np.mean(err <= t * width)) for t in THRESHOLDS})
    return out


def evaluate(params, clips: vid.Clips, train_mean: np.ndarray, g: glclib.GLCConfig, batch: int,
             tasks: tuple[str, ...]) -> dict:
    """{"all" | task: {"model" | "centre" | "train_mean": error_stats}} over the frames of
    `clips` where the end-effector is in view (never padding: `videos.Clips`)."""
    pred = predict(params, clips, g, batch)
    valid = clips.visible
    centre = np.full(2, 0.5 * g.image_size - 0.5, np.float32)
    res = {}
    for name, sel in [("all", np.ones(len(clips.task), bool))] + [(t, clips.task == i) for i, t in enumerate(tasks)]:
        m = valid & sel[:, None]
        uv = clips.uv[m]
        res[name] = {"model": error_stats(np.linalg.norm(pred[m] - uv, axis=-1), g.image_size),
                     "centre": error_stats(np.linalg.norm(uv - centre, axis=-1), g.image_size),
                     "train_mean": error_stats(np.linalg.norm(uv - train_mean, axis=-1), g.image_size)}
    return res


def mean_pixel(clips: vid.Clips) -> np.ndarray:
    """The mean end-effector pixel over the frames where it is in view (NaN if none)."""
    return clips.uv[clips.visible].mean(0) if clips.visible.any() else np.full(2, np.nan, np.float32)


# ----------------------------------------------------------------------------- the run


def _scalars(m: dict) -> dict:
    return {k: (bool(v) if np.asarray(v).dtype == bool else float(v)) for k, v in jax.device_get(m).items()}


def train(cfg: PretrainConfig, train_clips: vid.Clips, out: Path, resume: bool, progress: bool = True):
    """The training loop on device-resident clips: (final GazeState, the last logged step's
    metrics, seconds, clips a second after the first step), or None after printing why when a
    step was not finite (the guard kept the state; the last checkpoint stays as it was)."""
    g = cfg.gaze
    step_fn = gaze.make_gaze_step(g)
    state = gaze.init_gaze_state(g)
    log = out / METRICS_NAME
    if resume:
        state = jax.tree.map(jnp.asarray, checkpoint.restore(out / CKPT_NAME, state, cfg, RESUMABLE))
        start = int(state.step)
        loop.keep_logged_steps(log, start)  # steps logged after the checkpoint are trained again
    else:
        start = 0
        out.mkdir(parents=True, exist_ok=True)
        log.unlink(missing_ok=True)
    dev = (jnp.asarray(train_clips.video), jnp.asarray(train_clips.uv), jnp.asarray(train_clips.visible),
           jnp.asarray(train_clips.lengths))
    bar = Progress(g.steps, "pretrain_gaze", start=start, enabled=progress)
    t0, t_first, last = time.time(), None, {}
    with open(log, "a", encoding="utf-8") as f:
        for n in range(start + 1, g.steps + 1):
            state, m = step_fn(state, *dev)
            if not bool(m["finite"]):
                bar.close()
                print(f"error: step {n} was not finite (loss {float(m['loss'])}, grad norm {float(m['grad_norm'])}); "
                      f"stopped, the last good checkpoint in {out / CKPT_NAME} is kept", file=sys.stderr)
                return None
            if t_first is None:
                t_first = time.time()
            if n % cfg.log_every == 0 or n == g.steps:
                last = _scalars(m)
                f.write(io.dumps({"step": n, **last}) + "\n")
                f.flush()
                bar.show(n, f"loss {last['loss']:.3f} err {last['pixel_error']:.2f}")
            if n % cfg.ckpt_every == 0 or n == g.steps:
                checkpoint.save(out / CKPT_NAME, state, cfg)
    bar.close()
    seconds = time.time() - t0
    rate = (g.steps - start - 1) * g.batch / (time.time() - t_first) if t_first and g.steps - start > 1 else 0.0
    return state, last, seconds, rate


def run(args) -> int:
    cfg = config_of_args(args.config, args.set)
    out = Path(args.out or f"runs/gaze_{cfg.name}")
    report = pretrain(cfg, out, args.data, args.videos, args.resume)
    if report is None:
        return EXIT_DIVERGED
    print(io.dumps(report))
    return 0


def pretrain(cfg: PretrainConfig, out: Path, data_dir=None, videos_dir=None, resume: bool = False,
             progress: bool = True, cache: str | os.PathLike = "data") -> dict | None:
    """The whole pretraining of `cfg` into `out` (module docstring's steps 1-4): its report
    (also written as out/report.json), or None when a step was not finite (the reason on
    stderr). data_dir, videos_dir: None for cache/demos/<hash> and cache/videos/<hash>."""
    tasks = cfg.task_list
    n_demos = cfg.episodes + cfg.val_episodes
    demo_key = data.demo_key(tasks, n_demos, cfg.demo_seed, cfg.sim)
    demos_dir = Path(data_dir) if data_dir else Path(cache) / "demos" / demo_key
    videos_dir = Path(videos_dir) if videos_dir else Path(cache) / "videos" / videos_key(demo_key, cfg.ego)
    loop.check_start(cfg, out, resume, RESUMABLE, ("gaze.steps", cfg.gaze.steps))
    cli.check_dir(demos_dir, "--data")
    cli.check_dir(videos_dir, "--videos")
    t0 = time.time()
    counts: dict[str, int] = {}

    def show(what):
        def shown(task, n):
            counts[what, task] = counts.get((what, task), 0) + n
            sys.stderr.write(f"\r{what} {task}: {counts[what, task]}/{n_demos} ({time.time() - t0:.0f}s) ")
            sys.stderr.flush()
        return shown

    data.ensure_demos(demos_dir, tasks, n_demos, cfg.demo_seed, cfg.sim, show("demos"))
    t_demos = time.time() - t0
    vid.ensure_videos(videos_dir, demos_dir, tasks, cfg.ego, cfg.sim.control.record_every, show("videos"))
    if counts:
        sys.stderr.write("\n")
    t_videos = time.time() - t0 - t_demos
    size = cfg.gaze.glc.image_size
    split = {"train": (0, cfg.episodes), "val": (cfg.episodes, n_demos)}
    train_clips = vid.load_clips(videos_dir, tasks, split["train"], "virtual", size)
    res = train(cfg, train_clips, out, resume, progress)
    if res is None:
        return None
    state, last, t_train, rate = res
    report = {"config": cfg.name, "out": str(out), "data": str(demos_dir), "videos": str(videos_dir),
              "device": jax.devices()[0].device_kind, "tasks": list(tasks), "train_clips": len(train_clips.task),
              "steps": cfg.gaze.steps, "epochs": round(cfg.gaze.steps * cfg.gaze.batch / len(train_clips.task), 2),
              "demo_seconds": round(t_demos, 1), "video_seconds": round(t_videos, 1), "train_seconds": round(t_train, 1),
              "train_clips_per_second": round(rate, 1), "final_loss": last.get("loss")}
    t_eval = time.time()
    for source in vid.SOURCES:
        tr = train_clips if source == "virtual" else vid.load_clips(videos_dir, tasks, split["train"], source, size)
        val = vid.load_clips(videos_dir, tasks, split["val"], source, size)
        report[source] = evaluate(state.params, val, mean_pixel(tr), cfg.gaze.glc, cfg.eval_batch, tasks)
        report[source]["val_clips"] = len(val.task)
    report["eval_seconds"] = round(time.time() - t_eval, 1)
    report["total_seconds"] = round(time.time() - t0, 1)
    io.write_text(out / REPORT_NAME, io.dumps(report) + "\n")
    return report


def pretrained_dir(cfg: PretrainConfig, root: str | os.PathLike = "data") -> Path:
    """Where `ensure_pretrained` keeps the pretraining of `cfg`: root/gaze/<hash of every field
    of cfg and of its demos' key> (which holds the simulator's code fingerprint)."""
    demo_key = data.demo_key(cfg.task_list, cfg.episodes + cfg.val_episodes, cfg.demo_seed, cfg.sim)
    return Path(root) / "gaze" / hashlib.sha256(f"{pretrain_key(cfg)} {demo_key}".encode()).hexdigest()[:12]


def ensure_pretrained(cfg: PretrainConfig, root: str | os.PathLike = "data") -> tuple[glclib.GLCParams, Path]:
    """The pretrained GLC of `cfg` and its run directory (`pretrained_dir`): run the whole
    pretraining there first unless a finished one (its report.json) is there, continuing a
    checkpoint a stopped one left, with its demos and videos in root/demos and root/videos
    (the commands' own layout under data/). What variants D, E and F freeze; they share it
    when their configs name the same pretraining. TrainError when a step is not finite."""
    out = pretrained_dir(cfg, root)
    if not (out / REPORT_NAME).exists():
        sys.stderr.write(f"gaze pretraining ({cfg.name}) into {out}\n")
        report = pretrain(cfg, out, resume=(out / CKPT_NAME / "meta.json").exists(), cache=root)
        if report is None:
            raise loop.TrainError(f"the gaze pretraining in {out} stopped at a non-finite step")
    state = checkpoint.restore(out / CKPT_NAME, gaze.init_gaze_state(cfg.gaze), cfg, RESUMABLE)
    return jax.tree.map(jnp.asarray, state.params), out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpjax.train.pretrain_gaze", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu_tiny", help="preset: cpu_tiny (default), gpu_small, paper")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override, e.g. gaze.steps=50, ego.fov=100, episodes=8")
    p.add_argument("--out", default=None, help="run directory (default runs/gaze_<config>)")
    p.add_argument("--data", default=None, help="demo dataset directory (generated there if absent)")
    p.add_argument("--videos", default=None, help="video dataset directory (rendered there if absent)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    return cli.run(run, p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
