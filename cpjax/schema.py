"""The data every layer shares, defined once: the scene's frame, what a policy observes before
a keyframe, the keypose action, and a training sample.

Rollouts produce `Observation`s, datasets store their fields under the same names, training
samples carry one (`Sample.obs`) and evaluation feeds them to the policy. Proprioception and
actions are flat float vectors (what the datasets hold); `PROPRIO` and `ACTION` name their
parts, and `proprio_parts` / `action_parts` read them, so no code slices them by number.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.numpy as jnp

# RLBench's world frame (DESIGN.md): x_min, y_min, z_min, x_max, y_max, z_max (m).
SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
# The four cameras, in the order of every [..., 4, H, W, ...] image axis.
CAMERA_NAMES = ("front", "left_shoulder", "right_shoulder", "wrist")


def words(instruction: str) -> list[str]:
    """The words of an instruction as the tokenizer and the vocabulary see them: lower-cased
    words and numbers ("push the red button, then ..." -> push, the, red, ...)."""
    return re.findall(r"[a-z0-9]+", instruction.lower())


class Observation(NamedTuple):
    """What the policy sees before a keyframe (one environment; datasets add leading axes)."""

    rgb: jax.Array  # uint8 [4, H, W, 3], CAMERA_NAMES order
    depth: jax.Array  # float32 [4, H, W], metres along the optical axis, 0 = no hit
    intrinsics: jax.Array  # [4, 3, 3]
    cam2world: jax.Array  # [4, 4, 4], OpenCV convention
    proprio: jax.Array  # [PROPRIO_SIZE], laid out as PROPRIO


# Where each part sits in a proprioception vector (and in a dataset's "proprio" field): the
# gripper command, the two finger widths (m), the keyframe index, then the hand's (tool
# centre point's) world position (m) and orientation (w, x, y, z).
PROPRIO = {"gripper_open": slice(0, 1), "fingers": slice(1, 3), "keyframe": slice(3, 4),
           "hand_pos": slice(4, 7), "hand_quat": slice(7, 11)}
PROPRIO_SIZE = 11
GRIPPER_STATE = slice(0, 4)  # gripper open, fingers and keyframe: what every network reads


class Proprio(NamedTuple):
    """The parts of proprioception [..., PROPRIO_SIZE], each [..., n]."""

    gripper_open: jax.Array  # [..., 1]
    fingers: jax.Array  # [..., 2]
    keyframe: jax.Array  # [..., 1]
    hand_pos: jax.Array  # [..., 3]
    hand_quat: jax.Array  # [..., 4]


def _parts(x: jax.Array, layout: dict, cls, size: int, what: str):
    if x.shape[-1] != size:
        raise ValueError(f"{what} has {x.shape[-1]} values, the layout has {size}")
    return cls(*(x[..., layout[f]] for f in cls._fields))


def _pack(parts) -> jax.Array:
    return jnp.concatenate([jnp.asarray(x, jnp.float32) for x in parts], -1)


def proprio_parts(proprio: jax.Array) -> Proprio:
    """The named parts of proprioception [..., PROPRIO_SIZE]; ValueError on another size
    (demos made before the hand's pose was recorded hold 4 values: regenerate them)."""
    return _parts(proprio, PROPRIO, Proprio, PROPRIO_SIZE, "proprioception")


def pack_proprio(p: Proprio) -> jax.Array:
    """[..., PROPRIO_SIZE] from its parts (the inverse of `proprio_parts`)."""
    return _pack(p)


# A keypose action [..., ACTION_SIZE]: where the tool centre point goes (world metres), its
# orientation (w, x, y, z), then the gripper (1 = open) and whether the executor may ignore
# collisions on the way (1 = straight line).
ACTION = {"translation": slice(0, 3), "quat": slice(3, 7), "gripper_open": slice(7, 8),
          "ignore_collision": slice(8, 9)}
ACTION_SIZE = 9


class Action(NamedTuple):
    """The parts of a keypose action [..., ACTION_SIZE], each [..., n]."""

    translation: jax.Array  # [..., 3]
    quat: jax.Array  # [..., 4]
    gripper_open: jax.Array  # [..., 1]
    ignore_collision: jax.Array  # [..., 1]


def action_parts(action: jax.Array) -> Action:
    """The named parts of keypose actions [..., ACTION_SIZE]; ValueError on another size."""
    return _parts(action, ACTION, Action, ACTION_SIZE, "an action")


def pack_action(a: Action) -> jax.Array:
    """[..., ACTION_SIZE] from its parts (the inverse of `action_parts`)."""
    return _pack(a)


class Sample(NamedTuple):
    """Training samples: N keyframes, each the observation before it, the instruction's
    tokens and the expert's keypose (a batch when N = B)."""

    obs: Observation  # every field with a leading [N]
    action: jax.Array  # float32 [N, ACTION_SIZE]
    tokens: jax.Array  # int32 [N, L]
    token_mask: jax.Array  # bool [N, L]
    task: jax.Array  # int32 [N], index into the config's task list
    # Dual-stream variants: each sample's dynamic clip, int32 [N, T] rows of the frame table
    # (`cpjax.train.data.load_clip_frames`), oldest first, the last the observation's instant.
    clip: jax.Array | None = None
