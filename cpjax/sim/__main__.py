"""Command line of the simulator: `python -m cpjax.sim {tasks,generate,render,video}`.

  tasks                                       the registered tasks, variations and templates
  generate --tasks T1,T2 --episodes N --config cpu_tiny --out DIR
                                              expert demonstrations to a sharded dataset; a
                                              progress bar on stderr, a last line of JSON
  render --task T --seed S --out DIR          cameras.png, depth.npy, cameras.json, scene.xml,
                                              qpos.npy of one sampled scene
  render ... --perturb FACTOR[,FACTOR]        the same under COLOSSEUM's factors (cpjax.sim.perturb);
  render ... --perturb each                   perturb.png: a row unperturbed, one a factor that applies, one all
  video --task T --seed S --out F.mp4         an expert rollout, front and wrist side by side
  video ... --displace target|base            the same with an object moved mid-motion (cpjax.sim.displace),
                                              the expert re-planning from the true state

Bad input (unknown task, variation out of range, malformed config value, an output that
exists without --overwrite or cannot be written) prints one line and exits with code 2,
leaving nothing half-written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import mujoco
import numpy as np

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax.errors import BadInput
from cpjax.progress import Progress
from cpjax.schema import CAMERA_NAMES
from cpjax.sim import dataset, displace, generate, media, perturb, raycast, rollout
from cpjax.sim.tasks import REAL_TASKS, TASKS, get_task, get_tasks, vocabulary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.sim", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("tasks", help="list the tasks")

    g = sub.add_parser("generate", help="generate expert demonstrations")
    g.add_argument("--tasks", required=True, help="comma-separated task names, or all")
    g.add_argument("--episodes", type=cfgmod.integer, required=True, help=f"episodes per task, at most {cfgmod.MAX_EPISODES:,}")
    g.add_argument("--config", default="cpu_tiny", help="preset: cpu_tiny, gpu_small, paper")
    g.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override, e.g. sim.batch=8")
    g.add_argument("--out", required=True, help="dataset directory (must not exist)")
    g.add_argument("--seed", type=cfgmod.integer, default=0)
    g.add_argument("--overwrite", action="store_true")
    g.add_argument("--perturb", default=None, metavar="FACTOR[,FACTOR]",
                   help="run the expert under an evaluation setting of cpjax.sim.perturb (its success under it)")

    for name in ("render", "video"):
        r = sub.add_parser(name, help=f"{name} one episode")
        r.add_argument("--task", required=True)
        r.add_argument("--seed", type=cfgmod.integer, default=0)
        r.add_argument("--variation", type=cfgmod.integer, default=None, help="default: drawn from the seed")
        r.add_argument("--out", required=True)
        r.add_argument("--overwrite", action="store_true")
        r.add_argument("--shadows", action="store_true")
        r.add_argument("--perturb", default=None, metavar="FACTOR[,FACTOR]",
                       help=f"sample the scene under these factors ({', '.join(perturb.FACTOR_NAMES)}, {perturb.ALL})"
                            + ("; 'each' renders a row unperturbed, one a factor that applies and one all (a contact sheet)"
                               if name == "render" else ""))
        if name == "video":
            r.add_argument("--displace", default=None, metavar="|".join(displace.SETTINGS),
                           help="move an object mid-motion (cpjax.sim.displace); the expert re-plans from the true state")
    return p


def cmd_tasks(_args) -> int:
    for t in TASKS.values():
        print(f"{t.name:32s} {t.n_variations:3d} variations   \"{t.template}\"")
    for t in REAL_TASKS.values():  # the paper's real-world tasks, simulated (not in "all")
        moved = f"   displace: {', '.join(t.displaceable)}" if t.displaceable else ""
        print(f"{t.name:32s} {t.n_variations:3d} variations   \"{t.template}\"   (the paper's real-world task){moved}")
    return 0


def generate_args(args):
    """generate's flags and config, checked before any work: (tasks, config), or BadInput.
    Reads, writes and compiles nothing."""
    tasks = get_tasks(args.tasks)
    cfgmod.check_flag("--episodes", args.episodes, cfgmod.EPISODES)
    cfgmod.check_flag("--seed", args.seed, cfgmod.SEED)  # task i's demos use --seed + 1000 i
    setting = None if args.perturb is None else perturb.parse(args.perturb)
    for t in tasks if setting is not None else ():
        perturb.factors_of(t, setting)
    return tasks, cfgmod.apply_overrides(cfgmod.preset(args.config), args.set), setting


def cmd_generate(args) -> int:
    tasks, cfg, setting = generate_args(args)
    out = cli.check_out(args.out, args.overwrite)
    meta = {"config": args.config, "overrides": args.set, "seed": args.seed, "episodes": args.episodes,
            **({} if setting is None else {"perturb": setting.name}),
            "tasks": [t.name for t in tasks], "vocabulary": list(vocabulary())}  # the instructions' words, as tokenised
    total = args.episodes * len(tasks)
    bar = Progress(total, "generate")
    report, t0 = {}, time.time()
    with dataset.DatasetWriter(out, overwrite=args.overwrite, meta=meta) as writer:
        # The tasks' programs compile side by side (on the CPU a group at a time, see
        # generate.demo_program_groups); compile_seconds sums the waits for them.
        ti, compile_s, t_wait = 0, 0.0, time.time()
        for group in generate.demo_program_groups(tasks, cfg.sim, args.episodes, setting):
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
    print(json.dumps({"out": str(out), "perturb": None if setting is None else setting.name, "tasks": report,
                      "episodes": total, "seconds": round(dt, 2),
                      "compile_seconds": round(compile_s, 2),
                      "demos_per_second": round(total / dt, 3), "device": jax.devices()[0].device_kind}))
    return 0


REPLAN_STEPS = 10  # video --displace: keyframes the re-planning expert may take
EACH = "each"  # render --perturb each: the contact sheet of every factor that applies


def _scene_setting(task, args):
    """--perturb of render and video as a Setting (None without), checked against the task."""
    if args.perturb is None or args.perturb == EACH:
        if args.perturb == EACH and args.cmd != "render":
            raise BadInput(f"--perturb {EACH} is render's (a contact sheet); name factors for video")
        return None
    setting = perturb.parse(args.perturb)
    perturb.factors_of(task, setting)
    return setting


def perturb_sheet(world, task, st, seed: int):
    """Each factor that applies to `task`, alone, then all of them, on the settled episode `st`
    (its seed's perturbation key): one row a setting of the four cameras' RGB, the unperturbed
    scene first ([(row label, rgb (4, H, W, 3))], and the factors that do not apply with why).
    The factors change colours, textures, lights and camera poses, which a picture shows;
    friction and mass rows look as the first."""
    from mujoco import mjx

    key = jax.random.fold_in(jax.random.PRNGKey(seed), perturb.PERTURB_SALT)

    @jax.jit
    def frames(d, ep, strengths):  # one program for every row: the strengths are its input
        ep, qpos = perturb.apply(world, task, ep, key, strengths, d.qpos)
        m = rollout.env_model(world, ep)
        d = mjx.camlight(m, mjx.kinematics(m, d.replace(qpos=qpos)))  # the cameras a setting moved, the objects it placed or resized
        return raycast.render(world, d, ep.geom_rgba, look=rollout.look(ep), geom_size=rollout.geom_size(ep)).rgb

    settings, skipped = perturb.table_settings(task)
    rows = [("unperturbed" if name == "none" else name, np.asarray(frames(st.d, st.ep, s))) for name, s in settings]
    return rows, skipped


def cmd_render(args) -> int:
    task = get_task(args.task)
    cfgmod.check_scene(task, args.seed, args.variation)
    setting = _scene_setting(task, args)
    out = cli.check_out(args.out, args.overwrite)
    world, st, variation = rollout.sample_episode(task, args.seed, args.variation, setting, perturbable=args.perturb == EACH)
    if args.perturb == EACH:
        rows, skipped = perturb_sheet(world, task, st, args.seed)
        sheet = np.concatenate([media.contact_sheet(rgb, names=[f"{label}: {n}" for n in CAMERA_NAMES]) for label, rgb in rows])
        with io.atomic_dir(out) as tmp:
            media.write_png(tmp / "perturb.png", sheet)
            (tmp / "perturb.json").write_text(json.dumps({"task": task.name, "seed": args.seed, "variation": variation,
                                                          "rows": [label for label, _ in rows], "not_applied": skipped},
                                                         indent=1))
        print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                          "rows": [label for label, _ in rows], "not_applied": skipped}))
        return 0
    fr = jax.jit(lambda d, ep: raycast.render(world, d, ep.geom_rgba, shadows=args.shadows, look=rollout.look(ep),
                                              geom_size=rollout.geom_size(ep)))(st.d, st.ep)
    fr = jax.tree.map(np.asarray, fr)
    with io.atomic_dir(out) as tmp:
        media.write_png(tmp / "cameras.png", media.contact_sheet(fr.rgb, fr.depth, names=CAMERA_NAMES))
        np.save(tmp / "depth.npy", fr.depth.astype(np.float32))
        np.save(tmp / "qpos.npy", np.asarray(st.d.qpos))
        cams = [{"name": n, "width": int(fr.rgb.shape[2]), "height": int(fr.rgb.shape[1]),
                 "K": fr.K[i].tolist(), "cam2world": fr.cam2world[i].tolist()} for i, n in enumerate(CAMERA_NAMES)]
        (tmp / "cameras.json").write_text(json.dumps({"task": task.name, "seed": args.seed, "variation": variation,
                                                      "instruction": task.instruction(variation),
                                                      "perturb": None if setting is None else setting.name, "cameras": cams},
                                                     indent=1))
        m = mujoco.MjModel.from_xml_string(world.xml)  # mj_saveLastXML saves the last loaded XML
        m.body_pos[:] = np.asarray(st.ep.body_pos)
        m.geom_rgba[:] = np.asarray(st.ep.geom_rgba)
        if st.ep.scene is not None:  # the setting's cameras, friction and mass (textures and lights are the renderer's)
            for f in ("cam_pos", "cam_quat", "geom_friction", "body_mass", "body_inertia"):
                getattr(m, f)[:] = np.asarray(getattr(st.ep.scene, f))
        mujoco.mj_saveLastXML(str(tmp / "scene.xml"), m)
    print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                      "instruction": task.instruction(variation), "perturb": None if setting is None else setting.name}))
    return 0


def cmd_video(args) -> int:
    task = get_task(args.task)
    cfgmod.check_scene(task, args.seed, args.variation)
    out = Path(args.out)
    if out.suffix.lower() != ".mp4":
        raise BadInput(f"--out must name an .mp4 file, got {str(out)!r}")
    setting = _scene_setting(task, args)
    if args.displace is not None:
        displace.check(task, args.displace)
    cli.check_out(out, args.overwrite)
    world, st, variation = rollout.sample_episode(task, args.seed, args.variation, setting, args.displace)
    frames, success = rollout.video_frames(world, task, st, shadows=args.shadows,
                                           max_steps=None if args.displace is None else REPLAN_STEPS)
    with io.atomic_file(out) as tmp:
        media.write_mp4(tmp, np.concatenate([frames[:, 0], frames[:, 1]], axis=2), fps=20)
    print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                      "instruction": task.instruction(variation), "frames": int(frames.shape[0]),
                      "displace": args.displace, "expert_success": bool(success)}))
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    return cli.run({"tasks": cmd_tasks, "generate": cmd_generate, "render": cmd_render, "video": cmd_video}[args.cmd],
                   args)


if __name__ == "__main__":
    sys.exit(main())
