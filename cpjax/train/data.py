"""Training data: expert demos generated (and cached) on disk, flattened into keyframe samples
that live on the device, and task-uniform batches drawn inside the jitted step.

A sample is one keyframe of one demo: what the four cameras saw before it, proprioception, the
instruction's tokens and the expert's next keypose (`load_samples`); or, RVT-2's demo
augmentation, one frame recorded along the motion to a keyframe, labelled with that keyframe's
keypose (`load_motion_samples`, demos recorded with sim.record_all). Drawing batches on the
device from the train state's key keeps the whole step pure, so a resumed run draws the same
batches.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.errors import BadInput
from cpjax.nets import text
from cpjax.nets.dynamic import ClipFrames
from cpjax.render import egocentric as eg
from cpjax.schema import Observation, Sample
from cpjax.sim import dataset, generate
from cpjax.sim.tasks import get_task, vocabulary
from cpjax.train.gaze_presets import dynamic_spec

SAMPLE_FIELDS = Observation._fields + ("action",)  # the dataset fields a sample is built from
# ... and a motion sample (`load_motion_samples`, demos recorded with sim.record_all)
MOTION_SAMPLE_FIELDS = tuple("motion_" + f for f in Observation._fields) + ("action",)


class DataError(BadInput):
    """A dataset that is missing, corrupt or does not hold what the config asks for."""


class TaskIndex(NamedTuple):
    """Where each task's samples sit: samples[starts[t] : starts[t] + counts[t]]."""

    starts: jax.Array  # int32 [T]
    counts: jax.Array  # int32 [T]


@functools.lru_cache(maxsize=None)
def _simulator_fingerprint() -> str:
    """sha256 of the simulator's source (every cpjax/sim .py file: scenes, tasks, experts,
    executor, cameras; and cpjax/geometry.py, which they share) and MuJoCo's version: what
    else decides the demos."""
    import mujoco

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(mujoco.__version__.encode())
    for f in sorted(root.glob("sim/**/*.py")) + [root / "geometry.py"]:
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def demo_key(tasks: tuple[str, ...], episodes: int, seed: int, sim) -> str:
    """A short hash naming the demos of this (tasks, count, seed, simulator config), and of the
    simulator's code, so a change to a task's scene or expert makes new demos."""
    blob = json.dumps({"tasks": list(tasks), "episodes": episodes, "seed": seed, "sim": dataclasses.asdict(sim),
                       "code": _simulator_fingerprint()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def ensure_demos(root: str | os.PathLike, tasks: tuple[str, ...], episodes: int, seed: int, sim, progress=None) -> Path:
    """The dataset directory for these demos, generating it first if it does not exist.

    Task i's episodes use seed `seed + 1000 * i`, as `python -m cpjax.sim generate` does, so the
    same tasks give the same demos either way. Impure (simulation and file I/O).
    """
    path = Path(root)
    if (path / dataset.MANIFEST_NAME).exists():
        return path
    meta = {"tasks": list(tasks), "episodes": episodes, "seed": seed, "sim": dataclasses.asdict(sim),
            "vocabulary": list(vocabulary())}
    with dataset.DatasetWriter(path, meta=json.loads(json.dumps(meta, default=str))) as w:
        objs = [get_task(name) for name in tasks]
        # The tasks' programs compile side by side (on the CPU a group at a time).
        pairs = (pair for group in generate.demo_program_groups(objs, sim, episodes) for pair in group)
        for i, (task, fn) in enumerate(pairs):
            for shard in generate.demo_shards(task, sim, episodes, seed=seed + 1000 * i, fn=fn):
                w.add_shard(task.name, shard)
                if progress is not None:
                    progress(task.name, len(shard["success"]))
    return path


def demo_success(root: str | os.PathLike, tasks: tuple[str, ...]) -> dict[str, float]:
    """{task: the fraction of its demos whose expert succeeded}, from the shards' `success`
    field alone (no checksums: `load_samples` verifies every shard before training). Raises
    DataError naming the dataset, task or shard it cannot read."""
    out = {}
    for name in tasks:
        try:
            success = dataset.load_task(root, name, verify=False, fields=("success",))["success"]
        except dataset.DatasetError as e:
            raise DataError(str(e)) from None
        out[name] = float(np.mean(success)) if len(success) else 0.0
    return out


def load_samples(root: str | os.PathLike, tasks: tuple[str, ...], text_len: int, text_vocab: int,
                 vocab: tuple[str, ...], successful_only: bool = True, episodes: tuple[int, int] | None = None,
                 verify: bool = True) -> tuple[Sample, TaskIndex]:
    """Every keyframe of every (successful) demo of `tasks`, as host arrays, grouped by task;
    instructions tokenised with the word list `vocab` (`sim.tasks.vocabulary()`, or a
    checkpoint's own).

    episodes: (start, stop) takes each task's demos start..stop-1 (the pipeline trains on the
    first train.episodes and validates on the next train.val_episodes); None takes them all.
    verify: check every shard's sha256 (False only for shards this process has just verified).
    Padding keyframes (index >= the demo's keyframe count) are dropped. Raises DataError naming
    the dataset, task or shard when something is missing, fails its checksum or holds fewer
    demos than `episodes` asks for.
    """
    return _load(root, tasks, text_len, text_vocab, vocab, successful_only, episodes, verify, every=None)


def load_motion_samples(root: str | os.PathLike, tasks: tuple[str, ...], text_len: int, text_vocab: int,
                        vocab: tuple[str, ...], successful_only: bool = True, episodes: tuple[int, int] | None = None,
                        verify: bool = True, every: int = 1) -> tuple[Sample, TaskIndex]:
    """Every frame recorded along the motions of every (successful) demo of `tasks` (demos
    generated with sim.record_all), as host arrays grouped by task: RVT-2's and PerAct's demo
    augmentation. A frame recorded along motion k, the executed motion towards keyframe k, is
    labelled with keyframe k's action; its observation is the motion_* fields' (all four
    cameras, proprioception with the keyframe index k as recorded). Instructions are tokenised
    as `load_samples` does.

    Within a task the samples run demo by demo, keyframe by keyframe, frame by frame in time
    order. every: keep frames 0, every, 2 * every, ... of each motion (>= 1). episodes, verify
    and the dropped padding keyframes (with their motions) as in `load_samples`. Raises
    DataError naming the dataset, task or shard as `load_samples` does, and when the demos
    hold no motion frames (generated without sim.record_all=true).
    """
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise DataError(f"{root}: every={every!r} must be a whole number of frames >= 1")
    return _load(root, tasks, text_len, text_vocab, vocab, successful_only, episodes, verify, every=int(every))


def _load(root, tasks, text_len, text_vocab, vocab, successful_only, episodes, verify,
          every: int | None) -> tuple[Sample, TaskIndex]:
    """`load_samples` (every None: the observations before keyframes) and `load_motion_samples`
    (every n: every n-th frame along each motion, from `MOTION_SAMPLE_FIELDS`)."""
    motion = every is not None
    pre = "motion_" if motion else ""  # the observation's fields are the dataset's pre + name
    wanted = (MOTION_SAMPLE_FIELDS if motion else SAMPLE_FIELDS) + ("n_keyframes", "instruction", "success")
    if episodes is not None and not 0 <= episodes[0] < episodes[1]:
        raise DataError(f"{root}: demos {episodes[0]}..{episodes[1] - 1} is not a range of demos")
    try:
        manifest = dataset.load_manifest(root)
    except dataset.DatasetError as e:
        raise DataError(str(e)) from None
    parts, starts, counts = [], [], []
    n = 0
    for t, name in enumerate(tasks):
        entry = manifest["tasks"].get(name, {})  # a missing task: load_task names it
        listed = entry.get("fields", {})
        if listed and motion and "motion_rgb" not in listed:
            raise DataError(f"{root}: the demos of {name!r} hold no motion frames (no 'motion_rgb'): "
                            "generate them with sim.record_all=true")
        missing = [f for f in wanted if f not in listed]
        if listed and missing:
            raise DataError(f"{root}: the demos of {name!r} lack the fields {', '.join(missing)}")
        held = entry.get("episodes", 0)
        if listed and episodes is not None and held < episodes[1]:  # refused before reading any shard
            lo, hi = episodes
            raise DataError(f"{root}: {name!r} has {held} demos, fewer than the {hi} asked for (demos {lo}..{hi - 1})")
        # Only what a sample holds: the other images (wrist or motion videos, or the
        # keyframes' for motion samples) stay on disk (still checksummed).
        d = _read_task(root, name, wanted, verify, episodes)
        k = d["action"].shape[1]
        keep = np.arange(k)[None, :] < d["n_keyframes"][:, None]  # [E, K]
        if successful_only:
            keep &= d["success"][:, None]
        for f in ("action", pre + "proprio", pre + "depth", pre + "intrinsics", pre + "cam2world"):
            if not np.all(np.isfinite(d[f][keep] if f in ("action", pre + "proprio") else d[f])):
                raise DataError(f"{root}: the demos of {name!r} hold non-finite values in {f!r}")
        ep, kf = np.nonzero(keep)
        if len(ep) == 0:
            raise DataError(f"{root}: no successful demo of {name!r} to learn from")
        try:
            tok, mask = text.tokenize([str(s) for s in d["instruction"]], text_len, text_vocab, vocab)
        except ValueError as e:
            raise DataError(f"{root}: {name}: {e}") from None
        at = (ep, kf)  # each sample's observation in the fields [E, K, ...] (motion: [E, K, T, ...])
        if motion:  # each kept motion's frames 0, every, 2 * every, ...: demo and keyframe repeated
            frames = np.arange(0, d["motion_rgb"].shape[2], every)
            at = (np.repeat(ep, len(frames)), np.repeat(kf, len(frames)), np.tile(frames, len(ep)))
            ep, kf = at[:2]
        obs = Observation(rgb=d[pre + "rgb"][at], depth=d[pre + "depth"][at], intrinsics=d[pre + "intrinsics"][at],
                          cam2world=d[pre + "cam2world"][at], proprio=d[pre + "proprio"][at].astype(np.float32))
        parts.append(Sample(obs, action=d["action"][ep, kf].astype(np.float32), tokens=tok[ep], token_mask=mask[ep],
                            task=np.full(len(ep), t, np.int32)))
        starts.append(n)
        counts.append(len(ep))
        n += len(ep)
    samples = jax.tree.map(lambda *f: np.concatenate(f), *parts)
    return samples, TaskIndex(np.asarray(starts, np.int32), np.asarray(counts, np.int32))


CLIP_FIELDS = ("rgb", "depth", "intrinsics", "cam2world", "motion_rgb", "motion_depth", "motion_intrinsics",
               "motion_cam2world", "n_keyframes", "success", "episode")


@functools.partial(jax.jit, static_argnames=("record_every", "ego"))
def _virtual(wrist_c2w, episode, record_every: int, ego):
    return eg.virtual_poses(wrist_c2w, record_every, ego, eg.video_key(episode))


def load_clip_frames(root: str | os.PathLike, tasks: tuple[str, ...], length: int, ego, record_every: int,
                     successful_only: bool = True, episodes: tuple[int, int] | None = None,
                     verify: bool = True) -> tuple[ClipFrames, np.ndarray]:
    """The dynamic clips of `load_samples`' samples (same arguments, same order), for the
    dual-stream variants: (a frame table, ClipFrames with a leading [F]; each sample's clip,
    int [N, length] rows of it).

    A demo's frames run as the policy saw them: the first keyframe's observation, then every
    frame recorded along motions 0, 1, ... (demos made with sim.record_all), so the instant
    before keyframe k is the last frame of motion k - 1. The clip of the observation before
    keyframe k is the `length` frames up to that instant, oldest first, the first observation
    repeated where there are fewer (keyframe 0's clip is its observation `length` times): what
    the evaluation's ring buffer holds at the same point. The virtual camera's poses follow
    the wrist along that whole sequence (`render.egocentric.virtual_poses`, starting at the
    first observation, turned by the demo's look offset `video_key(episode)`), with `ego` the
    pretraining videos' camera; the table holds the cameras' pixels at ego.stride
    (`render.egocentric.subsample_cameras`), what the dynamic view draws. Raises DataError as
    `load_samples` does, and when the demos hold no motion frames."""
    if episodes is not None and not 0 <= episodes[0] < episodes[1]:
        raise DataError(f"{root}: demos {episodes[0]}..{episodes[1] - 1} is not a range of demos")
    tables, clips, base = [], [], 0
    for name in tasks:
        try:
            listed = dataset.load_manifest(root)["tasks"].get(name, {}).get("fields", {})
        except dataset.DatasetError as e:
            raise DataError(str(e)) from None
        if listed and "motion_rgb" not in listed:
            raise DataError(f"{root}: the demos of {name!r} hold no motion frames (no 'motion_rgb'): the "
                            "dynamic-view stream's clips need demos made with sim.record_all=true")
        d = _read_task(root, name, CLIP_FIELDS, verify, episodes)
        t = d["motion_rgb"].shape[2]
        for e in range(len(d["success"])):
            n = int(d["n_keyframes"][e])
            if (successful_only and not d["success"][e]) or n == 0:
                continue
            # The first observation, then motions 0 .. n - 2 (the last motion's frames end the
            # demo: no observation reads them).
            m = max(n - 1, 0)
            f = {k: np.concatenate([d[k][e, :1], d["motion_" + k][e, :m].reshape(-1, *d[k].shape[2:])])
                 for k in ("rgb", "depth", "intrinsics", "cam2world")}
            virtual = np.asarray(_virtual(f["cam2world"][:, eg.WRIST].astype(np.float32), np.int32(d["episode"][e]),
                                          record_every, ego))
            rgb, depth, k = eg.subsample_cameras(f["rgb"], f["depth"].astype(np.float32), f["intrinsics"], ego.stride)
            tables.append(ClipFrames(np.ascontiguousarray(rgb), np.ascontiguousarray(depth), np.asarray(k, np.float32),
                                     f["cam2world"].astype(np.float32), virtual))
            last = np.arange(n) * t  # each keyframe's instant in the demo's frames
            clips.append(base + np.maximum(last[:, None] - np.arange(length - 1, -1, -1)[None], 0))
            base += len(virtual)
    if not tables:
        raise DataError(f"{root}: no successful demo of {', '.join(tasks)} to take clips from")
    table = jax.tree.map(lambda *a: np.concatenate(a), *tables)
    return table, np.concatenate(clips).astype(np.int32)


def load_training(root: str | os.PathLike, cfg, vocab: tuple[str, ...], episodes: tuple[int, int] | None = None,
                  verify: bool = True) -> tuple[Sample, TaskIndex, ClipFrames | None]:
    """What a config trains or validates on: `load_samples` of cfg.train's tasks (demos
    `episodes`) and, for a dual-stream variant, their clips' frame table (`load_clip_frames`,
    each sample's rows in Sample.clip; None for the others)."""
    tasks = cfg.train.task_list
    samples, index = load_samples(root, tasks, cfg.net.text_len, cfg.net.text_vocab, vocab, episodes=episodes,
                                  verify=verify)
    spec = dynamic_spec(cfg)
    if spec is None:
        return samples, index, None
    frames, clip = load_clip_frames(root, tasks, spec.glc.frames, spec.ego, cfg.sim.control.record_every,
                                    episodes=episodes, verify=False)  # load_samples has just verified the shards
    if len(clip) != len(samples.action):  # the two walk the same demos in the same order
        raise DataError(f"{root}: {len(clip)} clips for {len(samples.action)} samples")
    return samples._replace(clip=clip), index, frames


def _read_task(root, name: str, fields, verify: bool, episodes: tuple[int, int] | None) -> dict:
    """`fields` of task `name`'s demos (demos episodes[0]..episodes[1]-1; None: all), DataError
    naming what cannot be read."""
    try:
        d = dataset.load_task(root, name, verify=verify, fields=fields)
    except dataset.DatasetError as e:
        raise DataError(str(e)) from None
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"{root}: cannot read the demos of {name!r} ({e})") from None
    return d if episodes is None else {k: v[episodes[0]:episodes[1]] for k, v in d.items()}


def draw(key: jax.Array, index: TaskIndex, batch: int) -> jax.Array:
    """Sample indices int32 [batch]: a task uniformly, then one of its samples uniformly."""
    k_task, k_item = jax.random.split(key)
    t = jax.random.randint(k_task, (batch,), 0, index.counts.shape[0])
    u = jax.random.uniform(k_item, (batch,))
    return index.starts[t] + jnp.minimum((u * index.counts[t]).astype(jnp.int32), index.counts[t] - 1)


def gather(samples: Sample, idx: jax.Array) -> Sample:
    """samples[idx] on every field."""
    return jax.tree.map(lambda x: x[idx], samples)
