"""Analysis: where slide_block's layout can be placed so that the executor reaches every push.

    python benchmarks/slide_block_reach.py [--out reach.json]
    python benchmarks/slide_block_reach.py --grid 3,3,2 --out /tmp/reach.json   # a CPU smoke run

For a grid of layout origins (the block) over the front of the table (15 x 21), 24 yaws and the four
variations, runs `slide_block.path_reachable` (the executor's IK, keypose after keypose from
home, on the expert's pushes) and prints a map: `#` where every yaw and variation
is reached, `+` where at least 95% are, `.` elsewhere. `slide_block.REGION` is chosen inside
the `#` area. CPU; pure JAX; writes JSON (the map and the fraction reached per origin).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import numpy as np  # noqa: E402

from cpjax.sim.tasks import get_task  # noqa: E402
from cpjax.sim.tasks import slide_block as sb  # noqa: E402


def reach_map(xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """bool [len(xs), len(ys), len(yaws), 4]: the executor reaches every keypose of the pushes."""
    world = get_task("slide_block_to_color_target").world()
    grid = np.meshgrid(xs, ys, yaws, np.arange(sb.LAYOUT.shape[0]), indexing="ij")
    origin = np.stack(grid[:2], -1).reshape(-1, 2).astype(np.float32)
    yaw, var = grid[2].reshape(-1).astype(np.float32), grid[3].reshape(-1).astype(np.int32)
    f = jax.jit(jax.vmap(lambda o, a, v: sb.path_reachable(world, o, a, v)))
    ok = [np.asarray(f(origin[i:i + chunk], yaw[i:i + chunk], var[i:i + chunk])) for i in range(0, len(yaw), chunk)]
    return np.concatenate(ok).reshape(grid[0].shape)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None, help="write the map as JSON here")
    p.add_argument("--grid", default="15,21,24", metavar="NX,NY,NYAW",
                   help="origins along x and y, and yaws (default 15,21,24; fewer: a smoke run)")
    args = p.parse_args(argv)
    try:
        nx, ny, nyaw = (int(v) for v in args.grid.split(","))
    except ValueError:
        p.error(f"--grid {args.grid!r}: expected three integers NX,NY,NYAW")
    xs, ys = np.linspace(0.0, 0.42, nx), np.linspace(-0.3, 0.3, ny)
    yaws = np.linspace(-math.pi, math.pi, nyaw, endpoint=False)
    t0 = time.time()
    ok = reach_map(xs, ys, yaws)
    frac = ok.mean(axis=(2, 3))
    print(f"reached (rows x from {xs[0]:.2f} to {xs[-1]:.2f} m, columns y from {ys[0]:.2f} to {ys[-1]:.2f} m; "
          f"{time.time() - t0:.0f} s):")
    for i, x in enumerate(xs):
        print(f"{x:5.2f} " + "".join("#" if f == 1.0 else "+" if f >= 0.95 else "." for f in frac[i]))
    (x0, x1), (y0, y1) = sb.REGION
    inside = ok[(xs >= x0 - 1e-6) & (xs <= x1 + 1e-6)][:, (ys >= y0 - 1e-6) & (ys <= y1 + 1e-6)]
    print(f"inside REGION {sb.REGION}: {inside.mean():.4f} of {inside.size} placements reached")
    if args.out:
        Path(args.out).write_text(json.dumps({"xs": xs.tolist(), "ys": ys.tolist(), "yaws": yaws.tolist(),
                                              "fraction_reached": frac.tolist(), "region": sb.REGION,
                                              "region_fraction": float(inside.mean())}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
