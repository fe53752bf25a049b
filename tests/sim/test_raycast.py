"""Ray-cast cameras: depth/segmentation parity with MuJoCo C's mj_ray, camera geometry, shading.

The test world puts one geom of every supported primitive on the table (two of them on a free
body that each state turns), a floating finite plane, and the arm in random joint configurations.
States come from MuJoCo C's mj_forward and travel to MJX with put_data, so both sides see the
very same poses.
"""

import contextlib
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from cpjax import geometry as geo
from cpjax.sim import raycast, robot, scene

SIZE = 48  # small images keep the Python mj_ray loop (4 * 48 * 48 rays a state) quick
NC = scene.NO_CONTACT

TASK_XML = f"""
<body name="obj_box" pos="0.12 -0.2 0.80" euler="0 0 0.5">
  <geom name="box" type="box" size="0.04 0.03 0.048" rgba="0.8 0.2 0.2 1" {NC}/>
</body>
<body name="obj_sphere" pos="0.3 0.02 0.792">
  <geom name="sphere" type="sphere" size="0.04" rgba="0.2 0.7 0.2 1" {NC}/>
</body>
<body name="obj_capsule" pos="0.05 0.22 0.785" euler="0 1.5708 0.4">
  <geom name="capsule" type="capsule" size="0.03 0.07" rgba="0.2 0.3 0.8 1" {NC}/>
</body>
<body name="obj_cylinder" pos="0.38 -0.24 0.80" euler="0.2 0 0">
  <geom name="cylinder" type="cylinder" size="0.035 0.045" rgba="0.8 0.7 0.1 1" {NC}/>
</body>
<body name="obj_ellipsoid" pos="0.48 0.2 0.80" euler="0.3 0.2 0">
  <geom name="ellipsoid" type="ellipsoid" size="0.07 0.035 0.045" rgba="0.6 0.2 0.7 1" {NC}/>
</body>
<body name="obj_free" pos="0.25 0.3 0.9">
  <freejoint name="obj_free"/>
  <geom name="free_box" type="box" size="0.03 0.05 0.02" rgba="0.1 0.7 0.7 1" {NC}/>
  <geom name="free_cyl" type="cylinder" pos="0 0 0.05" size="0.02 0.03" rgba="0.9 0.5 0.1 1" {NC}/>
</body>
<geom name="mat" type="plane" pos="0.55 -0.05 0.95" euler="0.5 -0.4 0" size="0.08 0.06 0.01"
      rgba="0.9 0.9 0.9 1" {NC}/>
"""


LOOKING_UP = np.array([0.0, 0.0, 0.0, -0.07, 0.0, 2.5, 0.785], np.float32)  # wrist camera: wall and sky


def _state(world, seed, arm_q=None):
    """MuJoCo C data for a random (or given) arm configuration and a random free-body pose."""
    rng = np.random.default_rng(seed)
    m = world.mj_model
    dc = mujoco.MjData(m)
    dc.qpos[:] = world.home_qpos
    q = robot.Q_HOME + rng.uniform(-0.6, 0.6, robot.N_ARM) if arm_q is None else arm_q
    dc.qpos[world.arm_qadr] = np.clip(q, robot.Q_MIN, robot.Q_MAX)
    dc.qpos[world.finger_qadr] = rng.uniform(0.0, robot.FINGER_MAX, 2)
    adr = world.joint_qadr("obj_free")
    dc.qpos[adr : adr + 3] = (0.25 + rng.uniform(-0.05, 0.05), 0.3, 0.9)
    q = rng.normal(size=4)
    dc.qpos[adr + 3 : adr + 7] = q / np.linalg.norm(q)
    mujoco.mj_forward(m, dc)
    return dc


@pytest.fixture(scope="module")
def world():
    return scene.build_world(TASK_XML, cfg=scene.SceneConfig(image_size=SIZE))


@pytest.fixture(scope="module")
def states(world):
    cs = [_state(world, 0), _state(world, 1), _state(world, 2, LOOKING_UP)]
    with contextlib.redirect_stdout(io.StringIO()):
        ds = [mjx.put_data(world.mj_model, c, impl="jax") for c in cs]
    return cs, ds


@pytest.fixture(scope="module")
def frames(world, states):
    return [jax.device_get(raycast.render(world, d)) for d in states[1]]


@pytest.fixture(scope="module")
def shadowed(world, states):
    return jax.device_get(raycast.render(world, states[1][0], shadows=True))


def _mj_ray_frames(world, dc):
    """(z-depth (4, H, W), geom id (4, H, W)) from mj_ray through every pixel centre."""
    m = world.mj_model
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # group 3 is collision-only
    depth = np.zeros((4, SIZE, SIZE))
    seg = np.full((4, SIZE, SIZE), -1)
    gid = np.zeros(1, np.int32)
    cols, rows = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    pix = np.stack([cols, rows, np.ones_like(cols)], -1).reshape(-1, 3)
    for c, cam in enumerate(world.cam_ids):
        rot = dc.cam_xmat[cam].reshape(3, 3) @ geo.MJ_TO_CV.astype(np.float64)
        # Camera-frame rays with z = 1, so mj_ray's distance (in units of |vec|) is z-depth.
        rays = pix @ np.linalg.inv(world.intrinsics[c].astype(np.float64)).T @ rot.T
        for r, vec in enumerate(rays):
            x = mujoco.mj_ray(m, dc, dc.cam_xpos[cam], vec, group, 1, -1, gid)
            if x >= 0:
                depth[c].flat[r], seg[c].flat[r] = x, gid[0]
    return depth, seg


@pytest.mark.parametrize("k", [0, 1, 2])
def test_depth_and_seg_match_mj_ray(world, states, frames, k):
    ref_depth, ref_seg = _mj_ray_frames(world, states[0][k])
    f = frames[k]
    hit, ref_hit = f.seg >= 0, ref_seg >= 0
    # float32 vs float64 may flip a ray that grazes a silhouette within ~1e-6 m: allow a few
    # such pixels out of 9216 (none seen in 6 states), and require agreement everywhere else.
    # The depth error seen is ~3 um at most.
    mismatch = hit != ref_hit
    assert mismatch.sum() <= 3, np.argwhere(mismatch)
    both = hit & ref_hit
    err = np.abs(f.depth - ref_depth)[both]
    assert err.max() < 1e-3, err.max()
    assert np.all(f.depth[~hit] == 0)
    # Geom ids may differ only on coincident surfaces: consecutive arm links of equal radius
    # share their hemispherical caps exactly, and either id is right there. So where ids
    # differ, both hits must lie on the same surface point (10 um, vs 1 mm above).
    diff = both & (f.seg != ref_seg)
    assert np.all(np.abs(f.depth - ref_depth)[diff] < 1e-5)
    if k == 2:  # the raised wrist camera looks over the front wall: misses are covered
        assert (~ref_hit[3]).sum() > 100


def test_all_primitive_types_in_view(world, frames):
    types = {int(world.mj_model.geom_type[g]) for f in frames for g in np.unique(f.seg) if g >= 0}
    assert set(raycast.SUPPORTED_TYPES) <= types, types


def test_cast_matches_mj_ray_from_anywhere(world, states):
    """Random rays, many starting inside solids or under planes: mj_ray's semantics (exit
    surface from inside, one-sided planes) hold for every intersector, not only camera rays."""
    dc, d = states[0][0], states[1][0]
    m = world.mj_model
    rng = np.random.default_rng(3)
    centres = dc.geom_xpos[world.render_geoms]
    origins = np.concatenate(
        [
            centres[rng.integers(len(centres), size=1500)] + rng.normal(0, 0.02, (1500, 3)),
            rng.uniform([-0.6, -0.8, -0.2], [0.9, 0.8, 1.8], (1500, 3)),
        ]
    )
    dirs = rng.normal(size=origins.shape) * rng.uniform(0.2, 3.0, (len(origins), 1))
    dist, gid = jax.jit(lambda o, v: raycast.cast(world, d, o, v))(jnp.asarray(origins, jnp.float32), jnp.asarray(dirs, jnp.float32))
    dist, gid = np.asarray(dist), np.asarray(gid)
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    out = np.zeros(1, np.int32)
    ref, ref_gid = np.zeros(len(origins)), np.zeros(len(origins), int)
    for i, (o, v) in enumerate(zip(origins, dirs)):
        ref[i] = mujoco.mj_ray(m, dc, o, v, group, 1, -1, out)
        ref_gid[i] = out[0]
    ref_hit = ref >= 0
    assert np.sum((dist >= 0) != ref_hit) <= 2
    both = (dist >= 0) & ref_hit
    err = np.abs(dist - ref) * np.linalg.norm(dirs, axis=1)  # metres
    assert np.max(err[both]) < 1e-3
    # From inside the table base a ray may leave through its top, which is also the table's
    # bottom face (and its bottom lies on the floor): either id is right, at the same point.
    assert np.all(err[both & (gid != ref_gid)] < 1e-5)


def test_plane_is_one_sided_and_finite_where_sized():
    """mj_ray's plane: hit only from the +z side; |x| <= size[0] and |y| <= size[1] unless
    that size is 0 (infinite). A ray from z = 1 straight down meets z = 0 at t = 1."""
    o = (jnp.array([0.5, 0.5, 0.5, 0.5]), jnp.zeros(4), jnp.array([1.0, 1.0, -1.0, 1.0]))
    v = (jnp.zeros(4), jnp.zeros(4), jnp.array([-1.0, -1.0, 1.0, -2.0]))
    s = (jnp.array([0.0, 0.4, 0.0, 0.6]), jnp.array([0.0, 0.4, 0.0, 0.6]), jnp.zeros(4))
    t = np.asarray(raycast._hit_plane(o, v, s))
    np.testing.assert_allclose(t, [1.0, np.inf, np.inf, 0.5])


def test_projection_hits_the_sphere(world, states, frames):
    """The sphere's centre projected with K and cam2world lands on sphere pixels, and the depth
    there is the distance to the sphere's front point: |c - o| - r along a ray through c,
    times that ray's z per unit length (c_z / |c - o|)."""
    sphere = world.geom("sphere")
    r = float(world.mj_model.geom_size[sphere, 0])
    for dc, f in zip(states[0], frames):
        centre = jnp.asarray(dc.geom_xpos[sphere], jnp.float32)
        for c in range(3):  # static cameras; the wrist one may not see it
            uv, z = geo.project(f.K[c], f.cam2world[c], centre)
            col, row = int(uv[0]), int(uv[1])
            assert 0 <= row < SIZE and 0 <= col < SIZE
            assert f.seg[c, row, col] == sphere
            dist = np.linalg.norm(dc.geom_xpos[sphere] - f.cam2world[c, :3, 3])
            expect = (dist - r) * float(z) / dist
            assert abs(f.depth[c, row, col] - expect) < 0.005  # pixel-centre offset on the curve


def test_camera_poses_follow_opencv(world, states):
    dc, d = states[0][0], states[1][0]
    k, c2w = raycast.camera_poses(world, d)
    assert k.shape == (4, 3, 3) and c2w.shape == (4, 4, 4)
    for c, cam in enumerate(world.cam_ids):
        r = np.asarray(c2w[c, :3, :3])
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(r) > 0
        # OpenCV z is MuJoCo's -z (the viewing direction), y is MuJoCo's -y (down).
        mj = dc.cam_xmat[cam].reshape(3, 3)
        np.testing.assert_allclose(r[:, 2], -mj[:, 2], atol=1e-5)
        np.testing.assert_allclose(r[:, 1], -mj[:, 1], atol=1e-5)
        np.testing.assert_allclose(c2w[c, :3, 3], dc.cam_xpos[cam], atol=1e-5)


def test_ranges_and_no_nan(world, frames, shadowed):
    for f in frames + [shadowed]:
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (4, SIZE, SIZE, 3)
        assert f.depth.dtype == np.float32 and f.seg.dtype == np.int32
        assert np.all(np.isfinite(f.depth)) and np.all(f.depth >= 0)
        assert np.all((f.seg >= -1) & (f.seg < world.mj_model.ngeom))
        assert np.all(np.isfinite(f.K)) and np.all(np.isfinite(f.cam2world))
        assert f.rgb.max() > 0


def test_brighter_where_facing_the_sun(world, states, frames):
    """On the sphere (one colour, no texture), pixels whose normal faces the directional light
    are brighter than those facing away: Lambert adds diffuse * cos there."""
    sphere = world.geom("sphere")
    m = world.mj_model
    to_sun = -m.light_dir[0] / np.linalg.norm(m.light_dir[0])
    dc, f = states[0][0], frames[0]
    lit, dark = [], []
    for c in range(4):
        mask = f.seg[c] == sphere
        if not mask.any():
            continue
        pts = np.asarray(geo.unproject_depth(f.K[c], f.cam2world[c], jnp.asarray(f.depth[c])))[mask]
        n = (pts - dc.geom_xpos[sphere]) / np.linalg.norm(pts - dc.geom_xpos[sphere], axis=1, keepdims=True)
        cos = n @ to_sun
        g = f.rgb[c][mask][:, 1].astype(float)  # green sphere
        lit += list(g[cos > 0.7])
        dark += list(g[cos < 0.1])
    assert len(lit) > 5 and len(dark) > 2
    assert np.mean(lit) > np.mean(dark) + 40


def test_shadows_only_darken(world, states, frames, shadowed):
    """Shadow rays remove the sun's term and nothing else: geometry is unchanged, no pixel gets
    brighter, and some table pixels (under objects and the arm) get darker."""
    f = frames[0]
    np.testing.assert_array_equal(shadowed.seg, f.seg)
    np.testing.assert_allclose(shadowed.depth, f.depth, atol=1e-5)  # other fusion, same math
    assert np.all(shadowed.rgb.astype(int) <= f.rgb.astype(int))
    table = f.seg == world.geom("table")
    darker = (shadowed.rgb.astype(int).sum(-1) < f.rgb.astype(int).sum(-1) - 30) & table
    assert darker.sum() > 10


def test_checker_texture_on_table(world, frames):
    """The table (one colour) shows two brightness levels, CHECKER_DARK apart, from its checker."""
    f = frames[0]
    table = f.seg[0] == world.geom("table")
    red = f.rgb[0][table][:, 0].astype(float)
    hi, lo = np.percentile(red, 90), np.percentile(red, 10)
    assert lo < hi * (1 - (1 - raycast.CHECKER_DARK) / 2)


def test_colour_override_and_camera_subset(world, states, frames):
    """geom_rgba swaps colours with no recompilation; cams=(3,) equals the 4-camera render's
    wrist frame; vmap over two environments equals per-environment renders."""
    d0, d1 = states[1][:2]
    rgba = jnp.asarray(raycast._static(world).rgba)
    box = world.geom("box")
    n_compiled = raycast.render._cache_size()
    red = jax.device_get(raycast.render(world, d0, rgba.at[box].set(jnp.array([1.0, 0.0, 0.0, 1.0]))))
    blue = jax.device_get(raycast.render(world, d0, rgba.at[box].set(jnp.array([0.0, 0.0, 1.0, 1.0]))))
    assert raycast.render._cache_size() == n_compiled + 1  # one compile for "with geom_rgba"
    mask = red.seg == box
    assert mask.sum() > 10
    assert np.all(red.rgb[mask][:, 0] >= red.rgb[mask][:, 2]) and np.all(blue.rgb[mask][:, 2] >= blue.rgb[mask][:, 0])
    np.testing.assert_array_equal(red.rgb[~mask], blue.rgb[~mask])

    wrist = jax.device_get(raycast.render_wrist(world, d1))
    assert wrist.rgb.shape == (1, SIZE, SIZE, 3)
    np.testing.assert_array_equal(wrist.seg[0], frames[1].seg[3])
    np.testing.assert_allclose(wrist.depth[0], frames[1].depth[3], atol=1e-6)

    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), d0, d1)
    both = jax.device_get(jax.jit(jax.vmap(lambda d: raycast.render(world, d, cams=raycast.WRIST, tile_rows=8)))(batch))
    np.testing.assert_array_equal(both.seg[1, 0], frames[1].seg[3])
    np.testing.assert_allclose(both.depth[0, 0], frames[0].depth[3], atol=1e-5)


def test_strided_render_casts_the_full_frames_kept_pixels(world, states, frames):
    """stride=2 casts every other row and column's ray and nothing else: the frames are the
    stride-1 frames sliced [::2, ::2], and K maps each kept pixel's centre (2i + 0.5 of the
    full image, i + 0.5 of the strided one) to the ray it had (geometry.strided_intrinsics);
    the evaluation of the dual-stream variants records motions this way (sim.record_stride)."""
    half = jax.device_get(raycast.render(world, states[1][1], stride=2))
    full = frames[1]
    assert half.rgb.shape == (4, SIZE // 2, SIZE // 2, 3)
    np.testing.assert_array_equal(half.seg, full.seg[:, ::2, ::2])
    np.testing.assert_array_equal(half.rgb, full.rgb[:, ::2, ::2])
    np.testing.assert_allclose(half.depth, full.depth[:, ::2, ::2], atol=1e-6)
    np.testing.assert_array_equal(half.cam2world, full.cam2world)
    # Pixel (u, v) = (2i + 0.5, 2j + 0.5) of the full camera and (i + 0.5, j + 0.5) of the
    # strided one are the same ray: K_full^-1 (u, v, 1) = K_half^-1 (i + 0.5, j + 0.5, 1).
    i, j = np.meshgrid(np.arange(SIZE // 2) + 0.5, np.arange(SIZE // 2) + 0.5)
    pix = np.stack([i.ravel(), j.ravel(), np.ones(i.size)])
    for c in range(4):
        ray_half = np.linalg.inv(half.K[c].astype(np.float64)) @ pix
        ray_full = np.linalg.inv(full.K[c].astype(np.float64)) @ (pix * [[2], [2], [1]] - [[0.5], [0.5], [0]])
        np.testing.assert_allclose(ray_half, ray_full, atol=1e-6)
    with pytest.raises(ValueError, match="stride 5 must divide the image size 48"):
        raycast.render(world, states[1][1], stride=5)
