"""What the policy reads of an observation, built in one place for training and inference.

    observation (4 cameras' RGB-D, proprioception)
      -> fused world cloud -> [training: SE(3) augmentation of the cloud, the label and the
         hand's pose] -> cropped to the scene bounds -> cube frame -> stage 1's 3 views

`views` is the only builder of the policy's input: the train step calls it with a key (the
augmentation) and the expert's action, evaluation and validation without (`infer`), so the
augmentation is the only difference between the two paths (a test checks that the same
sample gives the same views bit for bit both ways). Everything is written for one sample;
vmap it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax.nets import policy
from cpjax.nets.dynamic import ClipFrames
from cpjax.render import cloud as cl
from cpjax.render.augment import augment, fold_yaw, move_pose
from cpjax.schema import Action, Observation, action_parts, pack_action, pack_proprio, proprio_parts
from cpjax.sim.tasks import get_task
from cpjax.train.gaze_presets import dynamic_spec


class Inputs(NamedTuple):
    """One sample in the policy's terms."""

    views: policy.Views  # the cube-frame cloud and stage 1's views [3, S, S, 10]
    proprio: jax.Array  # [PROPRIO_SIZE]; augmented: the hand's pose moved with the scene
    action: jax.Array | None  # [ACTION_SIZE] the label in the (augmented) scene, or None
    transform: jax.Array  # [4, 4] the augmentation's world-frame rigid transform (identity without one)


def yaw_periods(tasks: tuple[str, ...]) -> jax.Array:
    """[T] radians: the yaw period of each task's expert (2 pi / its `yaw_symmetry`)."""
    return jnp.asarray([2.0 * math.pi / get_task(n).yaw_symmetry for n in tasks], jnp.float32)


def _moved_hand(proprio: jax.Array, transform: jax.Array, period) -> jax.Array:
    """Proprioception with the hand's pose carried by the augmentation's `transform` and,
    given a yaw `period`, folded as the label is: a keypose that keeps the hand's orientation
    keeps it in the augmented scene."""
    parts = proprio_parts(proprio)
    pos, quat = move_pose(transform, parts.hand_pos, parts.hand_quat)
    if period is not None:
        quat = fold_yaw(quat, period)
    return pack_proprio(parts._replace(hand_pos=pos, hand_quat=quat))


def views(obs: Observation, cfg, key: jax.Array | None = None, *, action: jax.Array | None = None,
          task: jax.Array | None = None) -> Inputs:
    """The policy's input of one observation (`cfg` a `cpjax.config.Config`).

    key: None builds the views of the observation as it is (inference, validation); a key
    draws RVT-2's augmentation (a yaw about the action's translation and a shift, cfg.train's
    ranges), which moves the cloud, `action` (required then) and, with net.hand_pose, the
    hand's pose in the proprioception; with train.fold_yaw the augmented yaws fold by the
    symmetry of task `task` (an index into train.task_list). action: [ACTION_SIZE] or None.
    """
    net, t = cfg.net, cfg.train
    cloud = cl.fuse(obs.rgb, obs.depth, obs.intrinsics, obs.cam2world, bounds=None)  # world, every hit
    proprio = obs.proprio
    transform = jnp.eye(4, dtype=jnp.float32)
    if key is not None:
        if action is None:
            raise ValueError("augmented views need the action: the augmentation turns about its translation")
        a = action_parts(action)
        aug = augment(key, cloud.xyz, a.translation, a.quat, cloud.valid, max_shift=t.aug_translation,
                      max_yaw=math.radians(t.aug_yaw))
        cloud = cl.Cloud(aug.points, cloud.rgb, aug.valid)
        period = yaw_periods(t.task_list)[task] if t.fold_yaw else None
        quat = aug.quat if period is None else fold_yaw(aug.quat, period)
        if net.hand_pose:  # the hand moves, and folds, with the scene and the label
            proprio = _moved_hand(proprio, aug.transform, period)
        action = pack_action(Action(aug.translation, quat, a.gripper_open, a.ignore_collision))
        transform = aug.transform
    cloud = cl.to_cube(cl.crop(cloud))
    return Inputs(policy.Views(cloud, policy.stage1_views(cloud, net)), proprio, action, transform)


def infer(params: policy.PolicyParams, obs: Observation, tokens: jax.Array, mask: jax.Array, cfg,
          frames: ClipFrames | None = None, glc_params=None) -> policy.Inference:
    """The policy's keyposes (and stage 1's points) for a batch of observations (every field
    with a leading [B]; tokens and mask [B, L]): `views` without augmentation, then
    `policy.infer`. What evaluation sweeps and validation run. A dual-stream variant also
    reads each observation's clip `frames` ([B, T, ...]) and, for D-F, the frozen GLC."""
    inp = jax.vmap(lambda o: views(o, cfg))(obs)
    return policy.infer(params, inp.views, inp.proprio, tokens, mask, cfg.net, frames, glc_params, dynamic_spec(cfg))


__all__ = ["Inputs", "infer", "views", "yaw_periods"]
