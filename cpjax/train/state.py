"""The train state and what builds it: parameters, LAMB's state and the schedule."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import config as cfgmod
from cpjax import optim
from cpjax.nets import glc as glclib
from cpjax.nets import policy
from cpjax.train.gaze_presets import dynamic_spec


class TrainState(NamedTuple):
    params: policy.PolicyParams
    opt_state: tuple
    step: jax.Array  # int32 []
    key: jax.Array  # uint32 [2]
    # Variants D-F: the pretrained GLC, frozen. Beside the parameters, not among them: the
    # optimizer holds no state for it and the step returns it as it came; it is checkpointed
    # with the run, so a checkpoint evaluates on its own. None for the other variants.
    frozen: glclib.GLCParams | None = None


def schedule(cfg):
    """The learning rate as a function of the step: warm-up, then cosine decay."""
    t = cfg.train
    return optim.warmup_cosine(t.peak_lr, t.warmup, t.steps)


def make_optimizer(cfg, params) -> optim.Optimizer:
    """LAMB (8-bit or 32-bit) with warm-up + cosine decay, optionally after clipping."""
    t = cfg.train
    make = optim.lamb_8bit if t.lamb_8bit else optim.lamb
    lamb = make(schedule(cfg), weight_decay=t.weight_decay, mask=policy.decay_mask(params),
                stacked=policy.stacked_flags(params))
    return optim.chain(optim.clip_by_global_norm(t.clip_norm), lamb) if t.clip_norm > 0 else lamb


def init_state(cfg, frozen: glclib.GLCParams | None = None) -> TrainState:
    """A fresh state of `cfg`: parameters from train.seed, LAMB's zero moments, step 0. For
    variants D-F, `frozen` is the pretrained GLC (None: a freshly initialised one of the same
    shapes, a placeholder to restore a checkpoint into)."""
    key = jax.random.PRNGKey(cfg.train.seed)
    key, k_init = jax.random.split(key)
    spec = dynamic_spec(cfg)
    params = policy.init_policy(k_init, cfg.net, cfgmod.cgc_stages(cfg), spec)
    opt = make_optimizer(cfg, params)
    if spec is None or spec.trainable:
        frozen = None
    elif frozen is None:
        frozen = glclib.init_glc(jax.random.PRNGKey(0), spec.glc)
    return TrainState(params, opt.init(params), jnp.zeros((), jnp.int32), key, frozen)


__all__ = ["TrainState", "init_state", "make_optimizer", "schedule"]
