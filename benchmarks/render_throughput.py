"""Renderer throughput: samples/s of the point-cloud views, batched with vmap (issue 4).

  python benchmarks/render_throughput.py --out render_throughput.json            # GPU defaults
  python benchmarks/render_throughput.py --batches 2,4 --points 4096 --size 64 --out r.json   # CPU smoke

One sample = a fused cloud of --points points (4 cameras of sqrt(points / 4) pixels squared,
65,536 at 128x128 as the simulator's) rendered into the 3 static views, heatmaps-to-3D over the
3 static views and the dynamic view (G = size, 224^3 = 11M candidates, factorised), the 3
zoomed views around the found point and the dynamic perspective view, all 10-channel at
size x size. "full" times exactly that set in one jitted program; "full_with_fuse" adds fusing
the RGB-D cameras; each part is also timed alone. Target on one H100: >= 10,000 samples/s for
"full", with no [B, 224, 224, 224] tensor (XLA's compiled temporaries are reported per part).

Timing: jitted functions only, inputs already on the device, a warm-up (compile) call, then
the median of --reps calls, each ended by block_until_ready. Writes JSON (device name, peak
device memory where the backend reports it) after every measurement, so a run cut short keeps
what it measured.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cpjax  # noqa: E402,F401  (CPU XLA flags before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _timing import timed  # noqa: E402  (benchmarks/, the script's own folder)
from cpjax import geometry as geo  # noqa: E402
from cpjax import render as rd  # noqa: E402
from cpjax.render.heatmap import TOP_K  # noqa: E402
from cpjax.schema import CAMERA_NAMES  # noqa: E402
from cpjax.sim import scene  # noqa: E402

TARGET_SAMPLES_PER_S = 10_000


def _cameras(res: int):
    """K [4, 3, 3] and cam2world [4, 4, 4] of the simulator's four cameras (wrist: a fixed pose
    above the table, looking down)."""
    c2w = [geo.look_at(*scene.STATIC_CAMERAS[n][:2]) for n in CAMERA_NAMES[:3]]
    c2w.append(geo.look_at((0.25, 0.05, 1.2), (0.3, 0.0, 0.75), up=(1.0, 0.0, 0.0)))
    fovs = [scene.STATIC_CAMERAS[n][2] for n in CAMERA_NAMES[:3]] + [scene.WRIST_FOVY]
    return np.stack([geo.intrinsics(f, res, res) for f in fovs]), np.stack(c2w)


def _frames(key, res: int, K, c2w):
    """One sample's synthetic RGB-D: the table plane z = 0.752 seen by each camera, with random
    boxes of nearer depth standing in for objects, random colours, a few misses."""
    k1, k2, k3 = jax.random.split(key, 3)
    cols, rows = jnp.meshgrid(jnp.arange(res) + 0.5, jnp.arange(res) + 0.5)
    rays = jnp.stack([(cols - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                      (rows - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None], jnp.ones((4, res, res))], -1)
    d_world = jnp.einsum("cij,chwj->chwi", c2w[:, :3, :3], rays)  # z-depth 1 rays
    depth = (scene.TABLE_Z - c2w[:, 2, 3, None, None]) / jnp.minimum(d_world[..., 2], -1e-3)
    centres = jax.random.uniform(k1, (4, 6, 2), minval=0, maxval=res)
    box = jnp.any((jnp.abs(cols[None, None] - centres[..., 0, None, None]) < res / 14)
                  & (jnp.abs(rows[None, None] - centres[..., 1, None, None]) < res / 14), axis=1)
    depth = jnp.where(box, depth * 0.93, depth)
    depth = jnp.where(jax.random.uniform(k2, depth.shape) < 0.02, 0.0, jnp.clip(depth, 0.0, 5.0))
    rgb = jax.random.randint(k3, (4, res, res, 3), 0, 256).astype(jnp.uint8)
    return rgb, depth


def _heatmaps(key, cams, dcam, size):
    """Peaked heatmaps (Gaussians at a random point plus noise), what a trained model emits."""
    k1, k2, k3 = jax.random.split(key, 3)
    p = jax.random.uniform(k1, (3,), minval=-0.6, maxval=0.6).at[2].set(-0.5)
    hm = rd.heatmap_targets(cams, p) + 1e-4 * jax.random.uniform(k2, (3, size, size))
    hd = rd.heatmap_targets(dcam, p)[0] + 1e-4 * jax.random.uniform(k3, (size, size))
    return hm, hd


def _memory(fn, args):
    try:
        ma = fn.lower(*args).compile().memory_analysis()
        return {"temp_bytes": int(ma.temp_size_in_bytes), "argument_bytes": int(ma.argument_size_in_bytes),
                "output_bytes": int(ma.output_size_in_bytes)}
    except Exception as e:  # noqa: BLE001  (not every backend reports)
        return {"error": str(e).splitlines()[0][:200]}


def _peak():
    stats = jax.devices()[0].memory_stats()
    return None if not stats else stats.get("peak_bytes_in_use")


def build(size: int, res: int, fov: float, scale: float, radius: int, top_k: int):
    """The jitted, vmapped parts: name -> (function, which inputs it takes)."""
    K, c2w = (jnp.asarray(a) for a in _cameras(res))
    cams = rd.static_cameras(size)

    def fuse(rgb, depth, wrist):
        c = rd.to_cube(rd.fuse(rgb, depth, K, c2w.at[3].set(wrist)))
        return c

    def static(pts, rgb, valid):
        return rd.render_views(cams, pts, rgb, valid, radius=radius).images

    def search(hm, hd, wrist):
        return rd.heatmaps_to_point(cams, hm, rd.dynamic_camera(wrist, fov, size), hd, top_k=top_k)

    def zoomed(pts, rgb, valid, point):
        return rd.zoomed_views(cams, pts, rgb, valid, point, scale, radius=radius)[1].images

    def dynamic(pts, rgb, valid, wrist):
        return rd.dynamic_view(pts, rgb, valid, wrist, fov, size, radius=radius)[1].images

    def full(pts, rgb, valid, hm, hd, wrist):
        point, score = search(hm, hd, wrist)
        return static(pts, rgb, valid), zoomed(pts, rgb, valid, point), dynamic(pts, rgb, valid, wrist), point, score

    def full_with_fuse(frgb, depth, hm, hd, wrist):
        c = fuse(frgb, depth, wrist)
        return full(c.xyz, c.rgb, c.valid, hm, hd, wrist)

    parts = {"full": (full, ("pts", "rgb", "valid", "hm", "hd", "wrist")),
             "full_with_fuse": (full_with_fuse, ("frgb", "depth", "hm", "hd", "wrist")),
             "fuse": (fuse, ("frgb", "depth", "wrist")),
             "static_views": (static, ("pts", "rgb", "valid")),
             "heatmaps_to_point": (search, ("hm", "hd", "wrist")),
             "zoomed_views": (zoomed, ("pts", "rgb", "valid", "point")),
             "dynamic_view": (dynamic, ("pts", "rgb", "valid", "wrist"))}
    return {n: (jax.jit(jax.vmap(f)), keys) for n, (f, keys) in parts.items()}, (K, c2w, cams)


def inputs(batch: int, size: int, res: int, fov: float, consts, seed: int = 0):
    """Every part's inputs for `batch` samples, on the device."""
    K, c2w, cams = consts
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    frgb, depth = jax.jit(jax.vmap(lambda k: _frames(k, res, K, c2w)))(keys)
    wrist = jnp.broadcast_to(c2w[3], (batch, 4, 4))
    cloud = jax.jit(jax.vmap(lambda r, d: rd.to_cube(rd.fuse(r, d, K, c2w))))(frgb, depth)
    dcam = rd.dynamic_camera(c2w[3], fov, size)
    hm, hd = jax.jit(jax.vmap(lambda k: _heatmaps(k, cams, dcam, size)))(keys)
    point = jax.vmap(lambda p: p[jnp.argmax(jnp.sum(jnp.abs(p), -1) < 0.5)])(cloud.xyz)  # a valid-ish point
    return {"frgb": frgb, "depth": depth, "wrist": wrist, "pts": cloud.xyz, "rgb": cloud.rgb,
            "valid": cloud.valid, "hm": hm, "hd": hd, "point": point}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="render_throughput.json")
    p.add_argument("--batches", default="64,512", help="comma-separated batch sizes")
    p.add_argument("--points", type=int, default=65536, help="points a sample: 4 cameras of (points / 4) pixels")
    p.add_argument("--size", type=int, default=224, help="view size (and heatmap grid G)")
    p.add_argument("--fov", type=float, default=90.0)
    p.add_argument("--scale", type=float, default=4.0)
    p.add_argument("--radius", type=int, default=1)
    p.add_argument("--top-k", type=int, default=TOP_K, help="columns re-scored with the dynamic view")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--parts", default="full,full_with_fuse,fuse,static_views,heatmaps_to_point,zoomed_views,dynamic_view")
    args = p.parse_args(argv)
    res = int(round(np.sqrt(args.points / 4)))
    if 4 * res * res != args.points:
        p.error(f"--points must be 4 * r^2 (4 square cameras), got {args.points}")
    dev = jax.devices()[0]
    results = {"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__, "host": platform.node(),
               "config": {"points": args.points, "camera_res": res, "size": args.size, "fov": args.fov,
                          "scale": args.scale, "radius": args.radius, "top_k": args.top_k, "reps": args.reps,
                          "grid_candidates": args.size**3},
               "target_samples_per_s": TARGET_SAMPLES_PER_S, "batches": {}}

    def save():
        with open(args.out + ".tmp", "w") as f:
            json.dump(results, f, indent=1)
        os.replace(args.out + ".tmp", args.out)

    fns, consts = build(args.size, res, args.fov, args.scale, args.radius, args.top_k)
    for b in (int(x) for x in args.batches.split(",")):
        data = inputs(b, args.size, res, args.fov, consts)
        row = results["batches"].setdefault(str(b), {})
        for name in args.parts.split(","):
            fn, keys = fns[name]
            a = tuple(data[k] for k in keys)
            try:
                first, t = timed(fn, *a, reps=args.reps)
                row[name] = {"samples_per_s": b / t, "seconds": t, "compile_s": round(first - t, 2), **_memory(fn, a)}
            except Exception as e:  # noqa: BLE001  (report, keep measuring)
                row[name] = {"error": str(e).splitlines()[0][:300]}
            row["peak_bytes_in_use"] = _peak()
            print(b, name, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row[name].items()}, flush=True)
            save()
        if "full" in row and "samples_per_s" in row["full"]:
            cube = b * args.size**3 * 4
            row["full_temp_vs_cube_tensor"] = row["full"].get("temp_bytes", 0) / cube
        save()
    full = [r["full"]["samples_per_s"] for r in results["batches"].values() if "samples_per_s" in r.get("full", {})]
    results["summary"] = {"full_samples_per_s_max": max(full) if full else None,
                          "meets_target": bool(full) and max(full) >= TARGET_SAMPLES_PER_S}
    save()
    print(json.dumps(results["summary"]))


if __name__ == "__main__":
    main()
