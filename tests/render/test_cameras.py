"""Virtual cameras: hand-derived projections, pixel -> 3D -> pixel for every camera type, parity
of the dynamic camera with the simulator's pinhole, and the zoom's geometry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import geometry as geo
from cpjax import render as rd

SIZE = 32
_project_set = jax.jit(jax.vmap(rd.project, (0, None)))
_unproject_set = jax.jit(jax.vmap(rd.unproject, (0, 0, 0)))


def _wrist_pose():
    return geo.look_at((0.35, 0.1, 1.3), (0.2, -0.05, 0.78), up=(1.0, 0.0, 0.0))


def _all_cameras():
    st = rd.static_cameras(SIZE)
    return {
        "static": st,
        "zoomed": rd.zoom(st, jnp.array([0.2, -0.3, -0.4]), 4.0),
        "dynamic": rd.stack_cameras([rd.dynamic_camera(_wrist_pose(), 90.0, SIZE)]),
    }


def test_static_views_hand_derived():
    # Size 224: fx = 112, cx = 111.5. Cube point (0.5, 0.25, -0.5):
    #   top   (columns +x, rows -y, eye z = 1):  u = 56 + 111.5, v = -28 + 111.5, depth 1.5
    #   front (columns +y, rows -z, eye x = 1):  u = 28 + 111.5, v = 56 + 111.5, depth 0.5
    #   right (columns -x, rows -z, eye y = 1):  u = -56 + 111.5, v = 56 + 111.5, depth 0.75
    uv, depth = _project_set(rd.static_cameras(224), jnp.array([0.5, 0.25, -0.5]))
    np.testing.assert_allclose(uv, [[167.5, 83.5], [139.5, 167.5], [55.5, 167.5]], atol=1e-4)
    np.testing.assert_allclose(depth, [1.5, 0.5, 0.75], atol=1e-6)
    # The cube's faces span the image edges exactly: x_cam = -1 -> u = -0.5, +1 -> W - 0.5.
    uv, _ = _project_set(rd.static_cameras(224), jnp.array([-1.0, 1.0, 0.0]))
    np.testing.assert_allclose(uv[0], [-0.5, -0.5], atol=1e-4)


@pytest.mark.parametrize("camera_type", ["static", "zoomed", "dynamic"])
def test_pixel_to_3d_to_pixel(camera_type):
    cams = _all_cameras()[camera_type]
    v = cams.num_views
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.5, SIZE - 0.5, (v, 500, 2)).astype(np.float32)
    lo, hi = np.asarray(cams.near), np.asarray(cams.far)
    depth = rng.uniform(np.maximum(lo, 0.05)[:, None], np.minimum(hi, 3.0)[:, None], (v, 500)).astype(np.float32)
    pts = _unproject_set(cams, jnp.asarray(uv), jnp.asarray(depth))  # [V, 500, 3] cube frame
    back, d = jax.vmap(rd.project)(cams, pts)
    assert np.max(np.abs(np.asarray(back) - uv)) < 0.5
    assert np.max(np.abs(np.asarray(back) - uv)) < 1e-2  # in fact, float rounding only
    np.testing.assert_allclose(d, depth, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("camera_type", ["static", "zoomed", "dynamic"])
def test_rendered_pixel_to_3d_to_pixel(camera_type):
    """A render's pixel with its depth channel unprojects to a 3D point lying on that pixel:
    within 0.5 px of its centre, and within 0.5 px of where the winning point projects."""
    cams = _all_cameras()[camera_type]
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform(-1.0, 1.0, (3000, 3)), jnp.float32)
    render = jax.jit(jax.vmap(lambda c: rd.render(c, pts, pts, jnp.ones(3000, bool), radius=0)))
    img = np.asarray(render(cams))  # [V, H, W, 3 xyz + depth]
    rows, cols = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    centres = np.stack([cols, rows], -1).astype(np.float32)
    for v in range(cams.num_views):
        cam = rd.camera_at(cams, v)
        hit = img[v, ..., 3] != rd.BG_DEPTH
        assert hit.sum() > 20
        p3 = rd.unproject(cam, jnp.asarray(centres[hit]), jnp.asarray(img[v, ..., 3][hit]))
        uv, _ = rd.project(cam, p3)
        assert np.max(np.abs(np.asarray(uv) - centres[hit])) < 0.5
        uv_winner, _ = rd.project(cam, jnp.asarray(img[v, ..., :3][hit]))
        assert np.max(np.abs(np.asarray(uv_winner) - np.asarray(uv))) <= 0.5 + 1e-4


def test_dynamic_camera_matches_simulator_pinhole():
    # Same pose and field of view as a simulator camera: the simulator's uv (centres at +0.5)
    # minus 0.5, and depth in cube units = metres / 0.5.
    c2w = _wrist_pose()
    cam = rd.dynamic_camera(c2w, 75.0, SIZE)
    K = geo.intrinsics(75.0, SIZE, SIZE)
    world = jnp.asarray(np.random.default_rng(2).uniform((-0.2, -0.4, 0.75), (0.6, 0.4, 1.1), (200, 3)), jnp.float32)
    uv_sim, z_sim = geo.project(jnp.asarray(K), jnp.asarray(c2w), world)
    uv, z = rd.project(cam, rd.normalise(world))
    np.testing.assert_allclose(uv, uv_sim - 0.5, atol=2e-3)
    np.testing.assert_allclose(z, z_sim / 0.5, rtol=1e-5)


def test_fused_points_land_on_their_pixel_centres():
    # fuse (simulator convention) then project with the same camera as a VirtualCamera:
    # every hit lands on integer (column, row).
    c2w = _wrist_pose()
    K = geo.intrinsics(60.0, SIZE, SIZE)
    depth = np.full((1, SIZE, SIZE), 0.5, np.float32)
    depth[0, :4] = 0.0  # no hit
    cloud = rd.fuse(np.zeros((1, SIZE, SIZE, 3), np.uint8), depth, K[None], c2w[None], bounds=None)
    cam = rd.pinhole_camera(K, c2w, SIZE, SIZE)
    uv, _ = rd.project(cam, rd.normalise(cloud.xyz))
    rows, cols = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    grid = np.stack([cols, rows], -1).reshape(-1, 2)
    ok = np.asarray(cloud.valid)
    assert ok.sum() == SIZE * (SIZE - 4)
    np.testing.assert_allclose(np.asarray(uv)[ok], grid[ok], atol=2e-3)


def test_zoom_centres_the_point_and_spans_its_box():
    st = rd.static_cameras(SIZE)
    p = jnp.array([0.3, -0.2, 0.1])
    zc = rd.zoom(st, p, 4.0)
    uv, depth = _project_set(zc, p)
    np.testing.assert_allclose(uv, np.full((3, 2), (SIZE - 1) / 2.0), atol=1e-4)
    np.testing.assert_allclose(depth, [1.0, 1.0, 1.0], atol=1e-5)  # mid-box: the eye sits 1 zoomed unit away
    # The box has half-side 1 / 4: p + 0.25 x lands on the top view's right edge.
    uv, _ = rd.project(rd.camera_at(zc, 0), p + jnp.array([0.25, 0.0, 0.0]))
    np.testing.assert_allclose(uv[0], SIZE - 0.5, atol=1e-3)
    # The defining property (RVT-2's re-render): the zoomed cameras see the cloud s (x - p).
    x = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (50, 3)), jnp.float32)
    for a, b in zip(_project_set(zc, x), _project_set(st, 4.0 * (x - p))):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_bad_camera_arguments():
    with pytest.raises(ValueError, match="size"):
        rd.static_cameras(1)
    with pytest.raises(ValueError, match="fov"):
        rd.dynamic_camera(np.eye(4), 180.0)
    with pytest.raises(ValueError, match="wrist_cam2world"):
        rd.dynamic_camera(np.eye(3))
    with pytest.raises(ValueError, match="scale"):
        rd.zoom(rd.static_cameras(8), jnp.zeros(3), 0.0)
    with pytest.raises(ValueError, match="point"):
        rd.zoom(rd.static_cameras(8), jnp.zeros(2), 2.0)
    with pytest.raises(ValueError, match="image size"):
        rd.stack_cameras([rd.static_cameras(8), rd.static_cameras(16)])
