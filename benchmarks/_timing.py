"""Timing shared by the benchmark scripts (impure: wall-clock time)."""

from __future__ import annotations

import time

import jax
import numpy as np


def timed(fn, *args, reps: int = 3) -> tuple[float, float]:
    """(first-call seconds, median seconds of `reps` further calls) of fn(*args), each call
    ended by block_until_ready. The first call compiles a jitted function not yet compiled."""
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return first, float(np.median(times))
