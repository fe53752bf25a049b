"""The simulator's static settings: the keypose executor's timing and IK (`ControlConfig`) and
how episodes are simulated and recorded (`SimConfig`). Frozen, hashable: jitted programs
are cached by them."""

from __future__ import annotations

import dataclasses

from cpjax.sim.scene import SceneConfig


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """Executor timing (in physics substeps) and IK settings. Static."""

    move_steps: int = 60
    approach_steps: int = 30
    settle_steps: int = 10
    gripper_steps: int = 25
    pre_pose_dist: float = 0.08
    ik_iters: int = 40
    ik_damping: float = 0.03
    pos_tol: float = 0.01  # m
    rot_tol: float = 0.1  # rad
    record_every: int = 0  # > 0: call `observe` every that many substeps
    n_via: int = 6  # straight-line moves pass through this many IK via points
    arc_height: float = 0.06  # free moves to a pre-pose bow up by this much mid-way (m)
    via_iters: int = 12  # IK iterations a via point (warm-started from the previous one)

    @property
    def arm_steps(self) -> int:
        return self.move_steps + self.approach_steps + self.settle_steps

    @property
    def total_steps(self) -> int:
        return self.arm_steps + self.gripper_steps


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """How episodes are simulated and recorded: scene physics and cameras, executor timing,
    what is recorded along motions, batching. One config serves demos, evaluation sweeps and
    benchmarks (`rollout.demo`, `rollout.observe`, `rollout.step` read it)."""

    scene: SceneConfig = SceneConfig()
    control: ControlConfig = ControlConfig(record_every=25)
    batch: int = 4  # episodes simulated together (vmapped on accelerators)
    shadows: bool = False
    record_wrist: bool = True  # wrist frames along motions (needs control.record_every > 0)
    # All four cameras' RGB-D, parameters and proprioception along motions instead (needs
    # control.record_every > 0): the egocentric videos and demo augmentation read them. About
    # 4x the wrist frames' rendering and bytes (docs/gaze.md measures it), so off in the
    # policy presets and on in the gaze pretraining's (cpjax.train.pretrain_gaze).
    record_all: bool = False
    # record_all's frames at every record_stride-th pixel row and column of each camera, the
    # intrinsics to match (`raycast.render(..., stride=)`): the evaluation of the dual-stream
    # variants reads motion frames only at its egocentric camera's stride (EgoConfig.stride),
    # and casting just those rays costs 1 / stride^2 of the full frames.
    record_stride: int = 1
    render: bool = True  # the cameras at every keyframe (off: physics-only benchmarks)

    def without_recording(self) -> "SimConfig":
        """The same simulation, recording nothing along motions (evaluation sweeps)."""
        return dataclasses.replace(self, control=dataclasses.replace(self.control, record_every=0), record_wrist=False,
                                   record_all=False, render=True)
