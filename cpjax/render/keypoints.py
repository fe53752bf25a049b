"""Geometrically consistent keypoints of a view set, the 3D supervision of L_cgc.

The paper (Section 3.2, "3D Supervision Generation") asks VGGT for the depth, confidence and
cameras of the N static views, unprojects them to world points, keeps view 1's points that are
co-visible in every other view, applies non-maximum suppression, keeps the M most confident
(M = 300) and tracks them into the other views. **Departure:** VGGT's 1.2B weights cannot be
downloaded here, so the renderer's exact geometry stands in for its estimates: every drawn
pixel of a virtual view knows its depth (the z-buffer winner's, channel 6 of `views.py`) and
the cameras are known exactly (`cameras.py`). Only the depth channel and the cameras are read,
the information VGGT estimates; the xyz channels are left alone (the tests check against them).
A `noisy` mode perturbs that depth and the cameras the way a learned estimator errs, so that
L_cgc can be studied with imperfect supervision. Pipeline, for one sample (vmap for a batch):

1. depth D_j [S, S] of every view (noisy mode: plus a smooth error field; cameras C_j perturbed
   for j >= 1, view 0 being the reference frame, as VGGT's first camera is);
2. every drawn pixel of view 0 is unprojected at its pixel centre with its depth: a point P;
3. P is co-visible in view j when it projects inside view j (`cameras.visible`) and its depth
   there agrees with D_j at the nearest pixel (round-half-up, the z-buffer's own rule) within
   `depth_tol` pixel footprints (below);
4. candidates: drawn view-0 pixels co-visible in every other view (`require_all`, the paper)
   or in at least one;
5. a score: a uniform random number from `key` plus 1 on interior pixels (the four neighbours
   drawn, with depths within the tolerance), our stand-in for VGGT's confidence, which is low
   at depth discontinuities; edge pixels only fill in after the interior ones;
6. grid NMS in view 0's pixels (below), then the M best-scoring survivors;
7. each keypoint's pixel in view j is its projection by C_j; valid[j, i] = co-visible in j.

**Tolerance.** P sits at view 0's pixel centre with the depth of that pixel's winner w, a
cloud point at most (1.5, 0.5) px away (the plus-shaped splat of zbuffer.py, radius 1). w's own
splat covers its nearest pixel in every view, so with exact geometry the winner there is on
w's surface or in front of it. On the surface the winner can be a neighbour ~2 px away along
the depth gradient (its centre pixel one kernel step off, sub-pixel offsets of 0.5), so a
surface inclined by theta to the view leaves a depth gap of about 2 tan(theta) px. A plane
facing the cube's (1, 1, 1) corner, seen at 54.7 degrees by each static view (tan = 1.41),
needs about 3 px, the default: 3 pixel footprints, 3 / focal camera units = 6 / (S * scale)
cube units. At S = 224 that is 0.0268 cube units = 13.4 mm for stage 1 and 3.3 mm for the x4
zoomed views; at S = 64, 0.094 cube units = 47 mm. (Measured on such planes of 2,000 to 60,000
points at S = 64 and 224: gaps of at most 0.6 px inside, 2.5 px at the border; a plane with
normal (1, 1, 3), 72.5 degrees from the front and right views, reaches 5 to 7 px, so grazing
surfaces lose part of their pixels.) An occluder closer than the tolerance in depth is not seen
as one; an accepted pixel's winner is then within sqrt(tol^2 + 5) px of P in 3D (16.7 mm at
S = 224, stage 1), below zeta = 0.1 cube units (5 cm) for a loss reading cube-frame points.

**NMS.** Greedy NMS over S^2 candidates is sequential. Grid NMS: view 0 is cut into cells of
c x c pixels (c = `nms_cell`, default r // 2 for the radius r = `nms_radius`); each cell keeps
its best-scoring candidate; two cell winners conflict when closer than r (pixel centres,
Euclidean), which only cells up to ceil((r - 1) / c) apart can be. Greedy NMS over the cell
winners is resolved in rounds: a winner is kept once every higher-ranked conflicting winner is
removed, removed once a conflicting winner is kept (ties broken by cell index), at most
`nms_rounds` rounds (random scores settle in about 5), undecided winners dropped after the
last. No two keypoints are closer than r in view 0; c = 1 is exact greedy NMS (tested against
NumPy). On random maps c = r // 2 keeps 85-97% of greedy's survivors, c = r 70-80%.

**Noisy mode** (all magnitudes are OUR ASSUMPTIONS, config values: neither this repository nor
the paper's text gives VGGT's error figures, and VGGT was never run on orthographic views):
- depth: D_j + depth_noise * F_j on drawn pixels, F_j a smooth field (a [cells, cells] grid of
  N(0, 1), bilinearly upsampled to S x S, normalised to unit RMS over the image), in camera
  units: for the static and zoomed views one camera unit is the view box's half-depth, so the
  default 0.02 is 2% of it, 1 cm at stage 1 and 2.5 mm in the x4 zoomed views;
- pose of every view but 0: a rotation about the view box's centre by an axis-angle vector
  with i.i.d. N(0, s^2 / 3) components (RMS angle s = rot_noise_deg, default 1 degree), and a
  camera-frame shift with RMS length trans_noise camera units (default 0.01).
Validity is decided with the noisy geometry, and the points and tracked pixels are the noisy
ones, as VGGT's would be. A view-0 depth error is a lateral error in the orthogonal views, the
largest share of the tracked pixels' error; the co-visibility test rejects the largest errors,
so the kept points err less than depth_noise once it nears the tolerance.

**Scenes.** The three axis-aligned views see horizontal surfaces (the table) edge-on from the
front and right, vertical ones edge-on from the top, so points co-visible in all three views
lie mostly on curved or inclined surfaces and on edges: a table-top scene may fill far fewer
than M keypoints. `require_all=False` keeps points co-visible in view 0 and one other view,
with `valid` saying which; L_cgc's pair (p, p + 1) uses the keypoints valid in both.

Cameras: orthographic sets (the static views and their zoomed versions); a perspective camera
gets a footprint of depth / focal by the same formulas, untested.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpjax import geometry as geo
from cpjax.render import cameras as camlib
from cpjax.render import zbuffer

MODES = ("exact", "noisy")
DEPTH_CHANNEL = 6  # views.CHANNELS.index("depth")


@dataclasses.dataclass(frozen=True)
class KeypointConfig:
    """Static settings of `keypoints` (hashable: pass as a static argument).

    num: M, keypoints a sample (the paper's 300).
    nms_radius: int pixels of view 0; no two keypoints are closer.
    nms_cell: the grid NMS's cell side, pixels (0: max(1, nms_radius // 2); 1: exact greedy).
    nms_rounds: the grid NMS's rounds at most.
    depth_tol: co-visibility depth tolerance, in pixel footprints of the view tested.
    require_all: candidates co-visible in every other view (the paper), else in at least one.
    mode: "exact" (the renderer's geometry) or "noisy" (perturbed as below).
    depth_noise: RMS depth error, camera units (noisy mode).
    depth_noise_cells: cells a side of the depth error field's grid.
    rot_noise_deg: RMS rotation error of views 1.., degrees, about each view box's centre.
    trans_noise: RMS length of the camera-frame shift of views 1.., camera units.
    """

    num: int = 300
    nms_radius: int = 4
    nms_cell: int = 0
    nms_rounds: int = 32
    depth_tol: float = 3.0
    require_all: bool = True
    mode: str = "exact"
    depth_noise: float = 0.02
    depth_noise_cells: int = 8
    rot_noise_deg: float = 1.0
    trans_noise: float = 0.01

    def __post_init__(self):
        def count(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"KeypointConfig.{name} must be an int >= {lo}, got {v!r}")

        def nonneg(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"KeypointConfig.{name} must be a finite number >= 0, got {v!r}")

        count("num", 1)
        count("nms_radius", 1)
        count("nms_cell", 0)
        count("nms_rounds", 1)
        count("depth_noise_cells", 2)
        for name in ("depth_tol", "depth_noise", "rot_noise_deg", "trans_noise"):
            nonneg(name)
        if self.mode not in MODES:
            raise ValueError(f"KeypointConfig.mode must be one of {MODES}, got {self.mode!r}")
        if not isinstance(self.require_all, bool):
            raise TypeError(f"KeypointConfig.require_all must be a bool, got {self.require_all!r}")


class Keypoints(NamedTuple):
    """M keypoints of a set of N views, best first (valid ones first).

    points: float32 [M, 3] cube frame (noisy mode: the estimate). uv: float32 [N, M, 2] pixel
    (column, row) of each keypoint in each view, its projection. valid: bool [N, M], keypoint
    i chosen and co-visible in view j. count: int32 [], keypoints valid in every view.
    Unfilled slots (fewer than M candidates) hold the view box's centre and its projections,
    valid False: finite, never NaN.
    """

    points: jax.Array
    uv: jax.Array
    valid: jax.Array
    count: jax.Array


def nms_cell(cfg: KeypointConfig) -> int:
    """The grid NMS's cell side in pixels: cfg.nms_cell, or max(1, nms_radius // 2) for 0."""
    return cfg.nms_cell or max(1, cfg.nms_radius // 2)


def footprint(cam: camlib.VirtualCamera, depth: jax.Array) -> jax.Array:
    """Size of one pixel (...) in camera units at `depth` (...) for one camera: 1 / focal for
    an orthographic camera (the smaller focal, so the larger footprint), depth / focal for a
    perspective one."""
    f = jnp.minimum(cam.focal[0], cam.focal[1])
    return jnp.where(cam.perspective > 0.5, jnp.abs(depth), 1.0) / f


def box_centre(cam: camlib.VirtualCamera) -> jax.Array:
    """Cube point [3] at the image centre, half-way between near and far (one camera): the
    centre of an orthographic view's box (the origin for the static views, the zoom point for
    the zoomed ones)."""
    return camlib.unproject(cam, cam.centre, 0.5 * (cam.near + cam.far))


def _rotvec_to_mat(w: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] of an axis-angle vector [3] (radians); exactly I at w = 0."""
    return geo.quat_to_mat(geo.axis_angle_to_quat(w, geo.safe_norm(w)))


def perturb_cameras(key: jax.Array, cams: camlib.VirtualCamera, rot_noise_deg: float,
                    trans_noise: float) -> camlib.VirtualCamera:
    """The camera set with every view but view 0 moved: rotated about its box centre c by an
    axis-angle vector with N(0, s^2 / 3) components (s = rot_noise_deg, in radians) and shifted
    by a camera-frame vector with N(0, trans_noise^2 / 3) components (camera units). p_cam =
    scale R dR (p - c) + scale R c + t + dt. Zero noise returns the cameras bit for bit."""
    n = cams.num_views
    k_rot, k_trans = jax.random.split(key)
    moved = (jnp.arange(n) > 0).astype(jnp.float32)[:, None]  # [N, 1]: view 0 is the reference
    w = jax.random.normal(k_rot, (n, 3)) * (math.radians(rot_noise_deg) / math.sqrt(3.0)) * moved
    dt = jax.random.normal(k_trans, (n, 3)) * (trans_noise / math.sqrt(3.0)) * moved
    d_rot = jax.vmap(_rotvec_to_mat)(w)  # [N, 3, 3]
    c = jax.vmap(box_centre)(cams)  # [N, 3]
    rot = jnp.einsum("nij,njk->nik", cams.rot, d_rot)
    c_moved = c - jnp.einsum("nij,nj->ni", d_rot, c)  # (I - dR) c, exactly 0 at dR = I
    trans = cams.trans + cams.scale[:, None] * jnp.einsum("nij,nj->ni", cams.rot, c_moved) + dt
    return dataclasses.replace(cams, rot=rot, trans=trans)


def depth_error_field(key: jax.Array, num_views: int, size: tuple[int, int], cells: int) -> jax.Array:
    """Smooth error fields [N, H, W] of unit RMS over each image: a [cells, cells] grid of
    N(0, 1) values, bilinearly upsampled."""
    h, w = size
    coarse = jax.random.normal(key, (num_views, cells, cells))
    f = jax.image.resize(coarse, (num_views, h, w), "linear")
    rms = jnp.sqrt(jnp.maximum(jnp.mean(f * f, axis=(1, 2), keepdims=True), 1e-12))
    return f / rms


def _interior(depth: jax.Array, hit: jax.Array, tol: jax.Array) -> jax.Array:
    """bool [H, W]: drawn, and its 4 neighbours drawn with depths within tol of it."""
    dp = jnp.pad(depth, 1)
    hp = jnp.pad(hit, 1)  # False beyond the border
    h, w = depth.shape
    ok = hit
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nd = dp[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        nh = hp[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        ok = ok & nh & (jnp.abs(nd - depth) <= tol)
    return ok


def _covisible(cam: camlib.VirtualCamera, depth: jax.Array, hit: jax.Array, points: jax.Array,
               tol_px: float) -> tuple[jax.Array, jax.Array]:
    """(uv (..., 2), co-visible bool (...)) of cube points (..., 3) in one view whose z-buffer
    depth is depth [H, W] (drawn where hit [H, W]): inside the view, and the depth at the
    nearest pixel within tol_px footprints of the point's depth."""
    h, w = depth.shape
    uv, d = camlib.project(cam, points)
    inside = camlib.visible(cam, uv, d)  # NaN: False
    col = jnp.where(inside, jnp.floor(uv[..., 0] + 0.5), 0.0).astype(jnp.int32)
    row = jnp.where(inside, jnp.floor(uv[..., 1] + 0.5), 0.0).astype(jnp.int32)
    col, row = jnp.clip(col, 0, w - 1), jnp.clip(row, 0, h - 1)
    zd, zh = depth[row, col], hit[row, col]
    return uv, inside & zh & (jnp.abs(d - zd) <= tol_px * footprint(cam, d))


def grid_nms(score: jax.Array, radius: int, cell: int, rounds: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Grid NMS of a score map [H, W] (-inf: not a candidate).

    Returns per cell of cell x cell pixels, [Gh, Gw] each: (kept bool, row int32, col int32,
    score float32) of the cell's best candidate. No two kept cells' pixels are closer than
    `radius` (Euclidean, pixel centres): greedy by score among the cell winners, resolved in at
    most `rounds` rounds (undecided winners dropped); cell = 1 is exact greedy NMS.
    """
    h, w = score.shape
    c = int(cell)
    reach = -(-(int(radius) - 1) // c)  # cells whose pixels can be closer than radius
    gh, gw = -(-h // c), -(-w // c)
    padded = jnp.full((gh * c, gw * c), -jnp.inf, jnp.float32).at[:h, :w].set(score)
    cells = padded.reshape(gh, c, gw, c).transpose(0, 2, 1, 3).reshape(gh, gw, c * c)  # [Gh, Gw, c*c]
    j = jnp.argmax(cells, -1)
    best = jnp.max(cells, -1)  # [Gh, Gw]
    row = (jnp.arange(gh)[:, None] * c + j // c).astype(jnp.int32)
    col = (jnp.arange(gw)[None, :] * c + j % c).astype(jnp.int32)
    ok = best > -jnp.inf
    idx = jnp.arange(gh * gw, dtype=jnp.int32).reshape(gh, gw)

    offsets = [(di, dj) for di in range(-reach, reach + 1) for dj in range(-reach, reach + 1) if (di, dj) != (0, 0)]

    def neighbours(a, fill):  # [Gh, Gw] -> [K, Gh, Gw], the K neighbouring cells' values
        p = jnp.pad(a, reach, constant_values=fill)
        return jnp.stack([p[reach + di : reach + di + gh, reach + dj : reach + dj + gw] for di, dj in offsets])

    if not offsets:  # radius 1: distinct pixels are never closer
        return ok, row, col, best
    n_best, n_ok, n_idx = neighbours(best, -jnp.inf), neighbours(ok, False), neighbours(idx, -1)
    n_row, n_col = neighbours(row, 0), neighbours(col, 0)
    d2 = (row - n_row).astype(jnp.float32) ** 2 + (col - n_col).astype(jnp.float32) ** 2
    conflict = ok & n_ok & (d2 < float(radius * radius))  # [K, Gh, Gw]
    higher = (n_best > best) | ((n_best == best) & (n_idx < idx))  # the neighbour ranks first
    up = conflict & higher

    def body(state):
        kept, removed, i = state
        undecided = ok & ~kept & ~removed
        blocked = jnp.any(up & ~neighbours(removed | ~ok, True), 0)
        kept = kept | (undecided & ~blocked)
        removed = removed | (undecided & ~kept & jnp.any(conflict & neighbours(kept, False), 0))
        return kept, removed, i + 1

    def cond(state):
        kept, removed, i = state
        return (i < rounds) & jnp.any(ok & ~kept & ~removed)

    none = jnp.zeros((gh, gw), bool)
    kept, _, _ = jax.lax.while_loop(cond, body, (none, none, jnp.int32(0)))
    return kept, row, col, best


def keypoints(key: jax.Array, images: jax.Array, cams: camlib.VirtualCamera, cfg: KeypointConfig) -> Keypoints:
    """Geometrically consistent keypoints of one sample's views (module docstring).

    key: PRNG key (scores; noise in the noisy mode). images: [N, S, S, 10] views of `cams`
    (`views.render_views` / `static_views` / `zoomed_views`, with centre_depth off: depth is
    read from channel 6, background BG_DEPTH). cams: the N cameras (a set). cfg: static.
    Returns Keypoints (points [M, 3] cube units, uv [N, M, 2] pixels, valid [N, M], count []).
    Pure and jittable; vmap over a batch (cams too, for stage 2's per-sample zoomed cameras).
    """
    if images.ndim != 4 or images.shape[-1] <= DEPTH_CHANNEL:
        raise ValueError(f"images must be [N, H, W, 10], got shape {tuple(images.shape)}")
    n, h, w = images.shape[:3]
    if cams.rot.ndim != 3 or cams.num_views != n or (cams.height, cams.width) != (h, w):
        raise ValueError(f"cams must be a set of {n} cameras of {h} x {w} pixels (the images'), got "
                         f"{cams.num_views if cams.rot.ndim == 3 else 'a single camera'} of {cams.height} x {cams.width}")
    k_score, k_depth, k_pose = jax.random.split(key, 3)

    depth = images[..., DEPTH_CHANNEL].astype(jnp.float32)  # [N, H, W] camera units
    hit = depth != zbuffer.BG_DEPTH
    if cfg.mode == "noisy":
        err = depth_error_field(k_depth, n, (h, w), cfg.depth_noise_cells)
        depth = jnp.where(hit, depth + cfg.depth_noise * err, depth)
        cams = perturb_cameras(k_pose, cams, cfg.rot_noise_deg, cfg.trans_noise)
    cam0 = camlib.camera_at(cams, 0)

    # Every view-0 pixel unprojected at its centre with its (estimated) depth.
    rows, cols = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    pix = jnp.stack([cols, rows], -1)  # [H, W, 2] (column, row)
    pts = camlib.unproject(cam0, pix, depth[0])  # [H, W, 3] cube units
    uv_all, covis = jax.vmap(_covisible, (0, 0, 0, None, None))(cams, depth, hit, pts, cfg.depth_tol)
    # uv_all [N, H, W, 2], covis [N, H, W]
    covis = covis & hit[0]
    others = jnp.all(covis[1:], 0) if cfg.require_all else jnp.any(covis[1:], 0)
    candidate = covis[0] & others  # [H, W]

    tol0 = cfg.depth_tol * footprint(cam0, depth[0])
    score = jax.random.uniform(k_score, (h, w)) + _interior(depth[0], hit[0], tol0).astype(jnp.float32)
    score = jnp.where(candidate, score, -jnp.inf)

    kept, crow, ccol, cscore = grid_nms(score, cfg.nms_radius, nms_cell(cfg), cfg.nms_rounds)
    flat = jnp.where(kept, cscore, -jnp.inf).reshape(-1)  # [G]
    g = flat.shape[0]
    if g < cfg.num:  # fewer cells than keypoints: pad so top_k has M entries
        flat = jnp.concatenate([flat, jnp.full((cfg.num - g,), -jnp.inf, jnp.float32)])
    top, sel = jax.lax.top_k(flat, cfg.num)  # [M], best first
    chosen = top > -jnp.inf
    sel = jnp.where(chosen, sel, 0)
    r, c = crow.reshape(-1)[sel], ccol.reshape(-1)[sel]  # [M]

    placeholder = box_centre(cam0)  # [3]
    ph_uv, _ = jax.vmap(camlib.project, (0, None))(cams, placeholder)  # [N, 2]
    points = jnp.where(chosen[:, None], pts[r, c], placeholder)
    uv = jnp.where(chosen[None, :, None], uv_all[:, r, c], ph_uv[:, None, :])
    valid = chosen[None, :] & covis[:, r, c]
    count = jnp.sum(jnp.all(valid, 0)).astype(jnp.int32)
    return Keypoints(points=points, uv=uv, valid=valid, count=count)
