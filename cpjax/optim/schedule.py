"""Learning-rate schedule: linear warm-up, then cosine decay to a floor."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def warmup_cosine(
    peak_lr: float,
    warmup_steps: int,
    total_steps: int,
    floor: float = 0.0,
    init_lr: float = 0.0,
) -> Callable[[jax.Array], jax.Array]:
    """step -> learning rate (float32 []): init_lr -> peak_lr linearly over `warmup_steps`,
    then peak_lr -> floor along half a cosine until `total_steps`, and `floor` after that.

    lr(0) = init_lr, lr(warmup_steps) = peak_lr, lr(total_steps) = floor. The paper: peak
    5.44e-3, 2000 warm-up steps, 32.5K steps. The step is the number of updates already applied
    (what `lamb` passes), so it works inside jit with a traced step.
    """
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(
            f"need 0 <= warmup_steps <= total_steps, got {warmup_steps}, {total_steps}"
        )

    def schedule(step: jax.Array) -> jax.Array:
        s = jnp.asarray(step, jnp.float32)
        warm = init_lr + (peak_lr - init_lr) * s / max(warmup_steps, 1)
        frac = jnp.clip((s - warmup_steps) / max(total_steps - warmup_steps, 1), 0.0, 1.0)
        cos = floor + 0.5 * (peak_lr - floor) * (1.0 + jnp.cos(jnp.pi * frac))
        return jnp.where(s < warmup_steps, warm, cos).astype(jnp.float32)

    return schedule
