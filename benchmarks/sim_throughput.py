"""Simulator throughput: MJX physics steps/s and camera frames/s against batch size, demos/s,
and the same scene stepped and rendered by MuJoCo C in one process and in a process pool.

  python benchmarks/sim_throughput.py --out sim_throughput.json [--quick]

Writes JSON (with the device's name) after every section, so a run cut short keeps what it
measured. Targets on one H100 (issue 2): >= 300,000 physics steps/s summed over environments
at batch >= 4096, >= 20,000 camera-frames/s of 128x128 RGB-D, >= 200 demos/s, and >= 2x the
16-process MuJoCo C pool on the same demos.

"The same demos" for MuJoCo C: each C demo runs the same number of mj_step calls and renders
the same number of 128x128 RGB-D frames (4 cameras at every keyframe, the wrist camera every
`record_every` substeps) as one of ours, with the arm tracking a joint path; the keypose
IK/planning is left out on the C side, which favours C.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cpjax  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco.mjx._src import collision_driver  # noqa: E402

from _timing import timed  # noqa: E402  (benchmarks/, the script's own folder)
from cpjax.sim import generate, grasp, raycast, robot, rollout  # noqa: E402
from cpjax.sim.config import SimConfig  # noqa: E402
from cpjax.sim.tasks import get_task  # noqa: E402


def _batch(tree, b):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), tree)


def physics(world, task, batches, n_steps, results, save, label=None):
    rb = robot.robot_of(world.mjx_model)
    slots = int(collision_driver.make_condim(world.mj_model).shape[0])
    st = jax.jit(lambda k: rollout.reset(world, task, k, jnp.int32(0)))(jax.random.PRNGKey(0))

    def roll(d, body_pos):
        m = world.mjx_model.replace(body_pos=body_pos)

        def body(d, _):
            return grasp.physics_step(m, d, rb), None

        return jax.lax.scan(body, d, None, length=n_steps)[0]

    fn = jax.jit(jax.vmap(roll))
    out = results.setdefault("physics", [])
    for b in batches:
        d, bp = _batch(st.d, b), _batch(st.ep.body_pos, b)
        try:
            first, t = timed(fn, d, bp)
            out.append({"task": label or task.name, "ngeom": world.mj_model.ngeom, "contact_slots": slots, "batch": b, "steps": n_steps, "compile_s": round(first - t, 2), "seconds": t,
                        "steps_per_s": b * n_steps / t})
        except Exception as e:  # noqa: BLE001  (report, keep measuring)
            out.append({"task": label or task.name, "batch": b, "error": str(e).splitlines()[0][:300]})
        print("physics", out[-1], flush=True)
        save()


def cameras(world, task, batches, results, save):
    st = jax.jit(lambda k: rollout.reset(world, task, k, jnp.int32(0)))(jax.random.PRNGKey(0))
    fn = jax.jit(jax.vmap(lambda d, rgba: raycast.render(world, d, rgba)[:2]))
    out = results.setdefault("camera", [])
    for b in batches:
        try:
            first, t = timed(fn, _batch(st.d, b), _batch(st.ep.geom_rgba, b))
            out.append({"batch": b, "frames": 4 * b, "compile_s": round(first - t, 2), "seconds": t,
                        "frames_per_s": 4 * b / t})
        except Exception as e:  # noqa: BLE001
            out.append({"batch": b, "error": str(e).splitlines()[0][:300]})
        print("camera", out[-1], flush=True)
        save()


def demos(tasks, batch, results, save):
    sim = SimConfig(batch=batch)
    out = results.setdefault("demos", [])
    for task in tasks:
        world = task.world(sim.scene)
        fn = rollout.demo_fn(world, task, sim)
        keys, variations = generate.episode_keys(0, task, 0, batch)
        try:
            first, t = timed(fn, keys, variations, reps=2)
            demo = fn(keys, variations)
            k, tsteps = task.max_keyframes, sim.control.total_steps
            out.append({"task": task.name, "batch": batch, "compile_s": round(first - t, 2), "seconds": t,
                        "demos_per_s": batch / t, "expert_success": float(np.mean(np.asarray(demo.success))),
                        "keyframes": k, "physics_steps_per_demo": k * tsteps,
                        "frames_per_demo": 4 * k + k * (tsteps // sim.control.record_every)})
        except Exception as e:  # noqa: BLE001
            out.append({"task": task.name, "batch": batch, "error": str(e).splitlines()[0][:300]})
        print("demos", out[-1], flush=True)
        save()


# --- MuJoCo C -----------------------------------------------------------------------------------


def _c_worker(args):
    """Run `n_demos` C demos: mj_step x steps_per_demo and render frames_per_demo RGB-D."""
    xml, n_demos, steps_per_demo, keyframes, wrist_per_kf, size = args
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, size, size)
    q0 = d.qpos[:7].copy()
    t0 = time.perf_counter()
    frames = 0
    steps_per_kf = steps_per_demo // keyframes
    every = max(steps_per_kf // max(wrist_per_kf, 1), 1)
    for _ in range(n_demos):
        mujoco.mj_resetData(m, d)
        for k in range(keyframes):
            for cam in range(4):
                r.update_scene(d, camera=cam)
                r.disable_depth_rendering()
                r.render()
                r.enable_depth_rendering()
                r.render()
                frames += 1
            for s in range(steps_per_kf):
                d.ctrl[:7] = q0 + 0.3 * np.sin(0.01 * (k * steps_per_kf + s))
                mujoco.mj_step(m, d)
                if wrist_per_kf and (s + 1) % every == 0:
                    r.update_scene(d, camera=3)
                    r.disable_depth_rendering()
                    r.render()
                    r.enable_depth_rendering()
                    r.render()
                    frames += 1
    r.close()
    return time.perf_counter() - t0, frames


def mujoco_c(world, task, results, save, pool_sizes=(1, 16), demos_per_proc=4):
    import mujoco

    sim = SimConfig()
    k, tsteps = task.max_keyframes, sim.control.total_steps
    wrist = tsteps // sim.control.record_every
    out = results.setdefault("mujoco_c", {"task": task.name, "steps_per_demo": k * tsteps,
                                          "frames_per_demo": 4 * k + k * wrist})
    # Physics alone, one process.
    m = mujoco.MjModel.from_xml_string(world.xml)
    d = mujoco.MjData(m)
    n = 20000
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    out["steps_per_s_1proc"] = n / (time.perf_counter() - t)
    for procs in pool_sizes:
        job = (world.xml, demos_per_proc, k * tsteps, k, wrist, world.cfg.image_size)
        try:
            t = time.perf_counter()
            if procs == 1:
                res = [_c_worker(job)]
            else:
                with mp.get_context("spawn").Pool(procs) as pool:
                    res = pool.map(_c_worker, [job] * procs)
            wall = time.perf_counter() - t
            out[f"pool{procs}"] = {"processes": procs, "demos": procs * demos_per_proc, "wall_s": wall,
                                   "demos_per_s": procs * demos_per_proc / wall,
                                   "frames_per_s": sum(f for _, f in res) / wall}
        except Exception as e:  # noqa: BLE001
            out[f"pool{procs}"] = {"processes": procs, "error": str(e).splitlines()[0][:300]}
        print("mujoco_c", procs, out[f"pool{procs}"], flush=True)
        save()


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="sim_throughput.json")
    p.add_argument("--quick", action="store_true", help="small batches (a CPU smoke run)")
    p.add_argument("--sections", default="physics,camera,demos,mujoco_c")
    p.add_argument("--physics-batches", default="1024,4096,8192")
    p.add_argument("--physics-tasks", default="stack_blocks",
                   help="scenes to step (stack_blocks: 8 free boxes; slide_block_to_color_target: 1, as "
                        "MuJoCo Playground's Panda pick-cube scene); NAME:all steps the task's world without "
                        "its Task.max_geom_pairs cap, every candidate pair collided")
    p.add_argument("--camera-batches", default="64,256,1024")
    p.add_argument("--demo-batch", type=int, default=512)
    p.add_argument("--demo-tasks", default="push_buttons,slide_block_to_color_target,stack_blocks")
    p.add_argument("--pool", default="1,16")
    args = p.parse_args(argv)
    if args.quick:
        args.physics_batches, args.camera_batches, args.demo_batch, args.pool = "4", "2", 2, "1,2"
    dev = jax.devices()[0]
    results = {"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__,
               "host": platform.node(), "cpus": os.cpu_count()}

    def save():
        with open(args.out + ".tmp", "w") as f:
            json.dump(results, f, indent=1)
        os.replace(args.out + ".tmp", args.out)

    sections = args.sections.split(",")
    task = get_task("stack_blocks")  # the most contact pairs of the three
    world = task.world()
    results["scene"] = {"task": task.name, "nbody": world.mj_model.nbody, "ngeom": world.mj_model.ngeom,
                        "nq": world.mj_model.nq}
    if "physics" in sections:
        for spec in args.physics_tasks.split(","):
            name, _, mode = spec.partition(":")
            pt = get_task(name)
            physics(pt.world(capped=mode != "all"), pt, [int(b) for b in args.physics_batches.split(",")], 100, results, save, label=spec)
    if "camera" in sections:
        cameras(world, task, [int(b) for b in args.camera_batches.split(",")], results, save)
    if "mujoco_c" in sections:
        mujoco_c(world, task, results, save, tuple(int(x) for x in args.pool.split(",")), 1 if args.quick else 4)
    if "demos" in sections:
        demos([get_task(t) for t in args.demo_tasks.split(",")], args.demo_batch, results, save)
    # Summary against the targets.
    phys = [r for r in results.get("physics", []) if "steps_per_s" in r]
    cam = [r for r in results.get("camera", []) if "frames_per_s" in r]
    dem = [r for r in results.get("demos", []) if "demos_per_s" in r]
    summary = {}
    if phys:
        for name in dict.fromkeys(r["task"] for r in phys):
            summary[f"physics_steps_per_s_max_{name}"] = max(r["steps_per_s"] for r in phys if r["task"] == name)
    if cam:
        summary["camera_frames_per_s_max"] = max(r["frames_per_s"] for r in cam)
    if dem:
        summary["demos_per_s_mean_over_tasks"] = float(np.mean([r["demos_per_s"] for r in dem]))
        sb = [r for r in dem if r["task"] == task.name]
        c = results.get("mujoco_c", {}).get(f"pool{max(int(x) for x in args.pool.split(','))}", {})
        if sb and "demos_per_s" in c:
            summary["stack_blocks_mjx_over_c_pool"] = sb[0]["demos_per_s"] / c["demos_per_s"]
    results["summary"] = summary
    save()
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
