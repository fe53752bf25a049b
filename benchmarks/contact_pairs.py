"""Analysis: MJX's contact slots a task's world allocates, and how many geom pairs can touch at
once along the expert's episodes (the evidence for `Task.max_geom_pairs`).

    python benchmarks/contact_pairs.py [--tasks stack_blocks,put_groceries_in_cupboard]
                                       [--episodes 8] [--every 5] [--out pairs.json]

MJX collides every candidate geom pair at every physics step, touching or not, and solves for
every contact slot it allocates (four a box-box pair): the eight-block stack_blocks scene has
240 slots against slide_block's 16 (its six-block version's 156 stepped about 12 times slower on
the GPU). A pair can touch only while the bounding spheres of its two geoms overlap. For each
task this runs the expert (one episode a variation step, CPU, the executor recording every
`--every` substeps) and reports, per kind of pair (geom types), the pairs there are and the most
whose bounding spheres overlap at one recorded substep; the contacts actually penetrating; and
the contact slots with and without the task's cap. A cap above the overlap maximum drops no pair that can
touch in those episodes. Runs on the uncapped world, so it measures what the cap must cover.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco.mjx._src import collision_driver  # noqa: E402

from cpjax.sim import control, robot, rollout  # noqa: E402
from cpjax.sim.tasks import base, get_task  # noqa: E402


def pair_kinds(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """{'BOX-BOX': int [P, 2] geom ids, ...}: MJX's candidate pairs, by the kind of collision."""
    out = {}
    for k, v in collision_driver._geom_groups(m).items():
        name = "-".join(mujoco.mjtGeom(t).name.removeprefix("mjGEOM_") for t in k.types)
        pairs = np.array([p[:2] for p in v], np.int32)
        out[name] = np.concatenate([out[name], pairs]) if name in out else pairs
    return out


def slots(m: mujoco.MjModel) -> int:
    """Contact slots MJX allocates for this model (its constraint rows are 4 a slot here)."""
    return int(collision_driver.make_condim(m).shape[0])


def measure(task: base.Task, episodes: int, every: int) -> dict:
    world = task.world(capped=False)
    kinds = pair_kinds(world.mj_model)
    rbound = jnp.asarray(world.mj_model.geom_rbound)
    ctl = dataclasses.replace(control.ControlConfig(), record_every=every)

    def counts(d):  # pairs a kind with overlapping bounding spheres, then penetrating contacts
        out = []
        for p in kinds.values():
            p = jnp.asarray(p)
            gap = jnp.linalg.norm(d.geom_xpos[p[:, 0]] - d.geom_xpos[p[:, 1]], axis=-1) - rbound[p[:, 0]] - rbound[p[:, 1]]
            out.append(jnp.sum(gap < 0))
        return jnp.stack(out + [jnp.sum(d._impl.contact.dist < 0)])

    rb = robot.robot_of(world.mjx_model)

    @jax.jit
    def episode(key, variation):
        st = rollout.reset(world, task, key, variation)
        keyframes, _ = task.expert(world, st.d, st.ep)

        def body(st, a):
            d, info = control.execute(rollout.env_model(world, st.ep), st.d, a, rb, ctl, counts)
            return rollout.EnvState(d, task.update(world, d, st.ep), st.k + 1, st.failed | ~info.ok, st.reason), info.frames

        st, frames = jax.lax.scan(body, st, keyframes)
        return frames.max(axis=(0, 1)), task.success(world, st.d, st.ep) & ~st.failed

    t0 = time.perf_counter()
    keys = jax.random.split(jax.random.PRNGKey(0), episodes)
    worst, ok = [], 0
    for i in range(episodes):
        mx, s = episode(keys[i], jnp.int32(i * task.n_variations // episodes))
        worst.append(np.asarray(mx))
        ok += bool(s)
    worst = np.max(worst, axis=0)
    return {
        "pairs": {k: int(len(v)) for k, v in kinds.items()},
        "max_overlapping_pairs": {k: int(w) for k, w in zip(kinds, worst[:-1])},
        "max_penetrating_contacts": int(worst[-1]),
        "contact_slots": slots(world.mj_model),
        "max_geom_pairs": task.max_geom_pairs,
        "contact_slots_capped": slots(task.world().mj_model),
        "expert_success": f"{ok}/{episodes}",
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="stack_blocks,put_groceries_in_cupboard")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--every", type=int, default=5, help="record every this many substeps (divides 25)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    res = {"device": jax.devices()[0].device_kind, "episodes": args.episodes, "every": args.every, "tasks": {}}
    for name in args.tasks.split(","):
        res["tasks"][name] = r = measure(get_task(name), args.episodes, args.every)
        print(json.dumps({name: r}), flush=True)
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
