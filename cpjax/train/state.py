"""The train state and what builds it: parameters, LAMB's state and the schedule."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import config as cfgmod
from cpjax import optim
from cpjax.nets import layers, policy


class TrainState(NamedTuple):
    params: policy.PolicyParams
    opt_state: tuple
    step: jax.Array  # int32 []
    key: jax.Array  # uint32 [2]


def schedule(cfg):
    """The learning rate as a function of the step: warm-up, then cosine decay."""
    t = cfg.train
    return optim.warmup_cosine(t.peak_lr, t.warmup, t.steps)


def make_optimizer(cfg, params) -> optim.Optimizer:
    """LAMB (8-bit or 32-bit) with warm-up + cosine decay, optionally after clipping."""
    t = cfg.train
    make = optim.lamb_8bit if t.lamb_8bit else optim.lamb
    lamb = make(schedule(cfg), weight_decay=t.weight_decay, mask=policy.decay_mask(params),
                stacked=layers.stacked_flags(params))
    return optim.chain(optim.clip_by_global_norm(t.clip_norm), lamb) if t.clip_norm > 0 else lamb


def init_state(cfg) -> TrainState:
    """A fresh state of `cfg`: parameters from train.seed, LAMB's zero moments, step 0."""
    key = jax.random.PRNGKey(cfg.train.seed)
    key, k_init = jax.random.split(key)
    params = policy.init_policy(k_init, cfg.net, cfgmod.cgc_stages(cfg))
    opt = make_optimizer(cfg, params)
    return TrainState(params, opt.init(params), jnp.zeros((), jnp.int32), key)


__all__ = ["TrainState", "init_state", "make_optimizer", "schedule"]
