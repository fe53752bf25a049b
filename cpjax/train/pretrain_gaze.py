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
import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax.errors import EXIT_DIVERGED, BadInput
from cpjax.nets import glc as glclib
from cpjax.progress import Progress
from cpjax.render import egocentric as eg
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import get_task
from cpjax.train import checkpoint, data, gaze, loop
from cpjax.train import videos as vid

CKPT_NAME = loop.CKPT_NAME  # the same layout as a policy run
METRICS_NAME = loop.METRICS_NAME
REPORT_NAME = "report.json"
THRESHOLDS = (0.02, 0.05, 0.10)  # "within 2 / 5 / 10% of the image width"


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    name: str = "cpu_tiny"
    tasks: str = "push_buttons,slide_block_to_color_target"
    episodes: int = 16  # demos a task to train on (two clips each)
    val_episodes: int = 4  # held-out demos a task after those
    demo_seed: int = 0
    log_every: int = 10
    ckpt_every: int = 100
    eval_batch: int = 8  # clips a forward pass in evaluation
    sim: SimConfig = SimConfig(record_all=True)
    ego: eg.EgoConfig = eg.EgoConfig()
    gaze: gaze.GazeConfig = gaze.GazeConfig()

    @property
    def task_list(self) -> tuple[str, ...]:
        return tuple(t for t in self.tasks.split(",") if t)


def _glc(name: str) -> glclib.GLCConfig:
    return dataclasses.replace(glclib.GLC_SIZES[name], in_channels=4)  # RGB-D


def _sim(name: str) -> SimConfig:
    return dataclasses.replace(cfgmod.preset(name).sim, record_all=True)


# Each video's camera turned by up to 10 degrees (egocentric.EgoConfig.look): the end-effector's
# pixel then varies between videos as well as along them (docs/gaze.md: the priors' median
# error on slide_block rises from 3.4-3.7 px to 6.6-7.4 px of 64, on push_buttons from 6.8-7.2
# to 11.1-11.3 px).
LOOK = 10.0

PRESETS = {
    # Two tasks, 16 + 4 demos each, 64 x 64 videos, GLC's cpu_tiny: data and training within
    # 10 minutes on 2 CPU cores (docs/gaze.md). 64 clips; 600 steps of 8 = 75 epochs.
    "cpu_tiny": PretrainConfig("cpu_tiny", sim=_sim("cpu_tiny"), ego=eg.EgoConfig(size=64, look=LOOK),
                               gaze=gaze.GazeConfig(glc=_glc("cpu_tiny"), batch=8, steps=600, peak_lr=1e-2, warmup=30,
                                                    sigma=1.0)),
    # The 3 core tasks, 100 + 25 demos, 128 x 128 videos, GLC's gpu_small: 600 clips, 15
    # epochs at batch 32 is 282 steps; 2000 here.
    "gpu_small": PretrainConfig("gpu_small", tasks=cfgmod.CORE_TASKS, episodes=100, val_episodes=25, log_every=50,
                                ckpt_every=500, eval_batch=32, sim=_sim("gpu_small"), ego=eg.EgoConfig(size=128, look=LOOK),
                                gaze=gaze.GazeConfig(glc=_glc("gpu_small"), batch=32, steps=2000, peak_lr=5e-3, warmup=100,
                                                     sigma=2.0)),
    # The paper: 18 tasks x 100 demos x 2 stages = 3,600 videos of 224 x 224 (resized to GLC's
    # 256), 15 epochs at batch 16 = 3,375 steps.
    "paper": PretrainConfig("paper", tasks="all", episodes=100, val_episodes=25, log_every=100, ckpt_every=500,
                            eval_batch=16, sim=_sim("paper"), ego=eg.EgoConfig(size=224, look=LOOK),
                            gaze=gaze.GazeConfig(glc=_glc("paper"), batch=16, steps=3375, warmup=300)),
}

RANGES = {
    "episodes": cfgmod.EPISODES, "val_episodes": cfgmod.EPISODES, "demo_seed": cfgmod.SEED,
    "log_every": cfgmod.COUNT, "ckpt_every": cfgmod.COUNT, "eval_batch": cfgmod.COUNT,
    **{k: v for k, v in cfgmod.RANGES.items() if k.startswith("sim.")},
}
# Fields a run may change on --resume: how often it logs and saves, and its evaluation batch.
RESUMABLE = ("log_every", "ckpt_every", "eval_batch")


def config_of_args(name: str, overrides: list[str]) -> PretrainConfig:
    """The preset with --set overrides, every number in range and the tasks known; ConfigError
    (one line) otherwise. Touches no file."""
    if name not in PRESETS:
        raise cfgmod.ConfigError(f"unknown config preset {name!r}; known presets: {', '.join(PRESETS)}")
    cfg = cfgmod.assign(PRESETS[name], overrides)
    cfgmod.check_ranges(cfg, RANGES)
    cfgmod.check_sim(cfg.sim)
    if cfg.sim.control.record_every <= 0 or not cfg.sim.record_all:
        raise cfgmod.ConfigError("gaze pretraining renders its videos from motion frames: it needs "
                                 "sim.record_all=true and sim.control.record_every > 0")
    if cfg.tasks == "all":
        from cpjax.sim.tasks import TASKS
        cfg = dataclasses.replace(cfg, tasks=",".join(TASKS))
    if not cfg.task_list:
        raise BadInput("no task given: tasks needs at least one name")
    for t in cfg.task_list:
        get_task(t)  # BadInput naming an unknown task
    return cfg


def videos_key(demo_key: str, ego: eg.EgoConfig) -> str:
    """A short hash naming the videos of the demos `demo_key` (`data.demo_key`: tasks, count,
    seed, simulator config and code) rendered with `ego`."""
    blob = json.dumps({"demos": demo_key, "ego": dataclasses.asdict(ego)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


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
    tasks = cfg.task_list
    out = Path(args.out or f"runs/gaze_{cfg.name}")
    n_demos = cfg.episodes + cfg.val_episodes
    demo_key = data.demo_key(tasks, n_demos, cfg.demo_seed, cfg.sim)
    demos_dir = Path(args.data) if args.data else Path("data/demos") / demo_key
    videos_dir = Path(args.videos) if args.videos else Path("data/videos") / videos_key(demo_key, cfg.ego)
    loop.check_start(cfg, out, args.resume, RESUMABLE, ("gaze.steps", cfg.gaze.steps))
    cli.check_dir(demos_dir, "--data")
    cli.check_dir(videos_dir, "--videos")
    t0 = time.time()
    counts: dict[str, int] = {}

    def progress(what):
        def show(task, n):
            counts[what, task] = counts.get((what, task), 0) + n
            sys.stderr.write(f"\r{what} {task}: {counts[what, task]}/{n_demos} ({time.time() - t0:.0f}s) ")
            sys.stderr.flush()
        return show

    data.ensure_demos(demos_dir, tasks, n_demos, cfg.demo_seed, cfg.sim, progress("demos"))
    t_demos = time.time() - t0
    vid.ensure_videos(videos_dir, demos_dir, tasks, cfg.ego, cfg.sim.control.record_every, progress("videos"))
    if counts:
        sys.stderr.write("\n")
    t_videos = time.time() - t0 - t_demos
    size = cfg.gaze.glc.image_size
    split = {"train": (0, cfg.episodes), "val": (cfg.episodes, n_demos)}
    train_clips = vid.load_clips(videos_dir, tasks, split["train"], "virtual", size)
    res = train(cfg, train_clips, out, args.resume)
    if res is None:
        return EXIT_DIVERGED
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
    text = io.dumps(report)
    io.write_text(out / REPORT_NAME, text + "\n")
    print(text)
    return 0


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
