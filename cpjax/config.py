"""Frozen configs and the presets cpu_tiny, gpu_small and paper.

A preset is a `Config`; variants come from `dataclasses.replace` or from command-line
overrides `section.field=value` (`apply_overrides`). Unknown presets, fields and malformed
values raise ConfigError with one line naming the problem.
"""

from __future__ import annotations

import dataclasses

from cpjax.sim.control import ControlConfig
from cpjax.sim.scene import SceneConfig


class ConfigError(ValueError):
    """A preset, field or value that does not exist or does not parse."""


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Demo generation: scene physics and cameras, executor timing, batching."""

    scene: SceneConfig = SceneConfig()
    control: ControlConfig = ControlConfig(record_every=25)
    batch: int = 4  # episodes simulated together (vmapped on accelerators)
    shadows: bool = False
    record_wrist: bool = True


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "cpu_tiny"
    sim: SimConfig = SimConfig()


PRESETS = {
    "cpu_tiny": Config("cpu_tiny", SimConfig(batch=4)),
    "gpu_small": Config("gpu_small", SimConfig(batch=256)),
    "paper": Config("paper", SimConfig(batch=512)),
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
    sim = cfg.sim
    if sim.batch < 1:
        raise ConfigError(f"malformed value for 'sim.batch': {sim.batch} (must be >= 1)")
    rec = sim.control.record_every
    for phase in ("arm_steps", "gripper_steps"):
        if rec and getattr(sim.control, phase) % rec:
            raise ConfigError(f"malformed value for 'sim.control.record_every': {rec} must divide {phase}={getattr(sim.control, phase)}")
    return cfg
