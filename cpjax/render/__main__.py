"""Command line of the renderer: `python -m cpjax.render {show,keypoints,video}`.

  show --task T --seed S --out views.png     the 3 static views, the 3 zoomed views (x4 around
                                             the expert's first keyframe) and the dynamic
                                             view of a simulated scene, side by side: colour
                                             on top, depth below, the keyframe marked (+)
  keypoints --task T --seed S --out DIR      the geometrically consistent keypoints of the 3
                                             static views (render/keypoints.py), each drawn
                                             in its own colour in every view where it is
                                             valid: DIR/exact.png, DIR/noisy.png and
                                             DIR/keypoints.json (counts)
  video --task T --episodes N --out DIR      egocentric videos (train/videos.py) of N
                                             simulated demos (sim.record_all), the paper's
                                             appendix figure: one mp4 a demo, the raw wrist
                                             camera | the dynamic virtual camera at stage 1
                                             (whole cube) | stage 2 (zoomed cube) side by
                                             side, the end-effector marked (green +) in each
                                             frame where it is visible: DIR/<task>_<i>.mp4 and
                                             DIR/videos.json (frames, visibility, uv ranges)

Bad input (unknown task or preset, variation out of range, too few episodes, an output that
is not a .png, exists without --overwrite (video: or, with it, is not a directory of its
videos) or cannot be written, a size or fov out of range) prints one line and exits with
code 2, leaving nothing written. A last line of JSON reports what was drawn.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax import render as rd
from cpjax.errors import BadInput
from cpjax.progress import Progress
from cpjax.render.egocentric import EgoConfig
from cpjax.render.keypoints import KeypointConfig
from cpjax.render.keypoints import keypoints as find_keypoints
from cpjax.sim import generate, media, raycast
from cpjax.sim.rollout import sample_episode
from cpjax.sim.tasks import get_task
from cpjax.train.videos import shard_videos


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.render", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    def scene_command(name, help, out):  # one simulated scene drawn at one view size
        c = sub.add_parser(name, help=help)
        c.add_argument("--task", required=True)
        c.add_argument("--seed", type=cfgmod.integer, default=0)
        c.add_argument("--variation", type=cfgmod.integer, default=None, help="default: drawn from the seed")
        c.add_argument("--out", required=True, help=out)
        c.add_argument("--size", type=cfgmod.integer, default=224, help="view size in pixels (RVT-2: 224)")
        c.add_argument("--overwrite", action="store_true")
        return c

    s = scene_command("show", "draw the virtual views of one simulated scene", "a .png file")
    s.add_argument("--scale", type=cfgmod.number, default=4.0, help="stage-2 zoom (RVT-2: 4)")
    s.add_argument("--fov", type=cfgmod.number, default=90.0, help="dynamic view's field of view, degrees")
    k = scene_command("keypoints", "draw the geometrically consistent keypoints of one simulated scene",
                      "a directory (exact.png, noisy.png, keypoints.json)")
    k.add_argument("--num", type=cfgmod.integer, default=300, help="keypoints a scene (the paper: 300)")
    v = sub.add_parser("video", help="egocentric videos of simulated demos: wrist | stage 1 | stage 2")
    v.add_argument("--task", required=True)
    v.add_argument("--seed", type=cfgmod.integer, default=0)
    v.add_argument("--episodes", type=cfgmod.integer, default=1, help="demos, one video each")
    v.add_argument("--config", default="cpu_tiny", help="preset whose simulator records the demos")
    v.add_argument("--size", type=cfgmod.integer, default=128, help="each panel's size in pixels (the paper: 224)")
    v.add_argument("--fov", type=cfgmod.number, default=EgoConfig.fov, help="virtual camera's field of view, degrees")
    v.add_argument("--image-size", type=cfgmod.integer, default=None,
                   help="the simulated cameras' size in pixels; default: the preset's")
    v.add_argument("--out", required=True, help="a directory (<task>_<i>.mp4 a demo, videos.json)")
    v.add_argument("--overwrite", action="store_true")
    return p


def _colour_depth(depth, hit):
    """Depth [H, W] (camera units, any range) -> uint8 [H, W, 3], near bright; black background."""
    if hit.any():
        lo, hi = float(depth[hit].min()), float(depth[hit].max())
        x = np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    else:
        x = np.zeros_like(depth)
    img = cv2.applyColorMap((255 * (1.0 - x)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    return np.where(hit[..., None], img, 0).astype(np.uint8)


def cmd_show(args) -> int:
    task = get_task(args.task)
    cfgmod.check_scene(task, args.seed, args.variation)
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise BadInput(f"--out must name a .png file, got {str(out)!r}")
    if not 8 <= args.size <= 1024:
        raise BadInput(f"--size must be in 8..1024 pixels, got {args.size}")
    if not 0.0 < args.fov < 180.0:
        raise BadInput(f"--fov must be in (0, 180) degrees, got {args.fov}")
    cfgmod.check_flag("--scale", args.scale, cfgmod.POSITIVE)  # NaN and inf too
    cli.check_out(out, args.overwrite)
    world, st, variation = sample_episode(task, args.seed, args.variation)

    @jax.jit
    def draw(d, ep):
        fr = raycast.render(world, d, ep.geom_rgba)
        keyframes, _ = task.expert(world, d, ep)
        cloud = rd.fuse(fr.rgb, fr.depth, fr.K, fr.cam2world)
        pts = rd.normalise(cloud.xyz)
        target = rd.normalise(keyframes[0, :3])
        cams = rd.static_cameras(args.size)
        stat = rd.render_views(cams, pts, cloud.rgb, cloud.valid)
        zcams, zoomed = rd.zoomed_views(cams, pts, cloud.rgb, cloud.valid, target, args.scale)
        dcam, dyn = rd.dynamic_view(pts, cloud.rgb, cloud.valid, fr.cam2world[3], args.fov, args.size)
        images = jax.numpy.concatenate([stat.images, zoomed.images, dyn.images])
        marks = jax.numpy.concatenate([rd.project_point(c, target)[0] for c in (cams, zcams, dcam)])
        return images, marks, keyframes[0, :3], jax.numpy.mean(cloud.valid)

    images, marks, target, frac = jax.tree.map(np.asarray, draw(st.d, st.ep))
    names = [*rd.STATIC_VIEWS, *(f"{n} x{args.scale:g}" for n in rd.STATIC_VIEWS), "dynamic"]
    hit = images[..., 6] != rd.BG_DEPTH
    rgb = (np.clip(images[..., 3:6], 0.0, 1.0) * 255).round().astype(np.uint8)
    depth = np.stack([_colour_depth(images[i, ..., 6], hit[i]) for i in range(len(names))])
    for i, (u, v) in enumerate(marks):
        for img in (rgb[i], depth[i]):
            cv2.drawMarker(img, (int(round(u)), int(round(v))), (255, 0, 255), cv2.MARKER_CROSS,
                           max(6, args.size // 16), 1)
    sheet = np.concatenate([media.contact_sheet(rgb, names=names, scale=1),
                            media.contact_sheet(depth, names=[n + " depth" for n in names], scale=1)], axis=0)
    with io.atomic_file(out) as tmp:
        media.write_png(tmp, sheet)
    print(json.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation,
                      "instruction": task.instruction(variation), "views": names, "size": args.size,
                      "zoom_centre_world": [round(float(x), 4) for x in target],
                      "valid_point_fraction": round(float(frac), 4), "blank_views": [n for n, h in zip(names, hit) if not h.any()]}))
    return 0


def _keypoint_colours(m: int) -> np.ndarray:
    """[m, 3] uint8 RGB colours, far apart in hue, so one keypoint reads as one colour."""
    hsv = np.stack([(np.arange(m) * 47) % 180, np.full(m, 255), np.full(m, 255)], -1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def cmd_keypoints(args) -> int:
    task = get_task(args.task)
    cfgmod.check_scene(task, args.seed, args.variation)
    if not 8 <= args.size <= 1024:
        raise BadInput(f"--size must be in 8..1024 pixels, got {args.size}")
    if not 1 <= args.num <= 10_000:
        raise BadInput(f"--num must be in 1..10000 keypoints, got {args.num}")
    out = cli.check_out(args.out, args.overwrite)
    world, st, variation = sample_episode(task, args.seed, args.variation)
    cams = rd.static_cameras(args.size)
    modes = {m: KeypointConfig(num=args.num, mode=m) for m in ("exact", "noisy")}

    @jax.jit
    def draw(d, ep, key):
        fr = raycast.render(world, d, ep.geom_rgba)
        # The policy's stage-1 views (train.inputs.views without augmentation).
        cloud = rd.to_cube(rd.crop(rd.fuse(fr.rgb, fr.depth, fr.K, fr.cam2world, bounds=None)))
        views = rd.static_views(cloud.xyz, cloud.rgb, cloud.valid, args.size).images
        return views, {m: find_keypoints(key, views, cams, c) for m, c in modes.items()}

    views, found = jax.tree.map(np.asarray, draw(st.d, st.ep, jax.random.PRNGKey(args.seed)))
    rgb = (np.clip(views[..., 3:6], 0.0, 1.0) * 255).round().astype(np.uint8)
    colours = _keypoint_colours(args.num)
    report = {}
    with io.atomic_dir(out) as tmp:
        for mode, kp in found.items():
            sheet = rgb.copy()
            for v in range(sheet.shape[0]):
                for i in np.flatnonzero(kp.valid[v]):
                    u, r = kp.uv[v, i]
                    cv2.circle(sheet[v], (int(round(u)), int(round(r))), max(1, args.size // 100),
                               tuple(int(c) for c in colours[i]), -1)
            names = [f"{n} ({int(kp.valid[v].sum())} valid)" for v, n in enumerate(rd.STATIC_VIEWS)]
            media.write_png(tmp / f"{mode}.png", media.contact_sheet(sheet, names=names, scale=1))
            report[mode] = {"in_every_view": int(kp.count), "valid_per_view": [int(x) for x in kp.valid.sum(-1)]}
        io.write_text(tmp / "keypoints.json", io.dumps({"task": task.name, "seed": args.seed, "variation": variation,
                                                         "size": args.size, "num": args.num, **report}, indent=1))
    print(io.dumps({"out": str(out), "task": task.name, "seed": args.seed, "variation": variation, **report}))
    return 0


IMAGE_SIZE = cfgmod.Range(8, 1024, why="pixels a side of each simulated camera")
PANELS = ("wrist", "stage1", "stage2")  # left to right
VIDEO_SCALE = 2  # the mp4's pixels a panel pixel (even sizes, which mp4v needs)


def _check_video_dir(path, overwrite: bool) -> Path:
    """The video command's output directory: absent, or with --overwrite one it wrote (holds
    videos.json) or an empty one, and writable; BadInput otherwise."""
    out = cli.check_out(path, overwrite)
    if out.exists():
        if not out.is_dir():
            raise BadInput(f"output {str(out)!r} is a file; --overwrite replaces only a directory of videos")
        if any(out.iterdir()) and not (out / "videos.json").is_file():
            raise BadInput(f"output {str(out)!r} is not a directory of videos (no videos.json); "
                           "--overwrite replaces only those or an empty directory")
    return out


def _labelled(rgb, uv, visible, size: int) -> np.ndarray:
    """Frames uint8 [F, S, S, 3] with a green cross at the end-effector's pixel uv [F, 2]
    where visible [F]."""
    rgb = np.ascontiguousarray(rgb).copy()
    for f in np.flatnonzero(visible):
        cv2.drawMarker(rgb[f], (int(round(uv[f, 0])), int(round(uv[f, 1]))), (0, 255, 0), cv2.MARKER_CROSS,
                       max(5, size // 10), 1)
    return rgb


def _uv_range(uv, visible):
    """[[u_min, v_min], [u_max, v_max]] of the end-effector's pixel where visible; None if never."""
    if not visible.any():
        return None
    return [[round(float(x), 2) for x in uv[visible].min(0)], [round(float(x), 2) for x in uv[visible].max(0)]]


def cmd_video(args) -> int:
    task = get_task(args.task)
    cfgmod.check_scene(task, args.seed, None)
    cfgmod.check_flag("--episodes", args.episodes, cfgmod.EPISODES)
    sim = cfgmod.preset(args.config).sim
    if args.image_size is not None:
        cfgmod.check_flag("--image-size", args.image_size, IMAGE_SIZE)
        sim = dataclasses.replace(sim, scene=dataclasses.replace(sim.scene, image_size=args.image_size))
    sim = dataclasses.replace(sim, record_all=True)
    record_every = sim.control.record_every
    if record_every <= 0:
        raise BadInput(f"preset {args.config!r} records nothing along motions (sim.control.record_every = "
                       f"{record_every}); egocentric videos need motion frames")
    try:
        ego = EgoConfig(size=args.size, fov=args.fov)
    except ValueError as e:
        raise BadInput(str(e)) from None
    out = _check_video_dir(args.out, args.overwrite)
    fps = max(1, round(1.0 / (record_every * sim.scene.timestep)))  # real time
    bar, t0, videos = Progress(args.episodes, "video"), time.time(), []
    with io.atomic_dir(out) as tmp:
        for shard in generate.demo_shards(task, sim, args.episodes, seed=args.seed):
            v = shard_videos(shard, ego, record_every)
            for i in range(len(v["frames"])):
                n = int(v["frames"][i])
                views = {"wrist": (v["wrist_rgb"][i, :n], v["wrist_uv"][i, :n], v["wrist_visible"][i, :n]),
                         **{p: (v["rgb"][i, s, :n], v["uv"][i, s, :n], v["visible"][i, s, :n])
                            for s, p in enumerate(PANELS[1:])}}
                name = f"{task.name}_{int(v['episode'][i])}.mp4"
                if n:  # a demo without keyframes has no frames: no video
                    frames = np.concatenate([_labelled(*views[p], ego.size) for p in PANELS], axis=2)
                    media.write_mp4(tmp / name, frames, fps=fps, scale=VIDEO_SCALE)
                variation = int(v["variation"][i])
                videos.append({"file": name if n else None, "episode": int(v["episode"][i]), "variation": variation,
                               "instruction": task.instruction(variation), "expert_success": bool(v["success"][i]),
                               "frames": n, "visible_fraction": {p: round(float(views[p][2].mean()), 4) if n else 0.0
                                                                 for p in PANELS},
                               "uv_range": {p: _uv_range(views[p][1], views[p][2]) for p in PANELS}})
            bar.update(len(v["frames"]), task.name)
        io.write_text(tmp / "videos.json", io.dumps({
            "task": task.name, "seed": args.seed, "config": args.config, "episodes": args.episodes, "panels": PANELS,
            "size": ego.size, "scale": VIDEO_SCALE, "fps": fps, "image_size": sim.scene.image_size,
            "record_every": record_every, "ego": dataclasses.asdict(ego), "videos": videos}, indent=1))
    print(io.dumps({"out": str(out), "task": task.name, "seed": args.seed, "episodes": args.episodes,
                    "videos": sum(x["file"] is not None for x in videos), "frames": [x["frames"] for x in videos],
                    "fps": fps, "expert_success": sum(x["expert_success"] for x in videos) / len(videos),
                    "visible_fraction": {p: round(float(np.mean([x["visible_fraction"][p] for x in videos])), 4)
                                         for p in PANELS},
                    "seconds": round(time.time() - t0, 2)}))
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    return cli.run({"show": cmd_show, "keypoints": cmd_keypoints, "video": cmd_video}[args.cmd], args)


if __name__ == "__main__":
    sys.exit(main())
