"""Augmentation of cloud and keypose together: the augmented target's heatmap peak lands on the
augmented target's pixel, the transform is rigid and within range, the target stays in the
bounds, bins follow the quaternion, and the dynamic view moves with the scene."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import geometry as geo
from cpjax import render as rd
from cpjax.render.augment import MAX_SHIFT

SIZE = 48
_augment = jax.jit(jax.vmap(rd.augment, (0, None, None, None, None)))


def _scene(seed, target):
    """A table plane of grey points below a small red blob at `target` (world metres)."""
    rng = np.random.default_rng(seed)
    table = np.stack([rng.uniform(-0.3, 0.7, 600), rng.uniform(-0.5, 0.5, 600), np.full(600, 0.752)], -1)
    blob = target + rng.normal(0.0, 0.002, (20, 3))
    pts = np.concatenate([table, blob]).astype(np.float32)
    rgb = np.concatenate([np.full((600, 3), 0.5), np.tile([1.0, 0.0, 0.0], (20, 1))]).astype(np.float32)
    return jnp.asarray(pts), jnp.asarray(rgb)


def test_augmented_target_heatmap_peak_is_on_the_augmented_target_pixel():
    target = np.array([0.25, 0.1, 0.9], np.float32)
    quat = geo.euler_xyz_to_quat(jnp.array([math.pi, 0.0, 0.3]))
    pts, rgb = _scene(0, target)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    aug = _augment(keys, pts, jnp.asarray(target), quat, None)
    cams = rd.static_cameras(SIZE)

    @jax.jit
    def views_and_targets(a):
        v = rd.render_views(cams, rd.normalise(a.points), rgb, a.valid)
        return v.images, rd.heatmap_targets(cams, rd.normalise(a.translation))

    images, targets = jax.vmap(views_and_targets)(aug)
    moved = np.abs(np.asarray(aug.translation) - target).max(axis=1)
    assert np.all(moved > 1e-3)  # the augmentation did move things
    for b in range(len(keys)):
        for v in range(3):
            red = np.asarray((images[b, v, ..., 3] > 0.9) & (images[b, v, ..., 4] < 0.1))
            assert red.sum() > 0, (b, v)
            rows, cols = np.nonzero(red)
            peak = np.unravel_index(np.argmax(targets[b, v]), targets[b, v].shape)
            # The blob (2 mm, splatted plus-shaped) covers the peak pixel or touches it.
            assert abs(np.median(rows) - peak[0]) <= 1 and abs(np.median(cols) - peak[1]) <= 1, (b, v)


def test_transform_is_rigid_in_range_and_consistent():
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform((-0.2, -0.4, 0.7), (0.6, 0.4, 1.5), (300, 3)), jnp.float32)
    t = jnp.array([0.2, 0.0, 1.0])
    q = geo.euler_xyz_to_quat(jnp.array([math.pi, 0.2, -0.5]))
    aug = _augment(jax.random.split(jax.random.PRNGKey(3), 16), pts, t, q, None)
    tf = np.asarray(aug.transform)
    # Rigid: rotation about z only, the target moved by the shift alone (pivot = the target).
    r = tf[:, :3, :3]
    np.testing.assert_allclose(np.einsum("bij,bkj->bik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-6)
    np.testing.assert_allclose(r[:, 2], np.broadcast_to([0, 0, 1], (16, 3)), atol=1e-7)
    shift = np.asarray(aug.translation) - np.asarray(t)
    assert np.all(np.abs(shift) <= MAX_SHIFT + 1e-6) and np.std(shift) > 0.03
    np.testing.assert_allclose(np.einsum("bij,j->bi", tf[:, :3, :3], t) + tf[:, :3, 3], aug.translation, atol=1e-6)
    # Yaw within +-45 degrees; the quaternion turned by the same yaw; bins recomputed from it.
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    assert np.all(np.abs(yaw) <= math.radians(45) + 1e-6) and np.std(yaw) > 0.1
    np.testing.assert_allclose(geo.quat_angle(aug.quat, q), np.abs(yaw), atol=1e-3)
    np.testing.assert_array_equal(aug.rot_bins, geo.quat_to_euler_bins(aug.quat))
    # The points moved by the same transform; the valid ones are in the bounds.
    moved = np.einsum("bij,nj->bni", tf[:, :3, :3], np.asarray(pts)) + tf[:, None, :3, 3]
    ok = np.asarray(aug.valid)
    np.testing.assert_allclose(np.asarray(aug.points)[ok], moved[ok], atol=1e-5)
    assert np.all(np.asarray(rd.in_bounds(jnp.asarray(moved), rd.SCENE_BOUNDS)) == ok)
    assert not ok.all()  # some points were pushed out and became invalid


def test_identity_yaw_bins_and_target_kept_in_bounds():
    pts = jnp.zeros((4, 3)) + jnp.array([0.2, 0.0, 1.0])
    # Zero ranges: nothing changes.
    a = rd.augment(jax.random.PRNGKey(0), pts, jnp.array([0.2, 0.0, 1.0]), jnp.array([1.0, 0, 0, 0]),
                   max_shift=0.0, max_yaw=0.0)
    np.testing.assert_allclose(a.points, pts, atol=1e-7)
    np.testing.assert_array_equal(a.rot_bins, [36, 36, 36])  # (0, 0, 0) rad: bin of 0 deg = 180 / 5
    # A target in a corner of the bounds stays inside, for every draw.
    corner = jnp.array([0.7, -0.5, 1.6])
    aug = _augment(jax.random.split(jax.random.PRNGKey(1), 64), pts, corner, jnp.array([1.0, 0, 0, 0]), None)
    assert np.all(np.asarray(rd.in_bounds(aug.translation, rd.SCENE_BOUNDS)))
    # Identity orientation turned by yaw: Euler (0, 0, yaw), z bin = round((yaw + 180) / 5).
    yaw = np.arctan2(aug.transform[:, 1, 0], aug.transform[:, 0, 0])
    np.testing.assert_array_equal(aug.rot_bins[:, 2], np.round((np.degrees(yaw) + 180.0) / 5.0).astype(int) % 72)


def test_dynamic_view_moves_with_the_scene():
    """Transforming the wrist pose with the augmentation leaves the dynamic view's projections
    of the (transformed) scene unchanged: cloud and camera stay consistent."""
    rng = np.random.default_rng(2)
    pts = jnp.asarray(rng.uniform((0.0, -0.3, 0.76), (0.5, 0.3, 1.0), (100, 3)), jnp.float32)
    c2w = geo.look_at((0.45, -0.2, 1.35), (0.25, 0.0, 0.8), up=(1.0, 0.0, 0.0))
    a = rd.augment(jax.random.PRNGKey(5), pts, jnp.array([0.25, 0.0, 0.85]), jnp.array([1.0, 0, 0, 0]))
    before = rd.project(rd.dynamic_camera(c2w, 90.0, SIZE), rd.normalise(pts))
    after = rd.project(rd.dynamic_camera(a.transform @ c2w, 90.0, SIZE), rd.normalise(a.points))
    ok = np.asarray(a.valid)
    for x, y in zip(before, after):
        np.testing.assert_allclose(np.asarray(x)[ok], np.asarray(y)[ok], atol=2e-3)


def test_move_pose_moves_a_pose_as_augment_moves_the_target():
    """The hand's pose, moved by the augmentation's transform, is where the augmentation put
    the target when the two were one pose: proprioception and label stay consistent."""
    pts = jnp.zeros((4, 3)) + jnp.array([0.2, 0.0, 1.0])
    t = jnp.array([0.3, -0.1, 0.9])
    q = geo.euler_xyz_to_quat(jnp.array([math.pi, 0.1, 0.4]))
    for seed in range(5):
        a = rd.augment(jax.random.PRNGKey(seed), pts, t, q)
        pos, quat = rd.move_pose(a.transform, t, q)
        np.testing.assert_allclose(pos, a.translation, atol=1e-5)
        assert abs(float(jnp.dot(quat, a.quat))) > 1 - 1e-6  # one rotation (q and -q alike)


def test_euler_bins_round_trip():
    rng = np.random.default_rng(3)
    e = rng.uniform(-math.pi, math.pi, (500, 3)) * np.array([1.0, 0.45, 1.0])  # away from gimbal lock
    q = geo.euler_xyz_to_quat(jnp.asarray(e, jnp.float32))
    np.testing.assert_allclose(geo.quat_angle(geo.euler_xyz_to_quat(geo.quat_to_euler_xyz(q)), q), 0.0, atol=1e-3)
    # Bins: 72 of 5 degrees, bin 0 holds -180 = +180, 36 holds 0; a bin centre is at most half
    # a bin (2.5 degrees) from each angle, so a round trip turns by at most 3 x 2.5 degrees
    # (rotation angles obey the triangle inequality under composition).
    bins = geo.euler_to_bins(jnp.radians(jnp.array([-180.0, 180.0, 0.0, 2.4, 2.6, 177.6])))
    assert list(np.asarray(bins)) == [0, 0, 36, 36, 37, 0]
    back = geo.euler_bins_to_quat(geo.quat_to_euler_bins(q))
    assert float(jnp.max(geo.quat_angle(back, q))) <= math.radians(7.5) + 1e-4


def _top_down(yaw):
    """A gripper pointing down, turned by `yaw` about the world z (sim.tasks.base's rule)."""
    return geo.euler_xyz_to_quat(jnp.array([math.pi, 0.0, yaw]))


def test_fold_yaw_gives_one_label_per_augmented_scene():
    """slide_block's expert pushes along a direction d with the yaw folded into [-90, 90). A yaw
    augmentation a turns the scene to direction d + a; scenes drawn at d and augmented by a
    must share one label however (d, a) splits it, which folding the augmented label by the
    half-turn period gives, and composing alone does not."""
    rng = np.random.default_rng(0)
    fold = jax.jit(jax.vmap(rd.fold_yaw, (0, None)))
    d = rng.uniform(-math.pi, math.pi, 256).astype(np.float32)
    a = rng.uniform(-math.pi / 4, math.pi / 4, 256).astype(np.float32)
    half = lambda x: np.mod(x + math.pi / 2, math.pi) - math.pi / 2  # noqa: E731 (the expert's fold)
    q_aug = jnp.stack([geo.quat_mul(geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), ai), _top_down(half(di)))
                       for di, ai in zip(d, a)])
    want = geo.quat_to_euler_bins(jnp.stack([_top_down(half(x)) for x in d + a]))
    composed = geo.quat_to_euler_bins(q_aug)
    folded = geo.quat_to_euler_bins(fold(q_aug, math.pi))
    np.testing.assert_array_equal(folded, want)
    # Without the fold, the draws whose folded yaw plus a leaves [-90, 90) are labelled a half
    # turn (36 bins) away from the label of the same scene drawn unaugmented: for the folded
    # yaw uniform over 180 degrees and a over 90, one draw in 8 (here 29 of 256).
    off = np.asarray(composed[:, 2] != want[:, 2])
    assert 0.08 < off.mean() < 0.17
    np.testing.assert_array_equal(np.mod(composed[off, 2] - want[off, 2], 72), 36)
    np.testing.assert_array_equal(composed[:, :2], want[:, :2])


def test_fold_yaw_range_and_identity():
    """Folded yaws lie in [-period / 2, period / 2); a full turn changes no bin; the x and y
    angles of a tilted orientation are kept."""
    rng = np.random.default_rng(1)
    euler = np.stack([rng.uniform(-3.0, 3.0, 64), rng.uniform(-1.4, 1.4, 64), rng.uniform(-3.1, 3.1, 64)], -1)
    q = jax.vmap(geo.euler_xyz_to_quat)(jnp.asarray(euler, jnp.float32))
    for period in (math.pi / 2, math.pi):
        e = np.asarray(jax.vmap(geo.quat_to_euler_xyz)(jax.vmap(rd.fold_yaw, (0, None))(q, period)))
        assert np.all((e[:, 2] >= -period / 2 - 1e-5) & (e[:, 2] < period / 2 + 1e-5))
        np.testing.assert_allclose(e[:, :2], euler[:, :2], atol=1e-4)
        np.testing.assert_allclose(np.mod(e[:, 2] - euler[:, 2] + 1e-3, period), 1e-3, atol=2e-4)
    np.testing.assert_array_equal(geo.quat_to_euler_bins(jax.vmap(rd.fold_yaw, (0, None))(q, 2 * math.pi)),
                                  geo.quat_to_euler_bins(q))
