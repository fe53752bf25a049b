"""Egocentric video datasets: every recorded motion frame of every demo rendered from the
dynamic virtual camera (`cpjax.render.egocentric`), both policy stages' cubes, labelled with
the end-effector's pixel, with the raw wrist camera's frames beside them for comparison.

One video per demo and stage (the paper: 18 tasks x 100 episodes x 2 stages = 3,600 videos).
Its frames are the demo's motion frames in time order (keyframe k's motion, T frames each,
then k + 1's); stage 2 zooms each frame's cube about the keyframe its motion heads to (the
expert's action, RVT-2's second-stage centre while training). A shard of the dataset (the
demos' format, `cpjax.sim.dataset`: manifest, checksums, atomic) holds, for E demos, F = K T
frames (padding after `frames` valid ones) and S = EgoConfig.size:

    rgb            uint8   [E, 2, F, S, S, 3]   stage 1 (whole cube), stage 2 (zoomed)
    depth          float32 [E, 2, F, S, S]      that stage's cube units; -1 where nothing is hit
    uv             float32 [E, 2, F, 2]         the end-effector's pixel (column, row)
    visible        bool    [E, 2, F]
    wrist_rgb      uint8   [E, F, S, S, 3]      the raw wrist camera resized to S
    wrist_depth    float32 [E, F, S, S]         stage-1 cube units, -1 where nothing is hit
    wrist_uv       float32 [E, F, 2]            constant: the hand carries the camera
    wrist_visible  bool    [E, F]
    frames         int32   [E]                  valid frames: n_keyframes x T
    keyframe       int32   [E, F]               the keyframe each frame's motion heads to
    ee_pos         float32 [E, F, 3]            the tool centre point, world metres
    virtual_cam2world float32 [E, F, 4, 4]      the virtual camera (OpenCV, world metres)
    episode, variation int32 [E], success bool [E]

`ensure_videos` makes the dataset from a demo dataset recorded with sim.record_all (generating
nothing else); `load_clips` reads it as training clips. Host I/O around one jitted function a
demo (`episode_video`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.errors import BadInput
from cpjax.render import egocentric as eg
from cpjax.sim import dataset

MOTION_FIELDS = ("motion_rgb", "motion_depth", "motion_intrinsics", "motion_cam2world", "ee_pos")
SOURCES = ("virtual", "wrist")


class VideoError(BadInput):
    """A video or demo dataset that cannot give the videos asked for."""


class EpisodeVideo(NamedTuple):
    virtual_cam2world: jax.Array  # [F, 4, 4]
    ego: eg.EgoFrame  # fields [2, F, ...]
    wrist: eg.EgoFrame  # fields [F, ...]


@functools.partial(jax.jit, static_argnames=("cfg", "record_every"))
def episode_video(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, ee_pos: jax.Array,
                  target: jax.Array, episode: jax.Array, cfg: eg.EgoConfig, record_every: int) -> EpisodeVideo:
    """One demo's videos. rgb uint8 [F, 4, H, W, 3], depth [F, 4, H, W] metres, intrinsics
    [F, 4, 3, 3], cam2world [F, 4, 4, 4] (the four cameras at every frame, in time order),
    ee_pos [F, 3] and target [F, 3] (world metres; the keyframe each frame heads to), episode
    int32 [] (the demo's index: its look offset, `egocentric.video_key`)."""
    wc = cam2world[:, eg.WRIST]
    vp = eg.virtual_poses(wc, record_every, cfg, eg.video_key(episode))
    frame = functools.partial(eg.ego_frames, cfg=cfg)
    ego = jax.lax.map(lambda a: frame(*a), (rgb, depth, intrinsics, cam2world, vp, ee_pos, target))  # [F, 2, ...]
    wrist = jax.vmap(functools.partial(eg.wrist_frame, cfg=cfg))(rgb[:, eg.WRIST], depth[:, eg.WRIST],
                                                                intrinsics[:, eg.WRIST], wc, ee_pos)
    return EpisodeVideo(vp, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), ego), wrist)


def shard_videos(demos: dict[str, np.ndarray], cfg: eg.EgoConfig, record_every: int) -> dict[str, np.ndarray]:
    """A demo shard recorded with sim.record_all -> the video shard of its episodes (module
    docstring's fields)."""
    missing = [k for k in MOTION_FIELDS if k not in demos]
    if missing:
        raise VideoError(f"demo shard has no {missing[0]!r}: egocentric videos need demos recorded with "
                         "sim.record_all=true (all four cameras along motions)")
    e, k, t = demos["motion_rgb"].shape[:3]
    flat = lambda a: a.reshape(e, k * t, *a.shape[3:])  # noqa: E731  [E, K, T, ...] -> [E, F, ...]
    target = np.repeat(demos["action"][:, :, None, :3], t, axis=2)
    out: dict[str, list] = {}
    for i in range(e):
        v = episode_video(flat(demos["motion_rgb"])[i], flat(demos["motion_depth"])[i],
                          flat(demos["motion_intrinsics"])[i], flat(demos["motion_cam2world"])[i],
                          flat(demos["ee_pos"])[i], flat(target)[i], np.int32(demos["episode"][i]), cfg, record_every)
        v = jax.device_get(v)
        row = {"rgb": v.ego.rgb, "depth": v.ego.depth, "uv": v.ego.uv, "visible": v.ego.visible,
               "wrist_rgb": v.wrist.rgb, "wrist_depth": v.wrist.depth, "wrist_uv": v.wrist.uv,
               "wrist_visible": v.wrist.visible, "virtual_cam2world": v.virtual_cam2world}
        for name, a in row.items():
            out.setdefault(name, []).append(np.asarray(a))
    arrays = {name: np.stack(a) for name, a in out.items()}
    frames = demos["n_keyframes"].astype(np.int32) * t
    valid = np.arange(k * t)[None] < frames[:, None]
    arrays["visible"] &= valid[:, None]
    arrays["wrist_visible"] &= valid
    arrays.update(frames=frames, keyframe=np.broadcast_to(np.repeat(np.arange(k, dtype=np.int32), t), (e, k * t)).copy(),
                  ee_pos=flat(demos["ee_pos"]).astype(np.float32), episode=demos["episode"].astype(np.int32),
                  variation=demos["variation"].astype(np.int32), success=demos["success"].astype(bool))
    return arrays


def _meta(demos_root: Path, cfg: eg.EgoConfig, record_every: int) -> dict:
    return {"ego": dataclasses.asdict(cfg), "record_every": record_every, "demos": str(demos_root)}


def ensure_videos(root: str | os.PathLike, demos_root: str | os.PathLike, tasks: tuple[str, ...], cfg: eg.EgoConfig,
                  record_every: int, progress=None) -> Path:
    """The video dataset at `root` for `tasks` of the demo dataset `demos_root` (recorded
    every `record_every` substeps: the virtual camera's lag is in substeps), rendered first if
    absent (atomically: a run stopped half-way leaves no dataset). An existing one must hold
    the tasks and have been rendered with this EgoConfig (VideoError otherwise).
    progress(task, episodes) is called after each shard. Impure (file I/O)."""
    path = Path(root)
    if (path / dataset.MANIFEST_NAME).exists():
        m = dataset.load_manifest(path)
        if m["meta"].get("ego") != json.loads(json.dumps(dataclasses.asdict(cfg))):
            raise VideoError(f"{path}: videos rendered with another egocentric config ({m['meta'].get('ego')}); "
                             "remove them or write elsewhere")
        absent = [t for t in tasks if t not in m["tasks"]]
        if absent:
            raise VideoError(f"{path}: no videos of task {absent[0]!r} (it holds {', '.join(sorted(m['tasks']))}); "
                             "remove it or write elsewhere")
        return path
    if record_every <= 0:
        raise VideoError(f"record_every must be > 0 substeps, got {record_every}")
    demo_meta = dataset.load_manifest(demos_root)["meta"]
    had = demo_meta.get("sim", {}).get("control", {}).get("record_every")  # ensure_demos records its sim
    if had is not None and had != record_every:
        raise VideoError(f"{demos_root}: demos recorded every {had} substeps, not {record_every}")
    with dataset.DatasetWriter(path, meta=_meta(Path(demos_root), cfg, record_every)) as w:
        for task in tasks:
            for _, _, shard in dataset.iter_shards(demos_root, task):
                w.add_shard(task, shard_videos(shard, cfg, record_every))
                if progress is not None:
                    progress(task, len(shard["success"]))
    return path


class Clips(NamedTuple):
    """Training clips, padded to F frames: video float16 [N, F, S, S, 4] (RGB in [0, 1], depth
    in cube units with -1 background; half precision halves what lives on the device: 600
    clips of 144 frames at 128 x 128 are 11 GB, and float16 holds k / 255 to 1e-3 and depth to
    5e-4 units, 0.25 mm), uv [N, F, 2], visible bool [N, F] (False on padding), lengths int32 [N]
    (valid frames), task int32 [N] (index into the tasks asked for), stage int32 [N] (0, 1)."""

    video: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    lengths: np.ndarray
    task: np.ndarray
    stage: np.ndarray


def load_clips(root: str | os.PathLike, tasks: tuple[str, ...], episodes: tuple[int, int], source: str = "virtual",
               size: int | None = None) -> Clips:
    """Demos episodes[0]..episodes[1]-1 of each task as clips: both stages' virtual videos
    (source "virtual", two clips a demo) or the raw wrist camera's (source "wrist", one).
    size: resize frames to size x size (colour bilinear, depth nearest; labels scaled), None
    keeps the videos' own. VideoError naming what is missing or too short."""
    if source not in SOURCES:
        raise VideoError(f"unknown clip source {source!r}; one of {', '.join(SOURCES)}")
    start, stop = episodes
    parts = []
    for t, task in enumerate(tasks):
        fields = ("rgb", "depth", "uv", "visible") if source == "virtual" else ("wrist_rgb", "wrist_depth", "wrist_uv",
                                                                            "wrist_visible")
        try:
            d = dataset.load_task(root, task, fields=fields + ("frames",))
        except dataset.DatasetError as e:
            raise VideoError(str(e)) from None
        n = len(d["frames"])
        if n < stop:
            raise VideoError(f"{root}: task {task!r} has {n} videos, demos {start}..{stop - 1} asked for")
        rgb, depth, uv, vis = (d[f][start:stop] for f in fields)
        if source == "wrist":
            rgb, depth, uv, vis = rgb[:, None], depth[:, None], uv[:, None], vis[:, None]
        ns = rgb.shape[1]
        video = np.concatenate([(rgb.astype(np.float32) / 255.0).astype(np.float16), depth[..., None].astype(np.float16)], -1)
        flat = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731  [E, stages, ...] -> [E stages, ...]
        parts.append((flat(video), flat(uv), flat(vis), np.repeat(d["frames"][start:stop], ns),
                      np.full(len(video) * ns, t, np.int32), np.tile(np.arange(ns, dtype=np.int32), len(video))))
    f = max(p[0].shape[1] for p in parts)
    pad = lambda a, fill: np.concatenate([a, np.full((a.shape[0], f - a.shape[1], *a.shape[2:]), fill, a.dtype)], 1)  # noqa: E731
    clips = Clips(np.concatenate([pad(p[0], 0.0) for p in parts]), np.concatenate([pad(p[1], 0.0) for p in parts]),
                  np.concatenate([pad(p[2], False) for p in parts]), *(np.concatenate([p[i] for p in parts]).astype(np.int32)
                                                                        for i in (3, 4, 5)))
    if size is not None and size != clips.video.shape[2]:
        clips = resize_clips(clips, size)
    return clips


def resize_clips(clips: Clips, size: int) -> Clips:
    """Clips at size x size: colour bilinear with antialiasing, depth nearest (no depth
    averaged with the background), uv scaled about pixel centres."""
    s = clips.video.shape[2]
    rgb = np.asarray(jax.image.resize(jnp.asarray(clips.video[..., :3], jnp.float32), (*clips.video.shape[:2], size, size, 3),
                                      "linear", antialias=True))
    idx = np.clip(((np.arange(size) + 0.5) * s / size).astype(np.int64), 0, s - 1)
    depth = clips.video[:, :, idx][:, :, :, idx, 3:]
    uv = (clips.uv + 0.5) * (size / s) - 0.5
    return clips._replace(video=np.concatenate([rgb.astype(np.float16), depth], -1), uv=uv.astype(np.float32))


__all__ = ["Clips", "EpisodeVideo", "MOTION_FIELDS", "SOURCES", "VideoError", "ensure_videos", "episode_video",
           "load_clips", "resize_clips", "shard_videos"]
