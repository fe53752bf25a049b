"""Expert demonstrations in batches, as host arrays ready for the dataset writer.

Episode i of a task always gets the key fold_in(PRNGKey(seed), i) and a variation drawn from
fold_in(PRNGKey(seed + 1), i), whatever the batch size: the same seed gives the same episodes
and, since the dataset writer is deterministic, the same bytes. A batch holds sim.batch
environments (fewer when fewer episodes are asked for); a short last batch is padded to the
full batch (one compiled program) and trimmed.
"""

from __future__ import annotations

import functools

from typing import Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cpjax._compile import compile_missing, program_groups
from cpjax.sim import perturb, rollout
from cpjax.sim.tasks.base import Task


def episode_keys(seed: int, task: Task, start: int, n: int) -> tuple[jax.Array, jax.Array]:
    """Keys [n, 2] and variations [n] of episodes start..start+n-1."""
    idx = jnp.arange(start, start + n)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(idx)
    var_keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed + 1), i))(idx)
    variations = jax.vmap(lambda k: jax.random.randint(k, (), 0, task.n_variations))(var_keys)
    return keys, variations.astype(jnp.int32)


def demo_to_arrays(task: Task, demo: rollout.Demo, episodes: np.ndarray) -> dict[str, np.ndarray]:
    """Flatten a batched Demo into the dataset's named arrays (leading axis E)."""
    d = jax.tree.map(np.asarray, demo)
    out = {
        "rgb": d.obs.rgb, "depth": d.obs.depth, "intrinsics": d.obs.intrinsics, "cam2world": d.obs.cam2world,
        "proprio": d.obs.proprio, "action": d.action, "n_keyframes": d.n_keyframes.astype(np.int32),
        "success": d.success, "failed": d.failed, "reason": d.reason.astype(np.int32),
        "variation": d.variation.astype(np.int32), "episode": episodes.astype(np.int32),
        "instruction": np.array([task.instruction(int(v)) for v in d.variation]),
    }
    if isinstance(d.wrist, rollout.MotionFrames):
        m = d.wrist
        out.update(motion_rgb=m.rgb, motion_depth=m.depth, motion_intrinsics=m.intrinsics, motion_cam2world=m.cam2world,
                   motion_proprio=m.proprio, ee_pos=m.ee_pos)
    elif d.wrist is not None:
        out.update(wrist_rgb=d.wrist.rgb, wrist_depth=d.wrist.depth, wrist_cam2world=d.wrist.cam2world,
                   ee_pos=d.wrist.ee_pos)
    return out


def batch_size(sim, episodes: int) -> int:
    """Environments a batch: sim.batch, or fewer when fewer episodes are asked for."""
    return max(1, min(sim.batch, episodes))


# Compiled demo programs of this process, by (task, sim config, batch): a second generate run
# with the same settings (the tests, a notebook) reuses them instead of tracing and compiling
# again. Keys are frozen configs, so a changed setting can never hit a stale program.
_PROGRAMS: dict = {}


def _demo_lowerers(tasks: Sequence[Task], sim, b: int, setting=None) -> dict:
    """(task name, sim config, batch[, setting]) -> a function lowering the task's batched
    demo program (setting: a `cpjax.sim.perturb.Setting` the demos run under, or None)."""
    def lower(task):
        keys, variations = episode_keys(0, task, 0, b)
        world = task.world(sim.scene) if setting is None else perturb.world(task, sim.scene)
        return rollout.demo_fn(world, task, sim, setting).lower(keys, variations)

    return {_key(t, sim, b, setting): functools.partial(lower, t) for t in tasks}


def _key(task, sim, b, setting):
    return (task.name, sim, b) if setting is None else (task.name, sim, b, setting)


def demo_programs(tasks: Sequence[Task], sim, episodes: int, setting=None) -> list:
    """Compiled batched demo functions (keys [b, 2], variations [b]) -> Demo, one a task, for
    b = batch_size(sim, episodes), compiled side by side (`sim` is a SimConfig) and kept
    for the rest of the process."""
    b = batch_size(sim, episodes)
    compile_missing(_PROGRAMS, _demo_lowerers(tasks, sim, b, setting))
    return [_PROGRAMS[_key(t, sim, b, setting)] for t in tasks]


def demo_program_groups(tasks: Sequence[Task], sim, episodes: int, setting=None) -> Iterator[list]:
    """`demo_programs` a group of tasks at a time (`_compile.program_groups`), as
    [(task, program), ...] lists: every task at once, except on the CPU, where at most
    `_compile.live_programs` tasks' programs are held (their memory mappings are limited)."""
    tasks = list(tasks)
    b = batch_size(sim, episodes)
    for progs in program_groups(_PROGRAMS, _demo_lowerers(tasks, sim, b, setting)):
        yield [(t, progs[_key(t, sim, b, setting)]) for t in tasks if _key(t, sim, b, setting) in progs]


def demo_shards(task: Task, sim, episodes: int, seed: int = 0, fn=None) -> Iterator[dict[str, np.ndarray]]:
    """Yield the task's demonstrations batch by batch (`sim` is a SimConfig); `fn` is
    its compiled demo function from `demo_programs`, compiled here when not given."""
    fn = demo_programs([task], sim, episodes)[0] if fn is None else fn
    b = batch_size(sim, episodes)
    for start in range(0, episodes, b):
        n = min(b, episodes - start)
        keys, variations = episode_keys(seed, task, start, b)
        demo = fn(keys, variations)
        demo = jax.tree.map(lambda x: x[:n], demo)
        yield demo_to_arrays(task, demo, np.arange(start, start + n))
