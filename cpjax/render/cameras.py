"""Virtual cameras as data: RVT-2's orthographic top/front/right views, their zoomed stage-2
versions, and a perspective egocentric view at the wrist camera, all one type.

A `VirtualCamera` maps cube-frame points p (see cloud.py) to its camera frame by

    p_cam = scale * rot @ p + trans            (OpenCV axes: x right, y down, z forward)

and to pixels by u = fx * x / z' + cx, v = fy * y / z' + cy with z' = z for a perspective
camera and z' = 1 for an orthographic one (a float `perspective` flag selects, so one
`project` / `unproject` serves every camera under jit and vmap). depth = z, in the camera's
units: cube units times `scale`.

Pixel convention: uv = (column, row) with pixel centres at integers, pixel (r, c) covering
[c - 0.5, c + 0.5) x [r - 0.5, r + 0.5), the convention of `cpjax.render.heatmap.gaussian_heatmap`
and of RVT's image indices. (The simulator's intrinsics put centres at +0.5; `pinhole_camera`
converts.)

A camera is only drawn from depths in [near, far]: the orthographic views see a box (the cube
for the static views, the cube of half-side 1 / scale around the zoom point for stage 2),
the perspective view what lies in front of it.

Array fields may carry leading axes (a camera set, [V, ...]); height and width are static
(pytree metadata). Index a set with `camera_at(cams, i)`; vmap functions over the set.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.render import cloud as cl

STATIC_VIEWS = ("top", "front", "right")
# Which cube axes (x = 0, y = 1, z = 2) each static view's pixel depends on: (column, row).
# heatmap.py's factorised search relies on this structure.
VIEW_AXES = ((0, 1), (1, 2), (0, 2))
DEFAULT_SIZE = 224  # RVT-2's view size
ORTHO_SLACK = 1e-3  # cube units of depth kept beyond the box faces (rounding of normalise)
DYN_NEAR, DYN_FAR = 0.01, 4.0  # cube units (5 mm; the cube's diagonal is 3.46)

# Cube-to-camera rotations (rows: the camera's x, y, z axes in the cube frame) and eyes of
# RVT-2's cube cameras: on the +z, +x and +y faces, looking at the centre, image "up" +y for
# the top view and +z for the others. Exact integers, so every view's pixel depends on its
# two cube axes only (VIEW_AXES), which the factorised heatmap search relies on.
_ROT = np.array(
    [
        [[1, 0, 0], [0, -1, 0], [0, 0, -1]],  # top: columns +x, rows -y, looking down
        [[0, 1, 0], [0, 0, -1], [-1, 0, 0]],  # front: columns +y, rows -z, looking along -x
        [[-1, 0, 0], [0, 0, -1], [0, -1, 0]],  # right: columns -x, rows -z, looking along -y
    ],
    np.float32,
)
_EYE = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], np.float32)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["rot", "trans", "scale", "focal", "centre", "perspective", "near", "far"],
    meta_fields=["height", "width"],
)
@dataclasses.dataclass(frozen=True)
class VirtualCamera:
    """One camera (or a set: leading axes [V] on every array field).

    rot: [3, 3] cube-to-camera rotation. trans: [3] camera-frame offset. scale: [] zoom
    (1 for static views). focal: [2] (fx, fy) pixels per camera unit (orthographic) or per
    unit of x / z (perspective). centre: [2] (cx, cy) pixels. perspective: [] 1.0 or 0.0.
    near, far: [] depth range drawn (camera units). height, width: static image size.
    """

    rot: jax.Array
    trans: jax.Array
    scale: jax.Array
    focal: jax.Array
    centre: jax.Array
    perspective: jax.Array
    near: jax.Array
    far: jax.Array
    height: int
    width: int

    @property
    def num_views(self) -> int:
        """V of a camera set (1 for a single camera)."""
        return 1 if self.rot.ndim == 2 else int(self.rot.shape[0])


def camera_at(cams: VirtualCamera, i) -> VirtualCamera:
    """Camera i of a set."""
    return jax.tree.map(lambda a: a[i], cams)


def stack_cameras(cams) -> VirtualCamera:
    """A set [V] from single cameras (or sets) of one image size."""
    cams = list(cams)
    sizes = {(c.height, c.width) for c in cams}
    if len(sizes) != 1:
        raise ValueError(f"cams must share one image size to stack, got sizes {sorted(sizes)}")
    lead = lambda a, c: a[None] if c.rot.ndim == 2 else a  # noqa: E731  (a single camera)
    fields = {f.name: jnp.concatenate([lead(getattr(c, f.name), c) for c in cams])
              for f in dataclasses.fields(VirtualCamera) if f.name not in ("height", "width")}
    return VirtualCamera(**fields, height=cams[0].height, width=cams[0].width)


def _check_size(size, name="size") -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 2:
        raise ValueError(f"{name} must be an int >= 2 (pixels), got {size!r}")
    return int(size)


def static_cameras(size: int = DEFAULT_SIZE) -> VirtualCamera:
    """RVT-2's three orthographic views (top, front, right) of the cube, [V = 3], size x size.

    Each sees the whole cube [-1, 1]^3: fx = fy = size / 2, so x_cam in [-1, 1] spans the
    image; depth = distance from the eye's cube face, in [0, 2].
    """
    size = _check_size(size)
    rot = jnp.asarray(_ROT)
    trans = -jnp.einsum("vij,vj->vi", rot, jnp.asarray(_EYE))
    ones = jnp.ones(3, jnp.float32)
    return VirtualCamera(
        rot=rot,
        trans=trans,
        scale=ones,
        focal=jnp.full((3, 2), size / 2.0, jnp.float32),
        centre=jnp.full((3, 2), (size - 1) / 2.0, jnp.float32),
        perspective=jnp.zeros(3, jnp.float32),
        near=jnp.full(3, -ORTHO_SLACK, jnp.float32),
        far=jnp.full(3, 2.0 + ORTHO_SLACK, jnp.float32),
        height=size,
        width=size,
    )


def zoom(cams: VirtualCamera, point: jax.Array, scale=4.0) -> VirtualCamera:
    """Stage-2 cameras: `cams` looking at the transformed cloud scale * (p - point), RVT-2's
    re-render (`point`: [3], cube frame). The static views then see the cube of half-side
    1 / scale around the point (x4: 25 cm boxes at the default bounds). Works on one camera
    or a set; depth is in zoomed units (scale x cube units). (Zooming a zoomed camera applies
    the transform again, it does not compose about the same point.)"""
    if isinstance(scale, (int, float)) and not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    point = jnp.asarray(point, jnp.float32)
    if point.shape != (3,):
        raise ValueError(f"point must be [3] (cube frame), got shape {tuple(point.shape)}")
    s = cams.scale * jnp.asarray(scale, jnp.float32)
    shift = s[..., None] * jnp.einsum("...ij,j->...i", cams.rot, point)
    return dataclasses.replace(cams, scale=s, trans=cams.trans - shift)


def pinhole_camera(K: jax.Array, cam2world: jax.Array, height: int, width: int, bounds=cl.SCENE_BOUNDS,
                   near: float = DYN_NEAR, far: float = DYN_FAR) -> VirtualCamera:
    """A perspective `VirtualCamera` equal to a simulator camera (K [3, 3] with pixel centres at
    +0.5, OpenCV cam2world [4, 4] in world metres), in the cube frame of `bounds`; depth in
    cube units, drawn from near to far."""
    c2w = jnp.asarray(cam2world, jnp.float32)
    rot_w = c2w[:3, :3]
    origin = cl.normalise(c2w[:3, 3], bounds)
    rot = rot_w.T  # cube axes are world axes, scaled: cube-to-camera = world-to-camera rotation
    K = jnp.asarray(K, jnp.float32)
    return VirtualCamera(
        rot=rot,
        trans=-rot @ origin,
        scale=jnp.float32(1.0),
        focal=jnp.stack([K[0, 0], K[1, 1]]),
        centre=jnp.stack([K[0, 2], K[1, 2]]) - 0.5,  # centres at +0.5 -> at integers
        perspective=jnp.float32(1.0),
        near=jnp.float32(near),
        far=jnp.float32(far),
        height=_check_size(height, "height"),
        width=_check_size(width, "width"),
    )


def dynamic_camera(wrist_cam2world: jax.Array, fov: float = 90.0, size: int = DEFAULT_SIZE,
                   bounds=cl.SCENE_BOUNDS) -> VirtualCamera:
    """The egocentric perspective view: a camera at the wrist camera's pose (OpenCV
    cam2world [4, 4], world metres) with a wider field of view `fov` (degrees, both axes;
    the simulator's wrist camera has 60), size x size pixels. A single camera."""
    if not 0.0 < float(fov) < 180.0:
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov!r}")
    size = _check_size(size)
    if np.shape(wrist_cam2world) != (4, 4):
        raise ValueError(f"wrist_cam2world must be [4, 4], got shape {tuple(np.shape(wrist_cam2world))}")
    f = 0.5 * size / math.tan(math.radians(fov) / 2.0)
    K = np.array([[f, 0.0, size / 2.0], [0.0, f, size / 2.0], [0.0, 0.0, 1.0]], np.float32)
    return pinhole_camera(K, wrist_cam2world, size, size, bounds)


def to_camera(cam: VirtualCamera, points: jax.Array) -> jax.Array:
    """Camera-frame coordinates (..., 3) of cube points (..., 3), for one camera.

    Written out per component, not as a matmul, so a zero entry of `rot` contributes an exact
    zero: an axis-aligned view's pixel does not depend on the third coordinate at all.
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r, t, s = cam.rot, cam.trans, cam.scale
    return jnp.stack([s * (r[i, 0] * x + r[i, 1] * y + r[i, 2] * z) + t[i] for i in range(3)], -1)


def project(cam: VirtualCamera, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(uv (..., 2) pixels (column, row), depth (...)) of cube points (..., 3), one camera.

    For a perspective camera uv is only meaningful where depth > 0 (the divisor is clamped,
    so it stays finite): mask with `visible` or near / far.
    """
    pc = to_camera(cam, points)
    persp = cam.perspective > 0.5
    z = pc[..., 2]
    denom = jnp.where(persp, jnp.maximum(z, 1e-6), 1.0)
    u = cam.focal[0] * (pc[..., 0] / denom) + cam.centre[0]
    v = cam.focal[1] * (pc[..., 1] / denom) + cam.centre[1]
    return jnp.stack([u, v], -1), z


def unproject(cam: VirtualCamera, uv: jax.Array, depth: jax.Array) -> jax.Array:
    """Cube points (..., 3) at pixels uv (..., 2) and depths (...) of one camera."""
    persp = cam.perspective > 0.5
    zmul = jnp.where(persp, depth, 1.0)
    x = (uv[..., 0] - cam.centre[0]) / cam.focal[0] * zmul
    y = (uv[..., 1] - cam.centre[1]) / cam.focal[1] * zmul
    pc = jnp.stack([x, y, depth], -1) - cam.trans
    return jnp.einsum("ji,...j->...i", cam.rot, pc) / cam.scale


def visible(cam: VirtualCamera, uv: jax.Array, depth: jax.Array) -> jax.Array:
    """bool (...): depth within [near, far] and uv inside the image (pixel-centre rule)."""
    h, w = cam.height, cam.width
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < w - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < h - 0.5)
    return inside & (depth >= cam.near) & (depth <= cam.far)
