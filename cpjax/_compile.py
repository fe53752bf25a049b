"""Compiling several independent programs at once, and holding no more of them than the
backend can keep."""

from __future__ import annotations

import concurrent.futures as cf
import os
from typing import Callable, Hashable, Iterator, Mapping, Sequence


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


# XLA's CPU backend loads every kernel of a compiled program into memory mappings of its own
# (code, read-only data, data): an MJX task's evaluation program holds about 4,900 (cpu_tiny,
# counted in /proc/self/maps), and Linux stops a process at vm.max_map_count mappings (65,530
# by default; XLA then aborts with "LLVM ERROR: Unable to allocate section memory"), which 18
# tasks' programs exceed. So on the CPU at most this many per-task programs are held at once;
# a GPU's programs hold no such mappings, and all of them compile side by side.
CPU_LIVE_PROGRAMS = 6


def live_programs(n: int) -> int:
    """How many of n per-task programs to compile and hold at once on this backend."""
    import jax

    return max(1, min(n, CPU_LIVE_PROGRAMS)) if jax.default_backend() == "cpu" else max(1, n)


def groups(items: Sequence, size: int) -> list:
    """items in consecutive groups of at most size."""
    return [items[i:i + size] for i in range(0, len(items), size)]


def release(cache: dict, keys) -> None:
    """Drop these programs from `cache` and every JAX in-memory cache of compiled programs,
    which gives their memory and mappings back (a later use compiles them again, from the
    persistent cache where it is on)."""
    import jax

    for k in keys:
        cache.pop(k, None)
    jax.clear_caches()


def program_groups(cache: dict, lowerers: Mapping[Hashable, Callable[[], object]]) -> Iterator[dict]:
    """Compile the programs of `lowerers` (key -> a function returning the lowered program, in
    run order) a group of `live_programs` at a time, yielding each group as {key: compiled}.

    With one group (any accelerator, or few programs) they stay in `cache` for the rest of the
    process. With several, each group is released once the caller is done with it (the code
    after its `yield`), before the next group compiles.
    """
    keys = list(lowerers)
    size = live_programs(len(keys))
    for group in groups(keys, size):
        compile_missing(cache, {k: lowerers[k] for k in group})
        yield {k: cache[k] for k in group}
        if size < len(keys):
            release(cache, group)
