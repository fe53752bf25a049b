"""Command line of the simulator: `python -m cpjax.sim {tasks,generate,render,video}`.

  tasks                                       the registered tasks, variations and templates
  generate --tasks T1,T2 --episodes N --config cpu_tiny --out DIR
                                              expert demonstrations to a sharded dataset; a
                                              progress bar on stderr, a last line of JSON
  render --task T --seed S --out DIR          cameras.png, depth.npy, cameras.json, scene.xml,
                                              qpos.npy of one sampled scene
  video --task T --seed S --out F.mp4         an expert rollout, front and wrist side by side

Bad input (unknown task, variation out of range, malformed config value, an output that
exists without --overwrite or cannot be written) prints one line and exits with code 2,
leaving nothing half-written.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from cpjax.progress import Progress

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """A user error: reported as one line, exit code 2."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.sim", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("tasks", help="list the tasks")

    g = sub.add_parser("generate", help="generate expert demonstrations")
    g.add_argument("--tasks", required=True, help="comma-separated task names, or all")
    g.add_argument("--episodes", type=int, required=True, help="episodes per task")
    g.add_argument("--config", default="cpu_tiny", help="preset: cpu_tiny, gpu_small, paper")
    g.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override, e.g. sim.batch=8")
    g.add_argument("--out", required=True, help="dataset directory (must not exist)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--overwrite", action="store_true")

    for name in ("render", "video"):
        r = sub.add_parser(name, help=f"{name} one episode")
        r.add_argument("--task", required=True)
        r.add_argument("--seed", type=int, default=0)
        r.add_argument("--variation", type=int, default=None, help="default: drawn from the seed")
        r.add_argument("--out", required=True)
        r.add_argument("--overwrite", action="store_true")
        r.add_argument("--shadows", action="store_true")
    return p


def _task(name: str):
    from cpjax.sim.tasks import get_task

    try:
        return get_task(name)
    except ValueError as e:
        raise BadInput(str(e)) from None


def _tasks(names: str):
    if names.strip() == "all":
        from cpjax.sim.tasks import TASKS

        return list(TASKS.values())
    out = [_task(n) for n in names.split(",") if n.strip()]
    if not out:
        raise BadInput("no task given: --tasks needs at least one name")
    return out


def _check_out(path: Path, overwrite: bool):
    if path.exists() and not overwrite:
        raise BadInput(f"output {str(path)!r} exists; pass --overwrite to replace it")
    probe = path.resolve().parent
    while not probe.exists():
        probe = probe.parent
    try:  # a real write, not os.access: root passes access checks on read-only file systems
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError:
        raise BadInput(f"output {str(path)!r} cannot be written: {str(probe)!r} is not a writable directory") from None


def cmd_tasks(_args) -> int:
    from cpjax.sim.tasks import TASKS

    for t in TASKS.values():
        print(f"{t.name:32s} {t.n_variations:3d} variations   \"{t.template}\"")
    return 0


def cmd_generate(args) -> int:
    from cpjax import config as cfgmod

    tasks = _tasks(args.tasks)
    if args.episodes < 1:
        raise BadInput(f"--episodes must be >= 1, got {args.episodes}")
    try:
        cfg = cfgmod.apply_overrides(cfgmod.preset(args.config), args.set)
    except cfgmod.ConfigError as e:
        raise BadInput(str(e)) from None
    out = Path(args.out)
    _check_out(out, args.overwrite)

    import jax

    from cpjax.sim import dataset, generate

    meta = {"config": args.config, "overrides": args.set, "seed": args.seed, "episodes": args.episodes,
            "tasks": [t.name for t in tasks]}
    total = args.episodes * len(tasks)
    bar = Progress(total, "generate")
    report, t0 = {}, time.time()
    try:
        writer = dataset.DatasetWriter(out, overwrite=args.overwrite, meta=meta)
    except dataset.DatasetError as e:
        raise BadInput(str(e)) from None
    with writer:
        # The tasks' programs compile side by side (on the CPU a group at a time, see
        # generate.demo_program_groups); compile_seconds sums the waits for them.
        ti, compile_s, t_wait = 0, 0.0, time.time()
        for group in generate.demo_program_groups(tasks, cfg.sim, args.episodes):
            compile_s += time.time() - t_wait
            for task, fn in group:
                ok, t_task = 0, time.time()
                for shard in generate.demo_shards(task, cfg.sim, args.episodes, seed=args.seed + 1000 * ti, fn=fn):
                    writer.add_shard(task.name, shard)
                    ok += int(shard["success"].sum())
                    bar.update(len(shard["success"]), task.name)
                dt_task = time.time() - t_task
                report[task.name] = {"episodes": args.episodes, "expert_success": ok / args.episodes,
                                     "seconds": round(dt_task, 2)}
                sys.stderr.write(f"{task.name}: expert {ok}/{args.episodes} in {dt_task:.1f}s\n")
                ti += 1
            t_wait = time.time()
    dt = time.time() - t0
    print(json.dumps({"out": str(out), "tasks": report, "episodes": total, "seconds": round(dt, 2),
                      "compile_seconds": round(compile_s, 2),
                      "demos_per_second": round(total / dt, 3), "device": jax.devices()[0].device_kind}))
    return 0


def _episode(task, seed: int, variation):
    """Sample one episode: (world, initial state, variation)."""
    import jax
    import jax.numpy as jnp

    from cpjax.sim import rollout

    if variation is None:
        variation = int(jax.random.randint(jax.random.PRNGKey(seed + 7919), (), 0, task.n_variations))
    try:
        task.check_variation(variation)
    except ValueError as e:
        raise BadInput(str(e)) from None
    world = task.world()
    st = jax.jit(lambda k, v: rollout.reset(world, task, k, v))(jax.random.PRNGKey(seed), jnp.int32(variation))
    return world, st, variation


def cmd_render(args) -> int:
    task = _task(args.task)
    out = Path(args.out)
    _check_out(out, args.overwrite)
    world, st, variation = _episode(task, args.seed, args.variation)

    import jax
    import mujoco
    import numpy as np

    from cpjax.sim import camera, media

    fr = jax.jit(lambda d, rgba: camera.render(world, d, rgba, shadows=args.shadows))(st.d, st.ep.geom_rgba)
    fr = jax.tree.map(np.asarray, fr)
    out.resolve().parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.resolve().parent))
    try:
        media.write_png(tmp / "cameras.png", media.contact_sheet(fr.rgb, fr.depth, names=_camera_names()))
        np.save(tmp / "depth.npy", fr.depth.astype(np.float32))
        np.save(tmp / "qpos.npy", np.asarray(st.d.qpos))
        cams = [{"name": n, "width": int(fr.rgb.shape[2]), "height": int(fr.rgb.shape[1]),
                 "K": fr.K[i].tolist(), "cam2world": fr.cam2world[i].tolist()} for i, n in enumerate(_camera_names())]
        (tmp / "cameras.json").write_text(json.dumps({"task": task.name, "seed": args.seed, "variation": variation,
                                                      "instruction": task.instruction(variation), "cameras": cams}, indent=1))
        m = mujoco.MjModel.from_xml_string(world.xml)  # mj_saveLastXML saves the last loaded XML
        m.body_pos[:] = np.asarray(st.ep.body_pos)
        m.geom_rgba[:] = np.asarray(st.ep.geom_rgba)
        mujoco.mj_saveLastXML(str(tmp / "scene.xml"), m)
        _replace_dir(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                      "instruction": task.instruction(variation)}))
    return 0


def _camera_names():
    from cpjax.sim.scene import CAMERA_NAMES

    return CAMERA_NAMES


def _replace_dir(tmp: Path, out: Path):
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()
    else:
        os.replace(tmp, out)


def cmd_video(args) -> int:
    task = _task(args.task)
    out = Path(args.out)
    if out.suffix.lower() != ".mp4":
        raise BadInput(f"--out must name an .mp4 file, got {str(out)!r}")
    _check_out(out, args.overwrite)
    world, st, variation = _episode(task, args.seed, args.variation)

    import numpy as np

    from cpjax.sim import media, rollout

    frames, success = rollout.video_frames(world, task, st, shadows=args.shadows)
    out.resolve().parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.mp4")
    try:
        media.write_mp4(tmp, np.concatenate([frames[:, 0], frames[:, 1]], axis=2), fps=20)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                      "instruction": task.instruction(variation), "frames": int(frames.shape[0]),
                      "expert_success": bool(success)}))
    return 0


def main(argv=None) -> int:
    from cpjax._cache import enable_compile_cache

    args = _parser().parse_args(argv)
    enable_compile_cache()
    try:
        return {"tasks": cmd_tasks, "generate": cmd_generate, "render": cmd_render, "video": cmd_video}[args.cmd](args)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)

    sys.exit(main())
