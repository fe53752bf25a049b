"""Command line of the renderer: `python -m cpjax.render {show,keypoints}`.

  show --task T --seed S --out views.png     the 3 static views, the 3 zoomed views (x4 around
                                             the expert's first keyframe) and the dynamic
                                             view of a simulated scene, side by side: colour
                                             on top, depth below, the keyframe marked (+)
  keypoints --task T --seed S --out DIR      the geometrically consistent keypoints of the 3
                                             static views (render/keypoints.py), each drawn
                                             in its own colour in every view where it is
                                             valid: DIR/exact.png, DIR/noisy.png and
                                             DIR/keypoints.json (counts)

Bad input (unknown task, variation out of range, an output that is not a .png, exists without
--overwrite or cannot be written, a size or fov out of range) prints one line and exits with
code 2, leaving nothing written. A last line of JSON reports what was drawn.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import jax
import numpy as np

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax import render as rd
from cpjax.errors import BadInput
from cpjax.render.keypoints import KeypointConfig
from cpjax.render.keypoints import keypoints as find_keypoints
from cpjax.sim import media, raycast
from cpjax.sim.rollout import sample_episode
from cpjax.sim.tasks import get_task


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


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    return cli.run({"show": cmd_show, "keypoints": cmd_keypoints}[args.cmd], args)


if __name__ == "__main__":
    sys.exit(main())
