"""Analysis: how often RVT-2's augmentation gives slide_block's first keyframe a label the
expert would not give the augmented scene.

    python benchmarks/slide_block_labels.py [--draws 4000] [--out labels.json]

slide_block's expert pushes along an L-path and picks one of the two (which leg first): the
longer leg first (a rule in the block's frame, which moving the scene keeps), unless only the
other path is in reach, a test in the world frame. Augmentation turns the scene by a yaw about the keyframe's point and shifts it; its label
is the original keyframe moved with the scene. Where the expert, run on the moved scene, starts
the other L-path, the same kind of scene is labelled both ways. For each augmentation setting
this counts those draws, running the task's own expert (`SlideBlockToColorTarget.expert`) on
the original and on the moved episode; the first keyframe's position tells the L-paths apart.
CPU; pure JAX; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cpjax import geometry as geo  # noqa: E402
from cpjax.render.augment import yaw_shift_transform  # noqa: E402
from cpjax.sim.tasks import base, get_task  # noqa: E402
from cpjax.sim.tasks import slide_block as sb  # noqa: E402

TASK = get_task("slide_block_to_color_target")
WORLD = TASK.world()  # the expert checks its L-paths with the executor's IK


def _first_keyframe(info: sb.Info) -> jax.Array:
    """[3] position of the expert's first keyframe (the hover behind the block)."""
    ep = base.Episode(jnp.int32(0), None, None, info)
    return TASK.expert(WORLD, None, ep)[0][0, :3]


def _moved(info: sb.Info, yaw, shift, pivot) -> sb.Info:
    """The episode moved by the augmentation's own transform (`yaw_shift_transform`): turned by
    `yaw` about the vertical through `pivot`, then shifted by `shift` (xy)."""
    tf = yaw_shift_transform(yaw, jnp.append(shift, 0.0), pivot)
    move = lambda p: geo.transform_points(tf, p)  # noqa: E731
    return sb.Info(move(info.block), move(info.targets), move(info.goal), info.yaw + yaw)


@jax.jit
def _flips(key, max_yaw, max_shift):
    """bool: the augmented label starts the other L-path than the expert on the moved scene."""
    k_pos, k_goal, k_yaw, k_aug_yaw, k_shift = jax.random.split(key, 5)
    (x0, x1), (y0, y1) = sb.REGION
    lo, hi = jnp.array([x0, y0]), jnp.array([x1, y1])
    block = jnp.append(jax.random.uniform(k_pos, (2,), minval=lo, maxval=hi), 0.0)
    goal = jnp.append(jax.random.uniform(k_goal, (2,), minval=lo, maxval=hi), 0.0)
    info = sb.Info(block, jnp.tile(goal, (4, 1)), goal, jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi))
    k0 = _first_keyframe(info)
    yaw = jax.random.uniform(k_aug_yaw, (), minval=-max_yaw, maxval=max_yaw)
    shift = jax.random.uniform(k_shift, (2,), minval=-max_shift, maxval=max_shift)
    label = k0.at[:2].add(shift)  # the original keyframe moved with the scene (it is the pivot)
    expert = _first_keyframe(_moved(info, yaw, shift, k0))
    return jnp.linalg.norm(label[:2] - expert[:2]) > 0.01


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.draws)
    settings = {"yaw 45 deg + shift 12.5 cm (RVT-2)": (math.radians(45), 0.125), "shift only": (0.0, 0.125),
                "yaw only": (math.radians(45), 0.0), "none": (0.0, 0.0)}
    res = {"draws": args.draws, "flipped_fraction": {}}
    for name, (y, s) in settings.items():
        res["flipped_fraction"][name] = float(jnp.mean(jax.vmap(lambda k: _flips(k, y, s))(keys)))
    print(json.dumps(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
