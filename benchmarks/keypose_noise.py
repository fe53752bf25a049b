"""Analysis: how much keypose error each task tolerates.

    python benchmarks/keypose_noise.py [--tasks T1,T2] [--sigmas 0,0.005,0.01,0.02] [--episodes 50] [--axes xyz] [--out F]
    python benchmarks/keypose_noise.py --tasks push_buttons --z-shifts=-0.01,0.01   # fixed heights instead

A trained policy predicts each keypose's translation to within some error (RVT-2's heatmaps
on 112 px views: a few millimetres to a couple of centimetres). This runs each task's expert
with independent Gaussian noise of standard deviation sigma (metres, per axis) added to every
keyframe's translation, open loop (the keyframes are planned on the first scene, as the
expert plans them, and not re-planned from where the objects went), and counts an episode a
success once the task's success test holds after a keyframe, as the evaluation sweep does. It
says which tasks fail on accuracy a policy cannot reach in its budget, as opposed to failing
on what it has learnt. Open loop is pessimistic: a policy in the loop sees where a pushed
block went and can aim its next keyframes there. Physics only (no cameras); episodes and
variations come from the same keys for every sigma. `--axes` noises only some of the world
axes (`xy`: the table plane, `z`: height), to tell which a task is sensitive to; `--z-shifts`
moves every keyframe by fixed heights instead, without noise. Writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cpjax.config import CORE_TASKS  # noqa: E402
from cpjax.schema import ACTION  # noqa: E402
from cpjax.sim import rollout  # noqa: E402
from cpjax.sim.config import SimConfig  # noqa: E402
from cpjax.sim.tasks import get_task  # noqa: E402

CFG = SimConfig(render=False, record_wrist=False)


def noisy_expert(world, task, axes: str = "xyz"):
    """Jitted (keys [E, 2], variations [E], sigma [], dz []) -> success [E]: the expert's
    keyframes, each translation moved by N(0, sigma^2) along each of `axes` and by dz metres
    up, executed open loop."""
    mask = jnp.asarray([float(a in axes) for a in "xyz"])

    def one(key, variation, sigma, dz):
        k_ep, k_noise = jax.random.split(key)
        st = rollout.reset(world, task, k_ep, variation)
        keyframes, n = task.expert(world, st.d, st.ep)
        noise = sigma * mask * jax.random.normal(k_noise, (keyframes.shape[0], 3))
        noisy = keyframes.at[:, ACTION["translation"]].add(noise.at[:, 2].add(dz))
        # The padding rows after the expert's n keyframes repeat its last one (a no-op move):
        # they repeat the last noisy one, so no extra moves are made.
        valid = jnp.arange(keyframes.shape[0]) < n
        keyframes = jnp.where(valid[:, None], noisy, noisy[jnp.maximum(n - 1, 0)])

        def body(c, a):  # success counts once reached, as in the evaluation sweep
            s, ok = c
            s = rollout.step(world, task, s, a, CFG)[0]
            return (s, ok | (task.success(world, s.d, s.ep) & ~s.failed)), None

        (st, ok), _ = jax.lax.scan(body, (st, jnp.bool_(False)), keyframes)
        return ok

    return jax.jit(lambda keys, variations, sigma, dz: rollout.batched(lambda k, v: one(k, v, sigma, dz))(keys, variations))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default=CORE_TASKS)
    ap.add_argument("--sigmas", default="0,0.005,0.01,0.02")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--axes", default="xyz", help="the world axes that get noise: xyz, xy, z, ...")
    ap.add_argument("--z-shifts", default=None, metavar="DZ,...",
                    help="instead of noise: every keyframe moved up by each of these heights (metres; negative: down)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if not args.axes or set(args.axes) - set("xyz"):
        ap.error(f"--axes {args.axes!r}: expected letters of xyz")
    try:
        sigmas = [float(s) for s in args.sigmas.split(",")]
        shifts = None if args.z_shifts is None else [float(x) for x in args.z_shifts.split(",")]
    except ValueError as e:
        ap.error(f"--sigmas and --z-shifts take comma-separated metres ({e})")
    res = {"device": jax.devices()[0].device_kind, "episodes": args.episodes, "success": {},
           **({"sigmas_m": sigmas, "axes": args.axes} if shifts is None else {"z_shifts_m": shifts})}
    for name in args.tasks.split(","):
        task = get_task(name)
        world = task.world()
        fn = noisy_expert(world, task, args.axes)
        keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
        variations = jnp.arange(args.episodes, dtype=jnp.int32) % task.n_variations
        t0 = time.time()
        runs = [(s, 0.0) for s in sigmas] if shifts is None else [(0.0, dz) for dz in shifts]
        rates = [round(float(jnp.mean(fn(keys, variations, jnp.float32(s), jnp.float32(dz)))), 4) for s, dz in runs]
        res["success"][name] = dict(zip(map(str, sigmas if shifts is None else shifts), rates))
        print(f"{name}: {res['success'][name]} ({time.time() - t0:.0f} s)", file=sys.stderr)
    print(json.dumps(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
