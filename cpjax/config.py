"""Frozen configs and the presets cpu_tiny, gpu_small and paper.

A preset is a `Config`; variants come from `dataclasses.replace` or from command-line
overrides `section.field=value` (`apply_overrides`). Unknown presets, fields and malformed
values raise ConfigError with one line naming the problem.
"""

from __future__ import annotations

import dataclasses

from cpjax.errors import BadInput
from cpjax.nets import layers
from cpjax.nets.mvt import NetConfig
from cpjax.sim.config import SimConfig

CORE_TASKS = "push_buttons,slide_block_to_color_target,stack_blocks"


class ConfigError(BadInput):
    """A preset, field or value that does not exist or does not parse."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Demos, optimisation and augmentation of `python -m cpjax.train`."""

    tasks: str = CORE_TASKS  # comma-separated task names
    episodes: int = 10  # expert demos a task to train on
    val_episodes: int = 0  # held-out demos a task after those, for cpjax.train.validate (0: none)
    demo_seed: int = 0
    batch: int = 8  # global batch, split over the local devices
    steps: int = 300
    lr: float = 0.0  # peak LAMB learning rate; 0: the paper's rule 1.0625e-5 x batch
    warmup: int = 30
    weight_decay: float = 1e-4  # the paper's table
    lamb_8bit: bool = False  # the paper trains with 8-bit LAMB
    clip_norm: float = 0.0  # global-norm gradient clipping (0: off)
    seed: int = 0
    aug_translation: float = 0.125  # metres an axis (RVT-2)
    aug_yaw: float = 45.0  # degrees (RVT-2)
    fold_yaw: bool = True  # fold augmented yaws by each task's symmetry (Task.yaw_symmetry)
    stage2_noise: float = 0.05  # cube units of uniform noise on stage 2's centre while training (RVT-2)
    log_every: int = 10
    ckpt_every: int = 100

    @property
    def task_list(self) -> tuple[str, ...]:
        return tuple(t.strip() for t in self.tasks.split(",") if t.strip())

    @property
    def peak_lr(self) -> float:
        return self.lr if self.lr > 0 else 1.0625e-5 * self.batch  # the paper, appendix A


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation sweeps: every episode of a task in one batched rollout."""

    episodes: int = 25  # a task and seed (RLBench's protocol)
    seeds: int = 3
    max_steps: int = 25  # keyframe steps an episode
    seed: int = 1000  # evaluation seeds start here, apart from the demos' seeds


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "cpu_tiny"
    variant: str = "A"  # the paper's ablation: A = RVT-2, static views only
    sim: SimConfig = SimConfig()
    net: NetConfig = NetConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()


VARIANTS = ("A",)  # B-F arrive with the dynamic-view stream and L_cgc

PRESETS = {
    "cpu_tiny": Config(
        "cpu_tiny",
        sim=SimConfig(batch=4),
        net=NetConfig(image_size=64, patch=8, width=64, heads=4, depth_view=1, depth_joint=1, im_channels=16,
                      text_depth=1, head_hidden=64, remat=False),
        # No yaw augmentation at this size: with a handful of demos the tiny network cannot
        # read a +-45 degree scene rotation back out, and every expert keypose has yaw 0.
        train=TrainConfig(tasks="push_buttons", episodes=32, val_episodes=8, batch=8, steps=600, lr=4e-3, warmup=20, aug_yaw=0.0,
                          log_every=10, ckpt_every=100),
        eval=EvalConfig(episodes=10, seeds=1, max_steps=8),
    ),
    "gpu_small": Config(
        "gpu_small",
        sim=SimConfig(batch=256),
        net=NetConfig(image_size=112, patch=8, width=256, heads=8, depth_view=2, depth_joint=2, im_channels=32,
                      head_hidden=256, bf16=True, remat=False),
        train=TrainConfig(episodes=100, val_episodes=25, batch=64, steps=2000, lr=2e-3, warmup=100, log_every=50, ckpt_every=500),
        eval=EvalConfig(episodes=25, seeds=3, max_steps=25),
    ),
    "paper": Config(
        "paper",
        sim=SimConfig(batch=512),
        net=NetConfig(bf16=True),
        train=TrainConfig(episodes=100, val_episodes=25, batch=512, steps=32500, warmup=2000, lamb_8bit=True, log_every=100,
                          ckpt_every=2500),
        eval=EvalConfig(),
    ),
}


def preset(name: str) -> Config:
    """The named preset; ConfigError listing the known ones."""
    if name not in PRESETS:
        raise ConfigError(f"unknown config preset {name!r}; known presets: {', '.join(PRESETS)}")
    return PRESETS[name]


def _parse(text: str, like):
    if isinstance(like, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError("expected true or false")
    if isinstance(like, int):
        return int(text)
    if isinstance(like, float):
        return float(text)
    if isinstance(like, str):
        return text
    raise ValueError(f"cannot set a field of type {type(like).__name__}")


def _set(obj, path: list[str], text: str, full: str):
    names = {f.name for f in dataclasses.fields(obj)}
    if path[0] not in names:
        raise ConfigError(f"unknown config field {full!r}: {type(obj).__name__} has {', '.join(sorted(names))}")
    cur = getattr(obj, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(cur):
            raise ConfigError(f"unknown config field {full!r}: {path[0]} has no fields")
        return dataclasses.replace(obj, **{path[0]: _set(cur, path[1:], text, full)})
    if dataclasses.is_dataclass(cur):
        raise ConfigError(f"config field {full!r} is a section; set one of its fields")
    try:
        value = _parse(text, cur)
    except ValueError as e:
        raise ConfigError(f"malformed value for {full!r}: {text!r} ({e})") from None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value < 0:
        raise ConfigError(f"malformed value for {full!r}: {text!r} (must be >= 0)")
    return dataclasses.replace(obj, **{path[0]: value})


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply `section.field=value` strings, e.g. `sim.batch=8`, `sim.control.move_steps=80`."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"malformed override {item!r}: expected section.field=value")
        key, text = item.split("=", 1)
        cfg = _set(cfg, key.strip().split("."), text.strip(), key.strip())
    if cfg.variant not in VARIANTS:
        raise ConfigError(f"unknown variant {cfg.variant!r}; implemented variants: {', '.join(VARIANTS)}")
    for name in ("batch", "steps", "episodes"):
        if getattr(cfg.train, name) < 1:
            raise ConfigError(f"malformed value for 'train.{name}': {getattr(cfg.train, name)} (must be >= 1)")
    if cfg.net.image_size % cfg.net.patch:
        raise ConfigError(f"malformed value for 'net.image_size': {cfg.net.image_size} is not a multiple of net.patch={cfg.net.patch}")
    if cfg.net.width % cfg.net.heads:
        raise ConfigError(f"malformed value for 'net.width': {cfg.net.width} is not a multiple of net.heads={cfg.net.heads}")
    for name, allowed in (("attention", layers.ATTENTION_IMPLS), ("remat_policy", tuple(layers.REMAT_POLICIES))):
        if getattr(cfg.net, name) not in allowed:
            raise ConfigError(f"malformed value for 'net.{name}': {getattr(cfg.net, name)!r} (one of {', '.join(allowed)})")
    if cfg.train.warmup > cfg.train.steps:
        raise ConfigError(f"malformed value for 'train.warmup': {cfg.train.warmup} exceeds train.steps={cfg.train.steps}")
    sim = cfg.sim
    if sim.batch < 1:
        raise ConfigError(f"malformed value for 'sim.batch': {sim.batch} (must be >= 1)")
    rec = sim.control.record_every
    for phase in ("arm_steps", "gripper_steps"):
        if rec and getattr(sim.control, phase) % rec:
            raise ConfigError(f"malformed value for 'sim.control.record_every': {rec} must divide {phase}={getattr(sim.control, phase)}")
    return cfg


def flatten(cfg) -> dict:
    """{"section.field": value} of every leaf field of a config (what checkpoints store)."""
    out = {}

    def walk(prefix, obj):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(f"{prefix}{f.name}.", v)
            else:
                out[f"{prefix}{f.name}"] = v

    walk("", cfg)
    return out


def from_flat(flat: dict) -> Config:
    """The Config of `flatten`'s dict: its preset ("name") with every other field as an
    override. ConfigError naming the first field or value this code does not know."""
    sets = [f"{k}={v}" for k, v in flat.items() if k != "name"]
    return apply_overrides(preset(str(flat.get("name", ""))), sets)
