"""Evaluation sweeps: the policy in the loop of batched MJX rollouts.

For each task, every episode of every seed runs in one jitted batch (vmap over environments
on accelerators, `lax.map` on the CPU): observe the 4 cameras -> policy -> keypose ->
executor -> success check, for at most `max_steps` keyframe steps. An episode ends when the
task succeeds or an action fails (unreachable pose); the loop ends when every episode has.
Episode i of seed s of task t gets key fold_in(PRNGKey(eval.seed + 1000 s + t), i).

Variants with the dynamic-view stream record every camera along each executed motion and keep
the last T instants in a ring buffer in the rollout state (`cpjax.train.ring`), from which the
policy renders both stages' dynamic views at every keyframe; the sweep stays one program a task.

    python -m cpjax.train.evaluate --ckpt DIR [--tasks T1,T2] [--episodes 25] [--seeds 3] [--video N]
                                   [--perturb FACTOR[,FACTOR]] [--strength 1.0] [--displace target|base]

--perturb draws every episode (the same episodes, keys and variations) under COLOSSEUM's
perturbation factors (`cpjax.sim.perturb`); its results go to RUN/perturb/SETTING by default.
--displace moves an object mid-motion in every episode (`cpjax.sim.displace`, on the tasks that
declare it), into RUN/displace/SETTING.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec as P

from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax.errors import BadInput
from cpjax._compile import compile_missing, live_programs, program_groups
from cpjax.nets import policy, text
from cpjax.schema import CAMERA_NAMES
from cpjax.sim import displace as displacelib, media, perturb, rollout
from cpjax.sim.generate import episode_keys
from cpjax.sim.tasks import get_task, get_tasks, vocabulary
from cpjax.train import checkpoint
from cpjax.train import inputs as inputlib
from cpjax.train import ring as ringlib
from cpjax.train.gaze_presets import dynamic_spec
from cpjax.train.loop import CKPT_NAME
from cpjax.train.state import init_state
from cpjax.train.distributed import global_array, local_value, make_mesh


class EvalOut(NamedTuple):
    success: jax.Array  # bool [E]
    steps: jax.Array  # int32 [E] keyframe steps taken
    failed: jax.Array  # bool [E] an action failed
    frames: jax.Array | None  # uint8 [max_steps + 1, E, H, W, 3] front camera, or None


@functools.lru_cache(maxsize=None)
def eval_fn(world, task, cfg, video: bool = False, full_length: bool = False, mesh=None):
    """Jitted (params, glc, keys [E, 2], variations [E], tokens [E, L], mask [E, L][,
    strengths [E, F][, displace [E]]]) -> EvalOut; glc: the frozen GLC of variants D-F (None
    otherwise); strengths: each episode's COLOSSEUM factors (`cpjax.sim.perturb`, one column a
    factor of FACTOR_NAMES), None (the default) for none: a program of its own, with no factor
    traced; displace: each episode's mid-motion displacement (`cpjax.sim.displace` setting
    codes), None for none, likewise.

    full_length: simulate all max_steps even when every episode has ended (ended episodes
    still only hold their state): the sweep's worst-case time, for benchmarks.
    mesh: a 1-D device mesh ("data"); the E environments are split over its devices (E a
    multiple of its size), each device stepping its own slice; parameters are replicated."""
    spec = dynamic_spec(cfg)
    rc = cfg.sim.without_recording()
    pre = 1  # the motion frames' stride, as the simulator casts them
    if spec is not None:  # every camera along each motion, into the clip ring, cast at the ego camera's stride
        pre = spec.ego.stride if cfg.sim.scene.image_size % spec.ego.stride == 0 else 1
        rc = dataclasses.replace(cfg.sim, record_all=True, render=True, record_stride=pre)
    every = cfg.sim.control.record_every
    max_steps = cfg.eval.max_steps
    front = CAMERA_NAMES.index("front")
    on = rollout.batched

    def run(params, glc, keys, variations, tokens, mask, strengths, displace):
        e = keys.shape[0]
        st = on(lambda k, v, s, dp: rollout.reset(world, task, k, v, s, dp))(keys, variations, strengths, displace)
        s = world.cfg.image_size
        frames = jnp.zeros((max_steps + 1, e, s, s, 3), jnp.uint8) if video else jnp.zeros((), jnp.uint8)
        ring = None
        if spec is not None:
            ob0 = on(lambda x: rollout.observe(world, x, rc))(st)
            ring = jax.vmap(lambda o, k: ringlib.ring_start(o.rgb, o.depth, o.intrinsics, o.cam2world, k, spec.glc.frames,
                                                           spec.ego, every))(ob0, keys)

        def cond(c):
            i, _, done, *_ = c
            return (i < max_steps) & (full_length | ~jnp.all(done))

        def body(c):
            i, st, done, succ, n, frames, ring = c
            ob = on(lambda x: rollout.observe(world, x, rc))(st)
            if video:
                frames = frames.at[i].set(ob.rgb[:, front])
            action = inputlib.infer(params, ob, tokens, mask, cfg, ring, glc).action
            new, info = on(lambda x, a: rollout.step(world, task, x, a, rc))(st, action)
            ok = on(lambda x: task.success(world, x.d, x.ep))(new)
            keep = lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
            st = jax.tree.map(keep, new, st)
            if ring is not None:
                f = info.frames
                pushed = jax.vmap(lambda r, rgb, dep, k_, c2w, key: ringlib.ring_push(r, rgb, dep, k_, c2w, key, spec.ego, every,
                                                                                      spec.ego.stride // pre))(
                    ring, f.rgb, f.depth, f.intrinsics, f.cam2world, keys)
                ring = jax.tree.map(keep, pushed, ring)
            n = n + (~done).astype(jnp.int32)
            succ = succ | (ok & ~done)
            done = done | ok | new.failed
            return i + 1, st, done, succ, n, frames, ring

        zeros = jnp.zeros(e, bool)
        c = (jnp.int32(0), st, zeros, zeros, jnp.zeros(e, jnp.int32), frames, ring)
        i, st, done, succ, n, frames, ring = jax.lax.while_loop(cond, body, c)
        if video:
            last = on(lambda x: rollout.observe(world, x, rc))(st)
            frames = frames.at[i].set(last.rgb[:, front])
        return succ, n, st.failed, frames

    if mesh is not None and mesh.size > 1:
        env = P("data")
        run = jax.shard_map(run, mesh=mesh, in_specs=(P(), P(), env, env, env, env, env, env),
                            out_specs=(env, env, env, P(None, "data") if video else P()), check_vma=False)

    def program(params, glc, keys, variations, tokens, mask, strengths=None, displace=None):
        succ, n, failed, frames = run(params, glc, keys, variations, tokens, mask, strengths, displace)
        return EvalOut(succ, n, failed, frames if video else None)

    return jax.jit(program)


# Compiled sweeps of this process, by (jitted program, argument shapes and shardings): a second
# sweep of the same tasks and size (the evaluate command after training, in one process)
# compiles nothing.
_PROGRAMS: dict = {}


def _signature(args) -> tuple:
    return tuple((x.shape, str(x.dtype), x.sharding) for x in jax.tree.leaves(args))


def _run_sweep(fn, args, variations, episodes: int, seeds: int, video: int):
    """One task's compiled sweep run and summarised: (its results entry, the first `video`
    episodes' frames or None). Episodes past episodes x seeds are the mesh's padding."""
    e = episodes * seeds
    t0 = time.time()
    out = fn(*args)
    out = jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), out)
    dt = time.time() - t0
    out = EvalOut(out.success[:e], out.steps[:e], out.failed[:e], None if out.frames is None else out.frames[:, :e])
    succ = np.asarray(out.success).reshape(seeds, episodes)
    per_seed = succ.mean(axis=1)
    var = np.asarray(variations)
    per_var = {int(v): {"episodes": int((var == v).sum()), "success": float(succ.reshape(-1)[var == v].mean())}
               for v in np.unique(var)}
    result = {
        "success_mean": float(per_seed.mean()), "success_std": float(per_seed.std()),
        "per_seed": [float(x) for x in per_seed], "episodes": episodes, "seeds": seeds,
        # [seeds][episodes]: 1 where the episode succeeded, and the keyframe steps it took
        "per_episode": {"success": succ.astype(int).tolist(),
                        "steps": np.asarray(out.steps).reshape(seeds, episodes).tolist()},
        "mean_steps": float(np.mean(out.steps)), "failed_actions": int(np.sum(out.failed)),
        "per_variation": per_var, "seconds": round(dt, 2),
    }
    frames = None
    if video > 0:
        f = np.asarray(out.frames)  # [T + 1, E, H, W, 3]
        frames = [f[: out.steps[j] + 1, j] for j in range(min(video, f.shape[1]))]
    return result, frames


def _place(x, sharding):
    """A parameter leaf on `sharding`: a host or device value as a global array, a
    `jax.ShapeDtypeStruct` (abstract parameters, for `precompile`) as one with that sharding."""
    if isinstance(x, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
    return global_array(local_value(x), sharding)


def _sweeps(params, cfg, tasks, episodes, seeds, video, full_length, mesh, vocab, glc_params=None, setting=None,
            displacement=None):
    """Each task's sweep: [(program key, arguments, variations)] in task order, and
    {program key: its lowerer} (the key: the jitted program and its argument signature)."""
    try:  # parameters of another variant: one line, before anything compiles
        policy.check_dynamic(params, dynamic_spec(cfg), glc_params)
    except ValueError as e:
        raise BadInput(f"cannot evaluate these parameters as variant {cfg.variant}: {e}") from None
    if setting is not None:  # a factor that does not apply to a task: one line, before anything compiles
        for name in tasks:
            perturb.factors_of(get_task(name), setting)
    if displacement is not None:  # likewise a displacement the task does not declare
        for name in tasks:
            displacelib.check(get_task(name), displacement)
    mesh = make_mesh() if mesh is None else mesh
    rep, env = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    # Without L_cgc's convs, which inference never reads: every variant's sweeps are the same programs.
    params = jax.tree.map(lambda x: _place(x, rep), policy.for_inference(params))
    glc_params = None if glc_params is None else jax.tree.map(lambda x: _place(x, rep), glc_params)
    e = episodes * seeds
    e_pad = -(-e // mesh.size) * mesh.size  # whole slices per device; the padding repeats episode 0
    inputs, lowerers = [], {}
    for ti, name in enumerate(tasks):
        task = get_task(name)
        # a setting's episodes in the world with the distractor slots (parked where no factor places them)
        world = task.world(cfg.sim.scene) if setting is None else perturb.world(task, cfg.sim.scene)
        ks, vs = zip(*[episode_keys(cfg.eval.seed + 1000 * s + ti, task, 0, episodes) for s in range(seeds)])
        keys, variations = np.concatenate(ks), np.concatenate(vs)
        instr = [task.instruction(int(v)) for v in variations]
        tok, mask = text.tokenize(instr, cfg.net.text_len, cfg.net.text_vocab, vocab or vocabulary())
        pad = lambda a: np.concatenate([a, np.repeat(a[:1], e_pad - e, axis=0)])  # noqa: E731
        args = (params, glc_params, *(global_array(pad(a), env) for a in (keys, variations, tok, mask)))
        if setting is not None:  # every episode under the setting: one column a factor
            args = (*args, global_array(pad(np.tile(setting.strengths(task), (e, 1))), env))
        if displacement is not None:  # every episode displaced (the strengths' slot None without a setting)
            codes = global_array(pad(np.full(e, displacelib.code(displacement), np.int32)), env)
            args = (*args, None, codes) if setting is None else (*args, codes)
        key = (eval_fn(world, task, cfg, video > 0, full_length, mesh), _signature(args))
        inputs.append((key, args, variations))
        lowerers[key] = functools.partial(key[0].lower, *args)
    return inputs, lowerers


def precompile(params, cfg, tasks: tuple[str, ...], episodes: int, seeds: int, video: int = 0,
               full_length: bool = False, mesh=None, vocab: tuple[str, ...] = (), glc_params=None, setting=None,
               displacement: str | None = None) -> int:
    """Compile the programs of `evaluate` with the same arguments ahead of it, so that it then
    compiles nothing: the pipeline runs this in a thread while training runs, and the tasks'
    programs (MJX worlds with the policy in the loop, a minute or more each to compile on a GPU
    host) compile on the host's cores while the device trains. params: the parameters or
    their shapes (`jax.ShapeDtypeStruct` leaves, e.g. from `jax.eval_shape`).

    Returns how many programs it compiled: none when they would not all be held at once
    (`_compile.live_programs`: more than six tasks on the CPU), as `evaluate` then compiles
    and releases them a group at a time.
    """
    _, lowerers = _sweeps(params, cfg, tasks, episodes, seeds, video, full_length, mesh, vocab, glc_params, setting,
                          displacement)
    if live_programs(len(lowerers)) < len(lowerers):
        return 0
    todo = [k for k in lowerers if k not in _PROGRAMS]
    compile_missing(_PROGRAMS, lowerers)
    return len(todo)


def evaluate(params, cfg, tasks: tuple[str, ...], episodes: int, seeds: int, video: int = 0, progress=None,
             full_length: bool = False, mesh=None, vocab: tuple[str, ...] = (), glc_params=None, setting=None,
             displacement: str | None = None):
    """Success per task (per seed, mean and std over seeds, per variation) as a dict, and the
    first `video` episodes' front-camera frames per task ({task: uint8 [T, H, W, 3] list}).
    vocab: the policy's instruction vocabulary (a checkpoint's own; empty: this code's,
    `sim.tasks.vocabulary()`). glc_params: the frozen GLC of variants D-F (a checkpoint's
    TrainState.frozen); parameters of another variant than cfg's are refused in one line.
    setting: an evaluation setting of `cpjax.sim.perturb` (the same episodes, each drawn
    under it); a factor that does not apply to one of the tasks is refused in one line.
    displacement: a setting of `cpjax.sim.displace` ("target", "base"), every episode displaced
    mid-motion; refused in one line for a task that does not declare it.

    Impure only through `progress(task, seconds)`. All seeds' episodes of a task run in one
    batch of E = episodes x seeds, split over the devices of `mesh` (default: every device of
    every process, see cpjax.train.distributed).
    """
    results, videos = {}, {}
    inputs, lowerers = _sweeps(params, cfg, tasks, episodes, seeds, video, full_length, mesh, vocab, glc_params, setting,
                               displacement)
    # Every task's sweep compiles side by side, once a process (or ahead, in `precompile`); on
    # the CPU at most `_compile.live_programs` tasks' programs are held at once (their memory
    # mappings are limited), so there several groups compile one after the other, each
    # released after its run.
    done = {}
    for progs in program_groups(_PROGRAMS, lowerers):
        todo = [(name, key, args, variations) for name, (key, args, variations) in zip(tasks, inputs) if key in progs]

        def run(item):
            name, key, args, variations = item
            out = _run_sweep(progs[key], args, variations, episodes, seeds, video)
            if progress is not None:
                progress(name, out[0]["seconds"])
            return name, out

        with cf.ThreadPoolExecutor(concurrent_sweeps(len(todo)), thread_name_prefix="sweep") as ex:
            done.update(ex.map(run, todo))
    for name in tasks:  # task order, whichever finished first
        results[name], frames = done[name]
        if video > 0:
            videos[name] = frames
    return results, videos


def concurrent_sweeps(n: int) -> int:
    """How many of n compiled task sweeps run at once: on the CPU one a core (XLA's CPU
    backend runs most of a sweep's kernels on one thread: a lone F sweep kept 1.31 of 2 cores
    busy, two side by side 1.80, docs/benchmarks.md), elsewhere one (a device runs one
    program at a time)."""
    if jax.default_backend() != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(n, cores))


def markdown_table(results: dict) -> str:
    """Success per task, mean +- std over seeds, in percent, and the average."""
    lines = ["| task | success (%) | seeds x episodes |", "|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {100 * r['success_mean']:.1f} +- {100 * r['success_std']:.1f} | "
                     f"{r['seeds']} x {r['episodes']} |")
    if results:
        avg = np.mean([r["success_mean"] for r in results.values()])
        lines.append(f"| **average** | **{100 * avg:.1f}** | |")
    return "\n".join(lines)


def write_results(out: Path, results: dict, videos: dict, fps: int = 2) -> str:
    """results.json, results.md (the Markdown table) and videos/TASK_I.mp4 in `out`, each
    written atomically; returns the table."""
    table = markdown_table(results)
    io.write_text(out / "results.json", io.dumps(results, indent=1, sort_keys=True))
    io.write_text(out / "results.md", table + "\n")
    for task, clips in videos.items():
        for j, frames in enumerate(clips):
            with io.atomic_file(out / "videos" / f"{task}_{j}.mp4") as tmp:
                media.write_mp4(tmp, frames, fps=fps)
    return table


def progress_line(task: str, seconds: float) -> None:
    """The sweep's progress on stderr: one line a task."""
    sys.stderr.write(f"evaluate {task}: {seconds:.1f}s\n")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.train.evaluate", description="evaluate a checkpoint")
    p.add_argument("--ckpt", required=True, help="a checkpoint directory (RUN/checkpoint) or a run directory")
    p.add_argument("--tasks", default=None, help="comma-separated (default: the tasks it was trained on)")
    p.add_argument("--episodes", type=cfgmod.integer, default=None, help="a task and seed (default: the checkpoint's)")
    p.add_argument("--seeds", type=cfgmod.integer, default=None, help="default: the checkpoint's")
    p.add_argument("--video", type=cfgmod.integer, default=0, help="write this many rollouts a task as mp4")
    p.add_argument("--perturb", default=None, metavar="FACTOR[,FACTOR]",
                   help=f"an evaluation setting: COLOSSEUM's factors, together ({', '.join(perturb.FACTOR_NAMES)}, "
                        f"or {perturb.ALL}: every factor that applies to a task)")
    p.add_argument("--strength", type=float, default=1.0, help="of --perturb's factors, in [0, 1] (1: COLOSSEUM's ranges)")
    p.add_argument("--displace", default=None, metavar="|".join(displacelib.SETTINGS),
                   help="an evaluation setting: an object moved mid-motion (tasks that declare it: stack_two_blocks)")
    p.add_argument("--out", default=None,
                   help="where results go (default: the run directory; with --perturb, RUN/perturb/SETTING; "
                        "with --displace, RUN/displace/SETTING)")
    return p


def check_args(args) -> tuple[str, ...] | None:
    """The command's own flags, checked before the checkpoint is read (BadInput otherwise):
    the tasks --tasks names, or None for the checkpoint's. None means "the checkpoint's" for
    --episodes and --seeds too; a count given must be in range (0 is refused, not replaced)."""
    if args.episodes is not None:
        cfgmod.check_flag("--episodes", args.episodes, cfgmod.EPISODES)
    if args.seeds is not None:
        cfgmod.check_flag("--seeds", args.seeds, cfgmod.SEEDS)
    cfgmod.check_flag("--video", args.video, cfgmod.EPISODES_OR_NONE)
    if args.perturb is None and args.strength != 1.0:
        raise BadInput("--strength needs --perturb")
    if args.perturb is not None:
        perturb.parse(args.perturb, args.strength)
    if args.displace is not None:
        displacelib.code(args.displace)
    if args.perturb is not None and args.displace is not None:
        raise BadInput("--perturb and --displace are separate settings: give one")
    return None if args.tasks is None else tuple(t.name for t in get_tasks(args.tasks))


def _evaluate(args) -> int:
    tasks = check_args(args)
    ckpt = Path(args.ckpt)
    if (ckpt / CKPT_NAME / "meta.json").exists():
        ckpt = ckpt / CKPT_NAME
    cfg = checkpoint.config_of(ckpt)
    if tasks is None:
        tasks = tuple(t.name for t in get_tasks(cfg.train.tasks))
    cfgmod.check_instructions(cfg, [get_task(t) for t in tasks])
    episodes = cfg.eval.episodes if args.episodes is None else args.episodes
    seeds = cfg.eval.seeds if args.seeds is None else args.seeds
    setting = None if args.perturb is None else perturb.parse(args.perturb, args.strength)
    if setting is not None:
        for t in tasks:
            perturb.factors_of(get_task(t), setting)
    if args.displace is not None:
        for t in tasks:
            displacelib.check(get_task(t), args.displace)
    default_out = (ckpt.parent / "perturb" / setting.name if setting is not None
                   else ckpt.parent / "displace" / args.displace if args.displace is not None else ckpt.parent)
    out = cli.check_dir(Path(args.out) if args.out else default_out, "--out")  # before the sweep, not after
    # Only the network's fields matter to evaluation: a checkpoint that predates a training
    # field (its config lacks it) still evaluates.
    state = checkpoint.restore(ckpt, init_state(cfg), cfg, only="net.")
    t0 = time.time()
    results, videos = evaluate(state.params, cfg, tasks, episodes, seeds, args.video, progress_line,
                               vocab=checkpoint.read_vocab(ckpt), glc_params=state.frozen, setting=setting,
                               displacement=args.displace)
    print(write_results(out, results, videos))
    n = episodes * seeds * len(tasks)
    dt = time.time() - t0
    print(json.dumps({"ckpt": str(ckpt), "perturb": None if setting is None else setting.name, "displace": args.displace,
                      "out": str(out), "episodes": n, "seconds": round(dt, 1), "episodes_per_second": round(n / dt, 2),
                      "device": jax.devices()[0].device_kind,
                      "average_success": sum(r["success_mean"] for r in results.values()) / len(results)}))
    return 0


def main(argv=None) -> int:
    """`python -m cpjax.train.evaluate --ckpt DIR ...`: a checkpoint's evaluation sweep."""
    return cli.run(_evaluate, _parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
