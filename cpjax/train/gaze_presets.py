"""The gaze pretraining's configs (`python -m cpjax.train.pretrain_gaze`): `PretrainConfig`, its
presets and their checks, and the pretraining a policy variant with the dynamic-view stream
reads (`of_policy`: its GLC, its egocentric camera and, for variants D-F, the pretrained GLC
it freezes). Configs only: no I/O, nothing compiled, so the train step, the evaluation and
the pretraining command all import it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

from cpjax import config as cfgmod
from cpjax.errors import BadInput
from cpjax.nets import glc as glclib
from cpjax.nets.dynamic import DynamicSpec
from cpjax.render import egocentric as eg
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import get_task
from cpjax.train import gaze

CKPT_NAME = "checkpoint"  # as loop.CKPT_NAME: a pretraining run has a policy run's layout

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
    "cpu_tiny": PretrainConfig("cpu_tiny", sim=_sim("cpu_tiny"), ego=eg.EgoConfig(size=64, look=LOOK, stride=2),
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


@functools.lru_cache(maxsize=None)
def code_fingerprint(*parts: str) -> str:
    """sha256 of the source of cpjax's modules under `parts` (paths relative to cpjax/, a
    folder meaning every .py file in it): what else, beside a config, decides a cached
    artefact."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for part in parts:
        files = sorted((root / part).rglob("*.py")) if (root / part).is_dir() else [root / part]
        for f in files:
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


# The code a video dataset and a pretrained GLC depend on, beyond the demos' (in demo_key).
VIDEO_CODE = ("render", "train/videos.py")
GAZE_CODE = VIDEO_CODE + ("nets/glc.py", "nets/layers.py", "losses/saliency.py", "optim", "train/gaze.py", "train/pretrain_gaze.py")


def videos_key(demo_key: str, ego: eg.EgoConfig) -> str:
    """A short hash naming the videos of the demos `demo_key` (`data.demo_key`: tasks, count,
    seed, simulator config and code) rendered with `ego` by this code (VIDEO_CODE)."""
    blob = json.dumps({"demos": demo_key, "ego": dataclasses.asdict(ego), "code": code_fingerprint(*VIDEO_CODE)},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]




@functools.lru_cache(maxsize=None)
def of_policy(cfg: cfgmod.Config) -> PretrainConfig:
    """The gaze pretraining a policy config with the dynamic-view stream reads: the preset
    dynamic.gaze (default: the policy preset's own name) with dynamic.gaze_set's overrides.
    Its GLC config is the policy's dynamic-view network (variant C trains one from scratch
    with those sizes), its egocentric camera renders the policy's dynamic view, and variants
    D-F freeze the GLC that pretraining trains. ConfigError (one line) when it does not fit
    the policy: another zoom than net.zoom, an egocentric image that GLC's token grid does
    not divide (the dynamic view's features are pooled on that grid)."""
    dyn = cfg.dynamic
    name = dyn.gaze or cfg.name
    sets = [s.strip() for s in dyn.gaze_set.split(";") if s.strip()]
    try:
        pre = config_of_args(name, sets)
    except cfgmod.ConfigError as e:
        raise cfgmod.ConfigError(f"dynamic.gaze / dynamic.gaze_set: {e}") from None
    h = pre.gaze.glc.token_grid[1]
    if pre.ego.size % h:
        raise cfgmod.ConfigError(f"dynamic.gaze_set: ego.size={pre.ego.size} is not a multiple of GLC's token grid "
                                 f"side {h} (the dynamic view's features are pooled on that grid)")
    if pre.ego.zoom != cfg.net.zoom:
        raise cfgmod.ConfigError(f"dynamic.gaze_set: ego.zoom={pre.ego.zoom} differs from net.zoom={cfg.net.zoom}: "
                                 "both stages' dynamic views must zoom as the static ones do")
    return pre


def pretrain_key(pre: PretrainConfig) -> str:
    """A short hash naming a pretraining run of `pre` (every field, and the code it runs,
    GAZE_CODE; the demos' code is in data.demo_key's fingerprint, which the caller adds): the
    cache key of a pretrained GLC that variants D, E and F share."""
    blob = json.dumps({**cfgmod.flatten(pre), "code": code_fingerprint(*GAZE_CODE)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def dynamic_spec(cfg: cfgmod.Config) -> DynamicSpec | None:
    """The dynamic-view stream of cfg's variant (None for A and B): the pretraining's GLC and
    egocentric camera (`of_policy`), whether H_4 is used and whether GLC trains."""
    if not cfgmod.is_dual(cfg):
        return None
    pre = of_policy(cfg)
    return DynamicSpec(glc=pre.gaze.glc, ego=pre.ego, heatmap=cfg.variant in cfgmod.HEATMAP_VARIANTS,
                       trainable=cfg.variant not in cfgmod.PRETRAINED_VARIANTS, top_k=cfg.dynamic.top_k)
