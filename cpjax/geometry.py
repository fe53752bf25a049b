"""Rigid-body and camera geometry shared by the simulator, the renderer and the policy.

Conventions (see DESIGN.md): metres and radians; quaternions are (w, x, y, z); cameras follow
OpenCV (x right, y down, z forward) with extrinsics stored camera-to-world 4x4 and intrinsics
3x3. Every function works on a single item; batch with `jax.vmap`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

EPS = 1e-9


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite (zero) at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > EPS * EPS
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """x / |x|, with 0 mapped to 0 instead of NaN."""
    n = safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.where(n > 0, n, 1.0)


# --- quaternions (w, x, y, z) ---------------------------------------------------------------


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b: rotate by b, then by a."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate (the inverse of a unit quaternion)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix (..., 3, 3) of a quaternion (normalised first)."""
    q = normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(r: jax.Array) -> jax.Array:
    """Quaternion with w >= 0 of a rotation matrix (3, 3); branch-free (Shepperd's method)."""
    m00, m11, m22 = r[0, 0], r[1, 1], r[2, 2]
    t = jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22])
    cands = jnp.stack(
        [
            jnp.stack([t[0], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.stack([r[2, 1] - r[1, 2], t[1], r[1, 0] + r[0, 1], r[0, 2] + r[2, 0]]),
            jnp.stack([r[0, 2] - r[2, 0], r[1, 0] + r[0, 1], t[2], r[2, 1] + r[1, 2]]),
            jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[2, 1] + r[1, 2], t[3]]),
        ]
    )
    i = jnp.argmax(t)
    q = cands[i] / (2.0 * jnp.sqrt(jnp.maximum(t[i], EPS)))
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vector(s) v (..., 3) by quaternion q."""
    return jnp.einsum("...ij,...j->...i", quat_to_mat(q), v)


def axis_angle_to_quat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Quaternion of a rotation by `angle` about `axis` (normalised here)."""
    axis = normalize(jnp.asarray(axis, jnp.float32))
    half = 0.5 * jnp.asarray(angle, jnp.float32)
    return jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], -1)


def quat_angle(a: jax.Array, b: jax.Array) -> jax.Array:
    """Angle in radians of the rotation between two unit quaternions (sign-invariant)."""
    d = jnp.abs(jnp.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * jnp.arccos(jnp.clip(d, 0.0, 1.0))


def euler_xyz_to_quat(euler: jax.Array) -> jax.Array:
    """Quaternion of extrinsic x-y-z Euler angles (radians), the convention of RLBench/RVT."""
    qx = axis_angle_to_quat(jnp.array([1.0, 0.0, 0.0]), euler[..., 0])
    qy = axis_angle_to_quat(jnp.array([0.0, 1.0, 0.0]), euler[..., 1])
    qz = axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), euler[..., 2])
    return quat_mul(qz, quat_mul(qy, qx))


def quat_to_euler_xyz(q: jax.Array) -> jax.Array:
    """Extrinsic x-y-z Euler angles (..., 3), radians in [-pi, pi], of quaternion(s) (..., 4).

    The inverse of `euler_xyz_to_quat` (scipy's "xyz"): R = Rz(c) Ry(b) Rx(a). At gimbal lock
    (|b| = pi / 2) only a - c (or a + c) is defined; a is then set to 0.
    """
    r = quat_to_mat(q)
    sin_b = jnp.clip(-r[..., 2, 0], -1.0, 1.0)
    b = jnp.arcsin(sin_b)
    locked = jnp.abs(sin_b) > 1.0 - 1e-6
    a = jnp.where(locked, 0.0, jnp.arctan2(r[..., 2, 1], r[..., 2, 2]))
    # Locked: R[0:2, 1] = (sin(a - c) sin b ... ) reduces, with a = 0, to (-sin c, cos c).
    c = jnp.where(locked, jnp.arctan2(-r[..., 0, 1], r[..., 1, 1]), jnp.arctan2(r[..., 1, 0], r[..., 0, 0]))
    return jnp.stack([a, b, c], -1)


def euler_to_bins(euler: jax.Array, num_bins: int = 72) -> jax.Array:
    """Discrete Euler bins (int32, same shape) of angles in radians, RVT-2's rule: bin k holds
    angles nearest to -pi + k * 2 pi / num_bins (72 bins of 5 degrees), wrapping at +-pi."""
    step = 2.0 * np.pi / num_bins
    k = jnp.round((euler + np.pi) / step).astype(jnp.int32)
    return jnp.mod(k, num_bins)


def bins_to_euler(bins: jax.Array, num_bins: int = 72) -> jax.Array:
    """Angles in radians of Euler bins (the bin centres), inverse of `euler_to_bins`."""
    return bins.astype(jnp.float32) * (2.0 * np.pi / num_bins) - np.pi


def quat_to_euler_bins(q: jax.Array, num_bins: int = 72) -> jax.Array:
    """Rotation target (..., 3) int32 bins (x, y, z) of quaternion(s) (..., 4), as RVT-2's."""
    return euler_to_bins(quat_to_euler_xyz(q), num_bins)


def euler_bins_to_quat(bins: jax.Array, num_bins: int = 72) -> jax.Array:
    """Quaternion (..., 4) of (..., 3) x-y-z Euler bins (their centres)."""
    return euler_xyz_to_quat(bins_to_euler(bins, num_bins))


# --- SE(3) -----------------------------------------------------------------------------------


def pose_to_mat(pos: jax.Array, quat: jax.Array) -> jax.Array:
    """Homogeneous 4x4 transform from a position and a quaternion."""
    t = jnp.eye(4, dtype=jnp.float32)
    t = t.at[:3, :3].set(quat_to_mat(quat))
    return t.at[:3, 3].set(pos)


def transform_points(t: jax.Array, points: jax.Array) -> jax.Array:
    """Apply a 4x4 transform to points (..., 3)."""
    return points @ t[:3, :3].T + t[:3, 3]


# --- cameras ---------------------------------------------------------------------------------


def intrinsics(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole intrinsics K (3, 3) for a vertical field of view, square pixels, centred."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], np.float32)


def strided_intrinsics(k: jax.Array, stride: int) -> jax.Array:
    """Intrinsics [..., 3, 3] of the camera made of every stride-th pixel row and column of one
    with intrinsics k: the focal lengths / stride, and the centre moved so that each kept pixel
    keeps its ray (its centre, at stride * i + 0.5 of the full image, is at i + 0.5 of the
    strided one: c' = (c + (stride - 1) / 2) / stride). Identity for stride 1."""
    k = jnp.asarray(k, jnp.float32)
    if stride == 1:
        return k
    s = np.float32(stride)
    return k.at[..., :2, :2].divide(s).at[..., :2, 2].set((k[..., :2, 2] + 0.5 * (s - 1.0)) / s)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world 4x4 for a camera at `eye` looking at `target` (static, NumPy)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along `up`: pick any perpendicular
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye
    return t.astype(np.float32)


# MuJoCo cameras look along their -z with y up; OpenCV looks along +z with y down.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def mj_cam_to_cv(xpos: jax.Array, xmat: jax.Array) -> jax.Array:
    """OpenCV camera-to-world 4x4 from a MuJoCo camera's world position and (3, 3) frame."""
    t = jnp.eye(4, dtype=jnp.float32)
    t = t.at[:3, :3].set(xmat @ MJ_TO_CV)
    return t.at[:3, 3].set(xpos)


def project(k: jax.Array, cam2world: jax.Array, points: jax.Array):
    """Pinhole projection of world points (..., 3) -> (uv (..., 2) pixels (col, row), depth)."""
    world2cam = jnp.linalg.inv(cam2world)
    pc = transform_points(world2cam, points)
    z = pc[..., 2]
    zs = jnp.where(jnp.abs(z) > EPS, z, EPS)
    uv = jnp.stack([k[0, 0] * pc[..., 0] / zs + k[0, 2], k[1, 1] * pc[..., 1] / zs + k[1, 2]], -1)
    return uv, z


def unproject_depth(k: jax.Array, cam2world: jax.Array, depth: jax.Array) -> jax.Array:
    """World points (H, W, 3) of a depth image (H, W) (z along the optical axis, pixel centres)."""
    h, w = depth.shape
    cols, rows = jnp.meshgrid(jnp.arange(w) + 0.5, jnp.arange(h) + 0.5)
    x = (cols - k[0, 2]) / k[0, 0] * depth
    y = (rows - k[1, 2]) / k[1, 1] * depth
    pc = jnp.stack([x, y, depth], -1)
    return transform_points(cam2world, pc)
