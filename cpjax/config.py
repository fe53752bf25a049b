"""Frozen configs and the presets cpu_tiny, gpu_small and paper.

A preset is a `Config`; variants come from `dataclasses.replace` or from command-line
overrides `section.field=value` (`apply_overrides`), which end in `validate`: every number
in its range (`RANGES`), every choice known, the fields consistent. Unknown presets, fields
and malformed or out-of-range values raise ConfigError with one line naming the problem;
`check_flag` and `check_scene` give the command lines' own numbers the same treatment.
"""

from __future__ import annotations

import dataclasses
import math
import re

from cpjax.errors import BadInput
from cpjax.nets import layers
from cpjax.nets.mvt import NetConfig
from cpjax.schema import words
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
    # L_cgc (variants trained with it, CGC_VARIANTS; the paper's appendix table for lambda,
    # tau, zeta and M). zeta is in view units: the cube frame's at stage 1 (0.1 = 5 cm, the
    # 1 m cube spanning 2 units), zoom times that at stage 2, whose views span a quarter of it
    # (docs/policy.md#cross-view-geometric-consistency-variant-b says why).
    cgc_weight: float = 1.0  # lambda in L = L_action + lambda L_cgc
    cgc_tau: float = 0.01  # SmoothAP's sigmoid temperature
    cgc_zeta: float = 0.1  # keypoints farther apart than this are negatives
    cgc_keypoints: int = 300  # M, keypoints a sample and stage
    cgc_nms_radius: int = 4  # pixels of view 1 between keypoints
    cgc_stage2: bool = False  # also on stage 2's zoomed views
    cgc_noisy: bool = False  # keypoints from perturbed depth and cameras (render.keypoints' noisy mode)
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
class DynamicConfig:
    """The dynamic-view stream of variants C-F (docs/policy.md#the-dynamic-view-stream). Its
    network and camera are a gaze pretraining's (`cpjax.train.gaze_presets.of_policy`): the
    preset `gaze` (empty: the policy preset's own name) with the overrides `gaze_set`, so a
    policy and the GLC it freezes always agree on GLC's sizes and the egocentric camera."""

    gaze: str = ""  # a preset of python -m cpjax.train.pretrain_gaze; "": this config's name
    gaze_set: str = ""  # ';'-separated field=value overrides of it, e.g. "gaze.steps=50;episodes=4"
    top_k: int = 64  # (x, y) columns of the orthographic search re-scored with the dynamic view (heatmap.search)


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "cpu_tiny"
    # The paper's ablation (Table 2): A = RVT-2, static views only; B = A + L_cgc; C = both
    # streams, GLC trained with the policy from scratch; D = both, the pretrained GLC frozen, its
    # features only; E = both, pretrained and frozen, features and heatmap; F = E + L_cgc.
    variant: str = "A"
    sim: SimConfig = SimConfig()
    net: NetConfig = NetConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    dynamic: DynamicConfig = DynamicConfig()


VARIANTS = ("A", "B", "C", "D", "E", "F")
CGC_VARIANTS = ("B", "F")  # trained with L_cgc
DUAL_VARIANTS = ("C", "D", "E", "F")  # with the dynamic-view stream (a fourth view)
PRETRAINED_VARIANTS = ("D", "E", "F")  # its GLC pretrained, then frozen (C trains one from scratch with the policy)
HEATMAP_VARIANTS = ("C", "E", "F")  # the dynamic view's heatmap H_4 in the translation search and the heads


def is_dual(cfg: "Config") -> bool:
    return cfg.variant in DUAL_VARIANTS


def demo_sim(cfg: "Config") -> SimConfig:
    """The simulator config the demos of `cfg` are made with: cfg.sim, with every camera
    recorded along motions (sim.record_all) for a variant with the dynamic-view stream, whose
    training clips are those frames."""
    return dataclasses.replace(cfg.sim, record_all=True) if is_dual(cfg) else cfg.sim


def cgc_stages(cfg: "Config") -> tuple[bool, bool]:
    """Which stages (1, 2) train with L_cgc, and so have its feature conv, under cfg."""
    on = cfg.variant in CGC_VARIANTS
    return on, on and cfg.train.cgc_stage2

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


# What a number may be. Ints are at most int32's largest: JAX (x64 off) counts steps, scan
# lengths and episode indices in int32, so a larger count overflows. Floats are finite and
# within float32's range, which the device computes in (1e39 would be inf there).
INT_MAX = 2**31 - 1
FLOAT32_MAX = 3.4028234663852886e38  # np.finfo(np.float32).max
# Seeds: jax.random.PRNGKey accepts any int64 (an OverflowError beyond), but with x64 off it
# keeps only the low 32 bits, so seeds s and s + 2**32 (or -1 and 2**32 - 1) would be the same
# key. Seeds lie in 0..2**31 - 1, leaving 2**31 of head room below 2**32 for the seeds derived
# from them: demos of task i use seed + 1000 i (+ 1 for variations), evaluation eval.seed +
# 1000 s + t (+ 1), a scene's variation seed + 7919; with at most MAX_SEEDS seeds that adds
# at most about 10**6.
SEED_MAX = 2**31 - 1
# Episodes a task (demos, held-out demos, evaluation episodes, a CLI's --episodes): at the
# best measured demo rate (77 demos/s on an H100, docs/benchmarks.md) a million is 3.6 hours
# a task and about 9 TB of shards; more is a typo, refused before it starts.
MAX_EPISODES = 1_000_000
MAX_SEEDS = 1000  # evaluation seeds (RLBench's protocol: 3)


@dataclasses.dataclass(frozen=True)
class Range:
    """Where a number may lie: lo <= x <= hi (lo < x with `above`). hi None: the type's own
    limit (INT_MAX, FLOAT32_MAX). NaN never, and inf only where hi is inf. `why` follows the
    refusal of the bound it explains: hi where one is given, else lo."""

    lo: float = 0
    hi: float | None = None
    above: bool = False
    why: str = ""

    def refusal(self, x) -> tuple[str, str] | None:
        """(what x must be, why) when x is out of this range, e.g. ("must be >= 1", ""); None
        when it is in it."""
        hi = self.hi if self.hi is not None else FLOAT32_MAX if isinstance(x, float) else INT_MAX
        if isinstance(x, float) and not math.isfinite(x) and not x == hi == math.inf:  # NaN fails every test below
            return "must be finite", ""
        if x < self.lo or (self.above and x == self.lo):
            return f"must be {'>' if self.above else '>='} {self.lo}", "" if self.hi is not None else self.why
        if x > hi:
            return f"must be <= {hi}", self.why if self.hi is not None else f"{type(x).__name__}32's largest"
        return None


COUNT = Range(1)  # divided by, allocated or looped over: at least one
EPISODES = Range(1, MAX_EPISODES, why="a task; a million demos take hours and terabytes")
EPISODES_OR_NONE = Range(0, MAX_EPISODES, why=EPISODES.why)  # held-out demos, videos a task
SEEDS = Range(1, MAX_SEEDS, why="evaluation seeds; eval.seed + 1000 s + t stays within 32 bits")
SEED = Range(0, SEED_MAX, why="PRNGKey keeps 32 bits; the rest is head room for seeds derived from it")
POSITIVE = Range(0.0, above=True)

# Every numeric field's range (a test checks that each one is listed). The lower bounds come
# from how the code uses the field: 1 where it divides by it, allocates or scans over it, or
# where 0 would do nothing (an IK of no iterations reaches nothing); 0 where 0 means "off".
RANGES = {
    "sim.scene.timestep": POSITIVE,
    "sim.scene.image_size": COUNT,
    "sim.scene.solver_iterations": Range(1, why="with none the contact solver never runs"),
    "sim.scene.ls_iterations": Range(1, why="with none the solver's line search never runs"),
    "sim.control.move_steps": COUNT,  # the path divides by it
    "sim.control.approach_steps": COUNT,  # the path divides by it
    "sim.control.settle_steps": Range(0),
    "sim.control.gripper_steps": Range(1, why="with none the gripper phase, where grasps change, never runs"),
    "sim.control.pre_pose_dist": Range(0.0),
    "sim.control.ik_iters": Range(1, why="with none IK returns its seed and reaches nothing"),
    "sim.control.ik_damping": Range(0.0, above=True, why="undamped, the solve fails at a singular Jacobian"),
    "sim.control.pos_tol": Range(0.0, above=True, why="an error is never below 0: nothing would be reachable"),
    "sim.control.rot_tol": Range(0.0, above=True, why="an error is never below 0: nothing would be reachable"),
    "sim.control.record_every": Range(0),  # 0: no recording
    "sim.control.n_via": COUNT,  # via points at i / n_via
    "sim.control.arc_height": Range(0.0),
    "sim.control.via_iters": Range(1, why="with none the via points stay at the start"),
    "sim.batch": COUNT,
    "sim.record_stride": COUNT,  # casts every stride-th pixel
    "net.image_size": COUNT,
    "net.patch": COUNT,
    "net.width": COUNT,
    "net.heads": COUNT,
    "net.depth_view": COUNT,
    "net.depth_joint": COUNT,
    "net.mlp_ratio": COUNT,
    "net.im_channels": COUNT,
    "net.text_vocab": COUNT,  # and fits the vocabulary: checked when tokenizing (its own per checkpoint)
    "net.text_len": COUNT,
    "net.text_depth": COUNT,
    "net.head_hidden": COUNT,
    "net.rot_bins": COUNT,
    "net.zoom": POSITIVE,
    "train.episodes": EPISODES,
    "train.val_episodes": EPISODES_OR_NONE,  # 0: no validation
    "train.demo_seed": SEED,
    "train.batch": COUNT,
    "train.steps": COUNT,
    "train.lr": Range(0.0),  # 0: the paper's rule
    "train.warmup": Range(0),  # and <= train.steps, below
    "train.weight_decay": Range(0.0),
    "train.clip_norm": Range(0.0, math.inf),  # 0 or inf: no clipping (meta.json stores inf as "inf")
    "train.seed": SEED,
    "train.aug_translation": Range(0.0),
    "train.aug_yaw": Range(0.0, 180.0, why="degrees either way; 180 already covers every yaw"),
    "train.stage2_noise": Range(0.0),
    "train.cgc_weight": Range(0.0),  # 0: the term is computed and logged but does not train
    "train.cgc_tau": POSITIVE,  # divided by
    "train.cgc_zeta": Range(0.0),
    "train.cgc_keypoints": COUNT,
    "train.cgc_nms_radius": COUNT,
    "train.log_every": COUNT,  # step % log_every
    "train.ckpt_every": COUNT,  # step % ckpt_every
    "eval.episodes": EPISODES,
    "eval.seeds": SEEDS,
    "eval.max_steps": COUNT,
    "eval.seed": SEED,
    "dynamic.top_k": COUNT,
}
TEXT_FIELDS = ("train.tasks", "dynamic.gaze", "dynamic.gaze_set")  # free text here; pipeline.config_of_args checks them

_INT = re.compile(r"[+-]?[0-9]+")
_FLOAT = re.compile(r"[+-]?(([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|inf|infinity|nan)", re.IGNORECASE)


def integer(text: str) -> int:
    """An int written in ASCII decimal digits, as str() writes it (ValueError otherwise).
    Stricter than int(): no "1_000" (a typo for 1.000 as often as a thousand), no non-ASCII
    digits ("١٢"), so that a value has one spelling, the one checkpoints store."""
    if not _INT.fullmatch(text):
        raise ValueError("expected an integer")
    try:
        return int(text)
    except ValueError:  # past Python's 4300 digits
        raise ValueError("too many digits") from None


def number(text: str) -> float:
    """A float in the same strict ASCII notation ("1e-4", ".5", "inf"); ValueError otherwise,
    also for a literal beyond float range ("1e999", which float() reads as inf)."""
    if not _FLOAT.fullmatch(text):
        raise ValueError("expected a number")
    value = float(text)
    if math.isinf(value) and "inf" not in text.lower():
        raise ValueError("beyond float range")
    return value


def _parse(text: str, like):
    if isinstance(like, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError("expected true or false")
    if isinstance(like, int):
        return integer(text)
    if isinstance(like, float):
        return number(text)
    if isinstance(like, str):
        return text
    raise ValueError(f"cannot set a field of type {type(like).__name__}")


def _shown(value) -> str:
    """repr(value), cut to 60 characters: a message stays one readable line."""
    s = repr(value)
    return s if len(s) <= 60 else s[:57] + "..."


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
        raise ConfigError(f"malformed value for {full!r}: {_shown(text)} ({e})") from None
    return dataclasses.replace(obj, **{path[0]: value})


def _bad(path: str, value, why: str) -> ConfigError:
    return ConfigError(f"malformed value for {path!r}: {_shown(value)} ({why})")


def validate(cfg: Config) -> Config:
    """`cfg` if every field is in its range (RANGES) or among its choices and the fields agree
    with each other; ConfigError naming the first that is not, its value and why."""
    if cfg.name not in PRESETS:  # checkpoints rebuild a config from its preset
        raise _bad("name", cfg.name, f"a preset's name: {', '.join(PRESETS)}")
    if cfg.variant not in VARIANTS:
        raise ConfigError(f"unknown variant {cfg.variant!r}; implemented variants: {', '.join(VARIANTS)}")
    for name, allowed in (("attention", layers.ATTENTION_IMPLS), ("remat_policy", tuple(layers.REMAT_POLICIES))):
        if getattr(cfg.net, name) not in allowed:
            raise ConfigError(f"malformed value for 'net.{name}': {getattr(cfg.net, name)!r} (one of {', '.join(allowed)})")
    check_ranges(cfg, RANGES)
    for name in ("cgc_stage2", "cgc_noisy"):  # switches of a term variant A does not have: say so, not ignore them
        if getattr(cfg.train, name) and cfg.variant not in CGC_VARIANTS:
            raise ConfigError(f"'train.{name}' is on but variant {cfg.variant} trains no L_cgc "
                              f"(variants with it: {', '.join(CGC_VARIANTS)})")
    if cfg.net.image_size % cfg.net.patch:
        raise ConfigError(f"malformed value for 'net.image_size': {cfg.net.image_size} is not a multiple of net.patch={cfg.net.patch}")
    if cfg.net.width % cfg.net.heads:
        raise ConfigError(f"malformed value for 'net.width': {cfg.net.width} is not a multiple of net.heads={cfg.net.heads}")
    if is_dual(cfg) and cfg.sim.control.record_every <= 0:
        raise ConfigError(f"variant {cfg.variant} reads the dynamic view along motions: it needs "
                          f"sim.control.record_every > 0, got {cfg.sim.control.record_every}")
    if cfg.train.warmup > cfg.train.steps:
        raise ConfigError(f"malformed value for 'train.warmup': {cfg.train.warmup} exceeds train.steps={cfg.train.steps}")
    check_sim(cfg.sim)
    return cfg


def check_ranges(cfg, ranges: dict) -> None:
    """ConfigError naming the first number of a config dataclass (flattened paths, `flatten`)
    outside its range in `ranges` (a path not listed: any finite number of its type)."""
    for path, value in flatten(cfg).items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out = ranges.get(path, Range()).refusal(value)
            if out:
                raise _bad(path, value, f"{out[0]}: {out[1]}" if out[1] else out[0])


def check_sim(sim: SimConfig) -> None:
    """What a SimConfig's ranges cannot say: frames are recorded in whole chunks of a phase,
    and at a stride that divides the cameras' pixels."""
    ctl = sim.control
    for phase in ("arm_steps", "gripper_steps"):
        if ctl.record_every and getattr(ctl, phase) % ctl.record_every:
            raise ConfigError(f"malformed value for 'sim.control.record_every': {ctl.record_every} must divide "
                              f"{phase}={getattr(ctl, phase)}")
    if sim.scene.image_size % sim.record_stride:
        raise ConfigError(f"malformed value for 'sim.record_stride': {sim.record_stride} must divide "
                          f"sim.scene.image_size={sim.scene.image_size}")


def assign(cfg, overrides: list[str]):
    """`section.field=value` strings applied to any frozen config dataclass, unvalidated but
    for the checks of its dataclasses' own __post_init__ (a ValueError there becomes a
    ConfigError naming the field). Those see one field change at a time, so an override they
    refuse is tried again after the others (steps=20 before warmup=2 is fine)."""
    parsed = []
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"malformed override {_shown(item)}: expected section.field=value")
        key, text = item.split("=", 1)
        parsed.append((key.strip(), text.strip()))
    pending, first_error = parsed, None
    while pending:
        refused = []
        for key, text in pending:
            try:
                cfg = _set(cfg, key.split("."), text, key)
            except ConfigError:
                raise
            except ValueError as e:
                refused.append((key, text))
                first_error = first_error or ConfigError(f"malformed value for {key!r}: {e}")
        if len(refused) == len(pending):
            raise first_error
        pending, first_error = refused, None
    return cfg


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply `section.field=value` strings, e.g. `sim.batch=8`, `sim.control.move_steps=80`,
    then `validate` the result."""
    return validate(assign(cfg, overrides))


def check_flag(flag: str, value, allowed: Range):
    """A command-line number (`--episodes`, `--seed`) checked before any work: the value, or
    ConfigError "--episodes must be >= 1, got 0"."""
    out = allowed.refusal(value)
    if out:
        raise ConfigError(f"{flag} {out[0]}, got {_shown(value)}" + (f" ({out[1]})" if out[1] else ""))
    return value


def check_scene(task, seed: int, variation: int | None) -> None:
    """--seed and --variation of a one-scene command (sim render and video, render show),
    checked before any work; ConfigError naming what is wrong."""
    check_flag("--seed", seed, SEED)
    if variation is not None:
        try:
            task.check_variation(variation)
        except ValueError as e:
            raise ConfigError(str(e)) from None


def check_instructions(cfg: Config, tasks) -> None:
    """ConfigError unless every instruction of `tasks` (Task objects) fits net.text_len words:
    the tokenizer refuses to truncate one, which it would otherwise say only after the demos
    are made (training) or the checkpoint is read (evaluation)."""
    longest = max(len(words(t.instruction(v))) for t in tasks for v in range(t.n_variations))
    if longest > cfg.net.text_len:
        raise _bad("net.text_len", cfg.net.text_len, f"the tasks' instructions have up to {longest} words")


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
