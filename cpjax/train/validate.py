"""Held-out keypose error: the policy at every keyframe of expert demos it did not train on.

The evaluation sweep says whether episodes succeed; this says by how much each prediction
misses, and where. Each held-out keyframe's observation (what the four cameras saw before the
expert's move) goes through the policy, teacher-forced, and its keypose is compared with the
expert's (where the task accepts several answers, as any of stack_blocks' unstacked target
blocks for a grasp, with the nearest: `Task.interchangeable`): the distance of the final
point and of stage 1's point (stage 2 sees only a cube of a quarter of the scene's side about
it), the rotation error up to the task's yaw symmetry, and whether the gripper and collision
flags agree. Read beside `benchmarks/keypose_noise.py` (how much translation error each
task's expert tolerates), it tells whether a task fails on precision or on decisions (a wrong
block, a wrong button, a missed keyframe).

The pipeline (`python -m cpjax.train`) generates train.episodes + train.val_episodes demos a
task, trains on the first train.episodes and validates on the rest: `validation.json`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec as P

from cpjax import geometry as geo
from cpjax.nets import policy
from cpjax.schema import Sample, action_parts, proprio_parts
from cpjax.sim.tasks import get_task
from cpjax.train import data, inputs
from cpjax.train.distributed import global_array, local_value, make_mesh

# Thresholds of the summary: translation within 5 mm, 1 cm and 2 cm (the sigmas of
# keypose_noise.py); rotation within 10 degrees, two of the 72 bins of 5 degrees an axis.
WITHIN_MM = (5, 10, 20)
ROT_WITHIN_DEG = 10.0


@functools.lru_cache(maxsize=None)
def _infer_fn(cfg):
    return jax.jit(lambda params, s, frames, glc: inputs.infer(params, s.obs, s.tokens, s.token_mask, cfg, frames, glc))


def predict(params, samples: Sample, cfg, batch: int = 64, mesh=None, frames=None, glc_params=None) -> policy.Inference:
    """The policy's Inference for every sample (host arrays [N, ...]), in batches of `batch`
    (rounded up to a multiple of the device count) split over the devices of `mesh`. A
    dual-stream variant reads each sample's clip from the frame table `frames`
    (`data.load_training`) and, for D-F, the frozen GLC `glc_params`."""
    mesh = make_mesh() if mesh is None else mesh
    rep, env = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    params = jax.tree.map(lambda x: global_array(local_value(x), rep), policy.for_inference(params))
    glc_params = None if glc_params is None else jax.tree.map(lambda x: global_array(local_value(x), rep), glc_params)
    n = int(samples.action.shape[0])
    b = -(-min(batch, max(n, 1)) // mesh.size) * mesh.size
    fn = _infer_fn(cfg)
    outs = []
    for lo in range(0, n, b):
        idx = np.minimum(np.arange(lo, lo + b), n - 1)  # the last batch repeats the last sample
        chunk = jax.tree.map(lambda x, i=idx: global_array(np.asarray(x)[i], env), samples)
        clips = None if frames is None else jax.tree.map(
            lambda x, i=idx: global_array(np.asarray(x)[np.asarray(samples.clip)[i]], env), frames)
        out = fn(params, chunk, clips, glc_params)
        outs.append(jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), out))
    return policy.Inference(*[np.concatenate(f)[:n] for f in zip(*outs)])


def rotation_error_deg(pred_quat: np.ndarray, true_quat: np.ndarray, symmetry: int) -> np.ndarray:
    """[N] degrees: the smallest angle between `pred_quat` turned about the world z by any
    multiple of 2 pi / symmetry and `true_quat` (both [N, 4], w x y z): a yaw the task cannot
    tell apart (Task.yaw_symmetry) is no error."""
    errs = []
    for k in range(symmetry):
        turn = geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), jnp.float32(2 * math.pi * k / symmetry))
        turned = jax.vmap(geo.quat_mul, in_axes=(None, 0))(turn, jnp.asarray(pred_quat, jnp.float32))
        errs.append(np.asarray(jax.vmap(geo.quat_angle)(turned, jnp.asarray(true_quat, jnp.float32))))
    return np.degrees(np.min(np.stack(errs), axis=0))


def demo_bounds(keyframe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) int [D] of the demos in samples of one task given their keyframe
    indices [N] (`data.load_samples` keeps whole demos in order, each starting at keyframe 0);
    ValueError if the samples do not start with a demo's keyframe 0."""
    starts = np.flatnonzero(keyframe == 0)
    if len(keyframe) and (len(starts) == 0 or starts[0] != 0):
        raise ValueError("samples must be whole demos in order, each starting at keyframe 0")
    return starts, np.append(starts[1:], len(keyframe))


def nearest_accepted(pred_point: np.ndarray, action: np.ndarray, keyframe: np.ndarray,
                     interchangeable=None) -> np.ndarray:
    """Index int [N]: for each sample the one of its demo's samples whose keypose is an
    accepted answer (`Task.interchangeable`; by default the sample itself) nearest to the
    predicted point. Samples are one task's demos in order (`demo_bounds`)."""
    out = np.arange(len(keyframe))
    if interchangeable is None:
        return out
    for lo, hi in zip(*demo_bounds(keyframe)):
        for i in range(lo, hi):
            cand = lo + np.asarray(interchangeable(int(keyframe[i]), int(hi - lo)), int)
            out[i] = cand[np.argmin(np.linalg.norm(action_parts(action[cand]).translation - pred_point[i], axis=-1))]
    return out


def summarise(pred: policy.Inference, samples: Sample, symmetry: int, demos: int,
              interchangeable=None) -> dict:
    """The error figures of one task's held-out samples (host arrays) as a JSON-able dict:
    overall, and by keyframe index (proprioception's last entry). Each prediction is scored
    against the nearest keypose `interchangeable` accepts (`Task.interchangeable`; default:
    the expert's own); `other_accepted` is the fraction where that was not the expert's."""
    k = np.asarray(proprio_parts(np.asarray(samples.obs.proprio)).keyframe[:, 0]).round().astype(int)
    p = action_parts(np.asarray(pred.action))
    chosen = nearest_accepted(p.translation, np.asarray(samples.action), k, interchangeable)
    other = chosen != np.arange(len(k))
    a = action_parts(np.asarray(samples.action)[chosen])
    trans = 1000.0 * np.linalg.norm(p.translation - a.translation, axis=-1)  # mm
    stage1 = 1000.0 * np.linalg.norm(pred.point1 - a.translation, axis=-1)
    rot = rotation_error_deg(p.quat, a.quat, symmetry)
    grip = (p.gripper_open[:, 0] > 0.5) == (a.gripper_open[:, 0] > 0.5)
    coll = (p.ignore_collision[:, 0] > 0.5) == (a.ignore_collision[:, 0] > 0.5)

    def figures(m):
        return {
            "samples": int(m.sum()),
            "translation_mm_median": round(float(np.median(trans[m])), 2),
            "translation_mm_p90": round(float(np.percentile(trans[m], 90)), 2),
            **{f"within_{w}mm": round(float(np.mean(trans[m] <= w)), 4) for w in WITHIN_MM},
            "stage1_mm_median": round(float(np.median(stage1[m])), 2),
            "rotation_deg_median": round(float(np.median(rot[m])), 2),
            "rotation_within_10deg": round(float(np.mean(rot[m] <= ROT_WITHIN_DEG)), 4),
            "gripper_accuracy": round(float(np.mean(grip[m])), 4),
            "collision_accuracy": round(float(np.mean(coll[m])), 4),
            "other_accepted": round(float(np.mean(other[m])), 4),
        }

    out = {"demos": demos, **figures(np.ones(len(k), bool))}
    out["per_keyframe"] = {int(i): figures(k == i) for i in np.unique(k)}
    return out


def validate(params, cfg, data_dir, tasks: tuple[str, ...], first: int, count: int, vocab: tuple[str, ...],
             mesh=None, verify: bool = True, glc_params=None) -> dict:
    """{task: summarise(...)} over each task's successful demos first..first+count-1 of the
    dataset in `data_dir` (checksums checked unless not `verify`), instructions tokenised with
    the policy's vocabulary `vocab`; glc_params: the frozen GLC of variants D-F. Raises
    data.DataError (too few demos, none successful, unreadable)."""
    samples, index, frames = data.load_training(data_dir, dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, tasks=",".join(tasks))), vocab, episodes=(first, first + count), verify=verify)
    pred = predict(params, samples, cfg, batch=cfg.train.batch, mesh=mesh, frames=frames, glc_params=glc_params)
    out = {}
    for t, name in enumerate(tasks):
        lo, hi = int(index.starts[t]), int(index.starts[t] + index.counts[t])
        out[name] = summarise(policy.Inference(pred.action[lo:hi], pred.point1[lo:hi]),
                              jax.tree.map(lambda x, lo=lo, hi=hi: x[lo:hi], samples), get_task(name).yaw_symmetry, count,
                              get_task(name).interchangeable)
    return out


def markdown_table(val: dict) -> str:
    """One row a task: the headline figures of `validate`."""
    header = ("| task (held-out keyframes) | translation mm, median / p90 | within 1 cm | stage 1 mm, median | "
              "rotation deg, median | rotation within 10 deg | gripper | collision |")
    lines = [header, "|---|---|---|---|---|---|---|---|"]
    for name, r in val.items():
        lines.append(f"| {name} ({r['samples']}) | {r['translation_mm_median']:.1f} / {r['translation_mm_p90']:.1f} | "
                     f"{100 * r['within_10mm']:.0f}% | {r['stage1_mm_median']:.1f} | {r['rotation_deg_median']:.1f} | "
                     f"{100 * r['rotation_within_10deg']:.0f}% | {100 * r['gripper_accuracy']:.0f}% | "
                     f"{100 * r['collision_accuracy']:.0f}% |")
    return "\n".join(lines)


__all__ = ["demo_bounds", "markdown_table", "nearest_accepted", "predict", "rotation_error_deg", "summarise", "validate"]
