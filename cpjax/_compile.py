"""Compiling several independent programs at once."""

from __future__ import annotations

import concurrent.futures as cf
import os
from typing import Callable, Hashable, Mapping, Sequence


def compile_all(lowered: Sequence, workers: int | None = None) -> list:
    """Compile lowered programs (`jax.jit(f).lower(...)`) side by side in threads; order kept.

    XLA compiles with the GIL released, so the per-task programs of a sweep (one MJX world each,
    tens of seconds to compile on a GPU host) compile concurrently: on a many-core host N tasks
    cost about the slowest one's time instead of the sum. The persistent compilation cache
    applies as for any jit. workers: threads (default: one a program, at most the CPU count).
    """
    if len(lowered) <= 1 or workers == 1:
        return [low.compile() for low in lowered]
    n = min(len(lowered), workers or os.cpu_count() or 1)
    with cf.ThreadPoolExecutor(n) as ex:
        return list(ex.map(lambda low: low.compile(), lowered))


def compile_missing(cache: dict, lowerers: Mapping[Hashable, Callable[[], object]]) -> None:
    """Compile, side by side, the programs whose keys `cache` lacks, and add them to it.

    lowerers: key -> a function returning the lowered program (called only for missing keys).
    A process-wide cache keyed by everything a program depends on (frozen configs, shapes)
    lets a second run with the same settings skip tracing and compiling altogether.
    """
    todo = {k: lower for k, lower in lowerers.items() if k not in cache}
    cache.update(zip(todo, compile_all([lower() for lower in todo.values()])))
