"""Egocentric frames from a dynamic virtual camera (the paper's "Egocentric Video Rendering"):
the four cameras' cloud of one recorded instant, rendered from a perspective camera that
follows the wrist camera, labelled with the end-effector's pixel. Pure, one frame at a time
(vmap over frames and demos); `cpjax.train.videos` builds the datasets from demos.

Why not the raw wrist camera: it is rigidly mounted on the hand, so the end-effector projects
to one constant pixel in every frame (`wrist_frame` shows it) and a gaze model learns a
constant. Any camera rigidly attached to the hand has the same flaw, whatever its offset or
field of view, so the virtual camera here is not rigid:

  orientation  the wrist camera's, at this instant;
  position     the wrist camera's pulled back `pullback` metres along its optical axis, then
               *followed* with a first-order lag: each recorded frame it moves a fraction
               1 - exp(-record_every / lag_substeps) of the way to that target (a chase
               camera, the head following the hand). While the hand moves, the camera trails
               it and the end-effector's projection moves ahead in the direction of motion;
               when the hand stops, the camera catches up and the projection returns;
  field of view `fov`, wider than the wrist camera's 60 degrees (human head-mounted video;
               Ego4D's is about 90);
  look offset  `look` > 0: each video's camera is turned about its own x and y axes by angles
               drawn uniformly in [-look, look] degrees, fixed for the video (a head looks
               near, not exactly at, the hands). Without it the end-effector sits near one
               pixel on slow tasks (slide_block: 3.7 px median from the centre of a 64 px
               video), so a constant prior is nearly as good as finding it (docs/gaze.md).

The paper's own mechanism (the RVT renderer with the wrist camera's raw extrinsics) is not
published in enough detail to copy; this one is ours (README, "Differences from the paper").

Two clips a motion, one for each policy stage's cube: stage 1 renders the whole cube; stage 2
the zoomed cube of the motion's keyframe target (RVT-2's: the cloud scaled by `zoom` about
the target, only points inside the zoomed box kept), with the camera's position mapped by the
same scaling (its depth reads in the zoomed cube's units) and its image magnified `zoom` times
about the target's projection (`digital_zoom`: the same pose, the focal lengths x zoom, the
principal point moved so the target lands on the image centre). Stage 2 thus looks at its box
as RVT-2's stage-2 static views look at theirs, magnified about the centre; without the
magnification the box covers a corner of stage 1's field of view (5% of the pixels,
docs/policy.md). The end-effector is labelled in view at stage 2 only inside that box too.

Frames: cube units (cloud.py) for points, cameras and depth; pixels (column, row), centres at
integers (cameras.py).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import geometry as geo
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import views as vw
from cpjax.render import zbuffer

WRIST = 3  # CAMERA_NAMES.index("wrist")
LOOK_SEED = 26  # look offsets are a function of the episode index alone, so videos are reproducible


@dataclasses.dataclass(frozen=True)
class EgoConfig:
    """The dynamic virtual camera. Static (hashable): jitted programs are cached by it."""

    size: int = 224  # pixels, square (the paper's videos: 224 x 224, the virtual views' size)
    fov: float = 90.0  # degrees, both axes (Ego4D's head-mounted cameras: about 90)
    pullback: float = 0.12  # metres behind the wrist camera along its optical axis
    lag_substeps: float = 200.0  # the follow's time constant, in physics substeps (docs/gaze.md: why 200)
    look: float = 0.0  # degrees: each video's fixed random turn of the camera about its x and y axes (0: none)
    zoom: float = 4.0  # stage 2's cube: RVT-2's zoom about the keyframe target
    radius: int = 1  # the splat's radius in pixels (zbuffer.splat, "plus" kernel)
    # Every stride-th row and column of the cameras' pixels make the cloud drawn (1: all of
    # them). 4 cameras of 128 px give 65,536 points, 16 a pixel of a 64 px view; stride 2 keeps
    # 4 a pixel and draws 4x faster (the cpu_tiny preset's: docs/gaze.md).
    stride: int = 1

    def __post_init__(self):
        check_ego_config(self)

    def follow_gain(self, record_every: int) -> float:
        """The fraction of the way to its target the camera moves each recorded frame."""
        return 1.0 - math.exp(-record_every / self.lag_substeps) if self.lag_substeps > 0 else 1.0


def check_ego_config(cfg: EgoConfig) -> None:
    """ValueError naming the first field out of range, in one line."""
    checks = ((8 <= cfg.size <= 1024, f"size must be in 8..1024 pixels, got {cfg.size}"),
              (0.0 < cfg.fov < 180.0, f"fov must be in (0, 180) degrees, got {cfg.fov}"),
              (math.isfinite(cfg.pullback) and cfg.pullback >= 0, f"pullback must be >= 0 metres, got {cfg.pullback}"),
              (math.isfinite(cfg.lag_substeps) and cfg.lag_substeps >= 0,
               f"lag_substeps must be >= 0 (0: no lag), got {cfg.lag_substeps}"),
              (math.isfinite(cfg.look) and 0.0 <= cfg.look <= 45.0, f"look must be in 0..45 degrees, got {cfg.look}"),
              (math.isfinite(cfg.zoom) and cfg.zoom >= 1.0, f"zoom must be >= 1, got {cfg.zoom}"),
              (0 <= cfg.radius <= 4, f"radius must be in 0..4 pixels, got {cfg.radius}"),
              (1 <= cfg.stride <= 8, f"stride must be in 1..8 camera pixels, got {cfg.stride}"))
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"egocentric config: {msg}")


class EgoFrame(NamedTuple):
    """One labelled egocentric frame."""

    rgb: jax.Array  # uint8 [S, S, 3], black background
    depth: jax.Array  # float32 [S, S], the stage's cube units along the optical axis; BG_DEPTH (-1) background
    uv: jax.Array  # float32 [2], the end-effector's pixel (column, row)
    visible: jax.Array  # bool [], in front of the camera, on the image (and, at stage 2, in the box)


def look_offset(key: jax.Array, cfg: EgoConfig) -> jax.Array:
    """A video's look offset [3, 3]: the turn about the camera's x axis (up-down) then its y
    axis (left-right), each angle uniform in [-look, look] degrees (module docstring)."""
    a, b = jnp.radians(jax.random.uniform(key, (2,), jnp.float32, -cfg.look, cfg.look))
    ca, sa, cb, sb = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b)
    one, zero = jnp.float32(1.0), jnp.float32(0.0)
    rx = jnp.array([[one, zero, zero], [zero, ca, -sa], [zero, sa, ca]])
    ry = jnp.array([[cb, zero, sb], [zero, one, zero], [-sb, zero, cb]])
    return rx @ ry


def video_key(episode: jax.Array) -> jax.Array:
    """The key of demo `episode`'s look offset: the same for both stages' videos."""
    return jax.random.fold_in(jax.random.PRNGKey(LOOK_SEED), episode)


def follow_target(wrist_cam2world: jax.Array, cfg: EgoConfig) -> jax.Array:
    """Where the virtual camera heads: the wrist camera's position pulled back along its optical
    axis (+z), world metres [..., 3] of cam2world [..., 4, 4]."""
    return wrist_cam2world[..., :3, 3] - cfg.pullback * wrist_cam2world[..., :3, 2]


def virtual_poses(wrist_cam2world: jax.Array, record_every: int, cfg: EgoConfig, key: jax.Array | None = None,
                  start: jax.Array | None = None) -> jax.Array:
    """The dynamic virtual camera's poses along a video: wrist cam2world [T, 4, 4] (OpenCV, world
    metres, in time order) -> [T, 4, 4]: the wrist's rotation (turned by the video's
    `look_offset` drawn from `key`, needed when cfg.look > 0), the position pulled back along
    the wrist's optical axis and followed with a first-order lag (module docstring) from
    `start` [3] (world metres: where the camera was before the first frame; None: the first
    frame's target). A video continued later starts from its last pose's position."""
    rot = wrist_cam2world[:, :3, :3]
    target = follow_target(wrist_cam2world, cfg)
    gain = jnp.float32(cfg.follow_gain(record_every))

    def follow(pos, tgt):
        pos = pos + gain * (tgt - pos)
        return pos, pos

    _, pos = jax.lax.scan(follow, target[0] if start is None else jnp.asarray(start, jnp.float32), target)
    out = wrist_cam2world.at[:, :3, 3].set(pos)
    if cfg.look > 0:
        if key is None:
            raise ValueError("egocentric config: look > 0 needs the video's key (video_key)")
        out = out.at[:, :3, :3].set(rot @ look_offset(key, cfg))
    return out


def virtual_camera(rot_w: jax.Array, origin: jax.Array, cfg: EgoConfig) -> camlib.VirtualCamera:
    """The perspective camera with world rotation rot_w (cam2world's [3, 3]) at `origin` in a
    cube frame (rotations are shared by the world and the cube, which only scale and shift)."""
    f = 0.5 * cfg.size / math.tan(math.radians(cfg.fov) / 2.0)
    rot = rot_w.T
    return camlib.VirtualCamera(rot=rot, trans=-rot @ origin, scale=jnp.float32(1.0), focal=jnp.full((2,), f, jnp.float32),
                                centre=jnp.full((2,), 0.5 * cfg.size - 0.5, jnp.float32), perspective=jnp.float32(1.0),
                                near=jnp.float32(camlib.DYN_NEAR), far=jnp.float32(camlib.DYN_FAR * cfg.zoom),
                                height=cfg.size, width=cfg.size)


def _label(cam: camlib.VirtualCamera, point: jax.Array) -> tuple[jax.Array, jax.Array]:
    uv, z = camlib.project(cam, point)
    return uv, camlib.visible(cam, uv, z)


def digital_zoom(cam: camlib.VirtualCamera, point: jax.Array, zoom: float) -> camlib.VirtualCamera:
    """`cam` magnified `zoom` times about `point`'s projection (the point, in cam's frame,
    lands on the image centre): the same pose and so the same ray through every scene point,
    the focal lengths x zoom and the principal point moved; unshifted if the point is not in
    front of the camera. Stage 2's dynamic view is stage 1's seen this way about the zoom
    centre, as RVT-2's stage-2 static views are its stage-1 views magnified about it."""
    uv, z = camlib.project(cam, point)
    uv = jnp.where(z > cam.near, uv, cam.centre)
    m = jnp.float32(zoom)
    return dataclasses.replace(cam, focal=m * cam.focal, centre=m * (cam.centre - uv) + cam.centre)


def stage2_camera(rot_w: jax.Array, origin: jax.Array, centre: jax.Array, cfg: EgoConfig) -> camlib.VirtualCamera:
    """Stage 2's dynamic camera in the cube frame (it projects cube points, as the policy's
    four-view search needs): `virtual_camera(rot_w, origin)` under `digital_zoom` x cfg.zoom
    about `centre` (cube units). It draws the same pixels as `_zoomed`'s camera does from the
    zoomed cloud (a perspective projection is unchanged when the scene and the camera's
    position are scaled together)."""
    return digital_zoom(virtual_camera(rot_w, origin, cfg), centre, cfg.zoom)


def _zoomed(cloud: cl.Cloud, rot_w: jax.Array, origin: jax.Array, centre: jax.Array, cfg: EgoConfig):
    """Stage 2's (camera, cloud) about `centre` (cube units): the cloud and the camera's
    origin scaled by cfg.zoom about it, only the points inside the zoomed box kept, and the
    camera magnified x cfg.zoom about the centre (`digital_zoom`), so the zoomed box fills
    the view rather than a corner of stage 1's field of view."""
    z = jnp.float32(cfg.zoom)
    pts = z * (cloud.xyz - centre)
    inside = cloud.valid & jnp.all(jnp.abs(pts) <= 1.0, axis=-1)
    cam = digital_zoom(virtual_camera(rot_w, z * (origin - centre), cfg), jnp.zeros(3, jnp.float32), cfg.zoom)
    return cam, cl.Cloud(jnp.where(inside[:, None], pts, 0.0), cloud.rgb, inside)


def _draw(cam: camlib.VirtualCamera, cloud: cl.Cloud, radius: int) -> tuple[jax.Array, jax.Array]:
    img = vw.render_views(cam, cloud.xyz, cloud.rgb, cloud.valid, radius=radius).images[0]
    rgb = jnp.round(jnp.clip(img[..., 3:6], 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return rgb, img[..., 6]


def subsample_cameras(rgb, depth, intrinsics, stride: int):
    """Every stride-th row and column of the cameras' pixels (EgoConfig.stride) as cameras of
    their own: rgb [..., H, W, 3] and depth [..., H, W] sliced, intrinsics [..., 3, 3] those
    of `geometry.strided_intrinsics` (each kept pixel keeps its ray). What the simulator casts
    directly with `sim.record_stride` (`raycast.render(..., stride=)`). Identity for stride 1."""
    if stride == 1:
        return rgb, depth, intrinsics
    return rgb[..., ::stride, ::stride, :], depth[..., ::stride, ::stride], geo.strided_intrinsics(intrinsics, stride)


def ego_frames(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, virtual_c2w: jax.Array,
               ee_pos: jax.Array, target: jax.Array, cfg: EgoConfig) -> EgoFrame:
    """Both stages' frames of one recorded instant: an EgoFrame whose fields have a leading
    stage axis [2, ...] (0: the whole cube, 1: the zoomed cube about `target`).

    rgb uint8 [4, H, W, 3], depth [4, H, W] metres, intrinsics [4, 3, 3], cam2world [4, 4, 4]:
    the four cameras (CAMERA_NAMES order). virtual_c2w [4, 4]: this frame's `virtual_poses`.
    ee_pos [3]: the tool centre point, world metres. target [3]: the keyframe this motion
    heads to, world metres (stage 2's zoom centre).
    """
    cloud = cl.to_cube(cl.fuse(*subsample_cameras(rgb, depth, intrinsics, cfg.stride), cam2world))
    rot_w, origin = virtual_c2w[:3, :3], cl.normalise(virtual_c2w[:3, 3])
    ee = cl.normalise(ee_pos)
    cam1 = virtual_camera(rot_w, origin, cfg)
    rgb1, depth1 = _draw(cam1, cloud, cfg.radius)
    uv1, vis1 = _label(cam1, ee)
    # Stage 2: scale the cloud and the camera about the target; keep the zoomed box.
    c = cl.normalise(target)
    cam2, zoomed = _zoomed(cloud, rot_w, origin, c, cfg)
    rgb2, depth2 = _draw(cam2, zoomed, cfg.radius)
    ee2 = jnp.float32(cfg.zoom) * (ee - c)
    uv2, vis2 = _label(cam2, ee2)
    vis2 = vis2 & jnp.all(jnp.abs(ee2) <= 1.0)
    return EgoFrame(jnp.stack([rgb1, rgb2]), jnp.stack([depth1, depth2]), jnp.stack([uv1, uv2]), jnp.stack([vis1, vis2]))


def wrist_frame(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, ee_pos: jax.Array,
                cfg: EgoConfig) -> EgoFrame:
    """The raw wrist camera's frame, for comparison, in the egocentric frames' format: rgb
    uint8 [H, W, 3], depth [H, W] metres (0 = no hit), intrinsics [3, 3], cam2world [4, 4];
    resized to cfg.size (colour by area averaging, depth by nearest, so no depth is averaged
    with the background), depth in stage-1 cube units with BG_DEPTH where nothing was hit, and
    the end-effector's pixel (constant, the hand carries the camera) at that size."""
    h, w = depth.shape
    cam = camlib.pinhole_camera(intrinsics, cam2world, h, w)
    uv, vis = _label(cam, cl.normalise(ee_pos))
    sy, sx = cfg.size / h, cfg.size / w
    colour = jax.image.resize(rgb.astype(jnp.float32), (cfg.size, cfg.size, 3), "linear", antialias=True)
    rows = jnp.clip(((jnp.arange(cfg.size) + 0.5) / sy).astype(jnp.int32), 0, h - 1)
    cols = jnp.clip(((jnp.arange(cfg.size) + 0.5) / sx).astype(jnp.int32), 0, w - 1)
    d = depth[rows][:, cols]
    _, half = cl.cube_frame()
    d = jnp.where(d > 0, d / np.float32(half), zbuffer.BG_DEPTH)
    uv = (uv + 0.5) * jnp.array([sx, sy], jnp.float32) - 0.5
    return EgoFrame(jnp.round(jnp.clip(colour, 0, 255)).astype(jnp.uint8), d, uv, vis)


class DynamicClip(NamedTuple):
    """One stage's dynamic view along a clip, as the policy's GLC reads it."""

    frames: jax.Array  # float32 [T, G, G, 4]: RGB in [0, 1], depth in the stage's cube units (-1: nothing hit)
    camera: camlib.VirtualCamera  # the last frame's camera in the CUBE frame (stage 2's: `stage2_camera`)


def to_glc_input(rgb: jax.Array, depth: jax.Array, size: int) -> jax.Array:
    """A rendered frame (uint8 rgb [S, S, 3], depth [S, S]) as GLC's input [size, size, 4], the
    format of the pretraining clips (`cpjax.train.videos.load_clips` and `resize_clips`): RGB
    / 255, depth as rendered; resized to `size` as they are (colour bilinear with antialiasing,
    depth nearest, so no depth is averaged with the background)."""
    s = depth.shape[0]
    colour = rgb.astype(jnp.float32) / 255.0
    if size != s:
        colour = jax.image.resize(colour, (size, size, 3), "linear", antialias=True)
        idx = np.clip(((np.arange(size) + 0.5) * s / size).astype(np.int64), 0, s - 1)
        depth = depth[idx][:, idx]
    return jnp.concatenate([colour, depth[..., None]], -1)


def policy_clips(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, virtual_c2w: jax.Array,
                 transform: jax.Array, centres: tuple, cfg: EgoConfig, size: int) -> tuple[DynamicClip, ...]:
    """The policy stages' dynamic views of T recorded instants (the clip before a keyframe),
    one a `centres` entry, from one cloud an instant.

    rgb uint8 [T, 4, H, W, 3], depth [T, 4, H, W] metres, intrinsics [T, 4, 3, 3], cam2world
    [T, 4, 4, 4]: the four cameras at each instant, already `subsample_cameras`' (cfg.stride:
    the clips' frame table and the evaluation's ring hold them so); virtual_c2w [T, 4, 4]: the
    virtual camera's poses (`virtual_poses`), world metres. transform [4, 4]: the sample's
    augmentation (`render.augment`; identity at inference), applied to every frame's cloud and
    to the camera, so the view moves with the scene. centres: each None for stage 1 (the whole
    cube) or stage 2's zoom centre [3] in cube units (`ego_frames`' zoomed cube). size: GLC's
    input side. Frames are drawn as the pretraining videos' (`ego_frames`), after cropping the
    moved cloud to the scene bounds as the static views do."""
    rot_t, shift = transform[:3, :3], transform[:3, 3]

    def pose(vc2w):  # the moved camera's world rotation and its origin in the cube frame
        return rot_t @ vc2w[:3, :3], cl.normalise(rot_t @ vc2w[:3, 3] + shift)

    def frame(rgb, depth, k, c2w, vc2w):
        world = cl.fuse(rgb, depth, k, c2w, bounds=None)
        moved = cl.Cloud(world.xyz @ rot_t.T + shift, world.rgb, world.valid)
        cloud = cl.to_cube(cl.crop(moved))
        rot_w, origin = pose(vc2w)
        out = []
        for centre in centres:
            cam, drawn = (virtual_camera(rot_w, origin, cfg), cloud) if centre is None else \
                _zoomed(cloud, rot_w, origin, centre, cfg)
            img, dep = _draw(cam, drawn, cfg.radius)
            out.append(to_glc_input(img, dep, size))
        return tuple(out)

    frames = jax.lax.map(lambda a: frame(*a), (rgb, depth, intrinsics, cam2world, virtual_c2w))
    last = pose(virtual_c2w[-1])
    cams = [virtual_camera(*last, cfg) if c is None else stage2_camera(*last, c, cfg) for c in centres]
    return tuple(DynamicClip(f, cam) for f, cam in zip(frames, cams))


def policy_clip(rgb: jax.Array, depth: jax.Array, intrinsics: jax.Array, cam2world: jax.Array, virtual_c2w: jax.Array,
                transform: jax.Array, centre: jax.Array | None, cfg: EgoConfig, size: int) -> DynamicClip:
    """One stage's `policy_clips` (centre None: stage 1)."""
    return policy_clips(rgb, depth, intrinsics, cam2world, virtual_c2w, transform, (centre,), cfg, size)[0]


__all__ = ["LOOK_SEED", "WRIST", "DynamicClip", "EgoConfig", "EgoFrame", "check_ego_config", "digital_zoom", "ego_frames", "follow_target",
           "look_offset", "policy_clip", "policy_clips", "stage2_camera", "subsample_cameras", "to_glc_input", "video_key", "virtual_camera", "virtual_poses", "wrist_frame"]
