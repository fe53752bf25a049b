"""The dynamic virtual camera (`cpjax.render.egocentric`) on two simulated push_buttons demos
(cpu_tiny physics, record_all, 48 x 48 cameras; conftest's record_all_demos, simulated once a worker,
tens of seconds on a small CPU) and on planted camera paths:

  - the end-effector label is where the rendered cloud has the end-effector: checked against
    the xyz channels of the very render (not against `cameras.project`, which computed it);
  - stage 2 is the same rays as stage 1 (same labels; depth x zoom where the same point wins);
  - the camera's pose: the wrist's rotation, pulled back along the optical axis, and the
    first-order follow with gain 1 - exp(-record_every / lag_substeps);
  - the raw wrist label barely moves while the virtual one does (why the camera exists);
  - EgoConfig's range checks.

Numbers: EgoConfig(size=48, fov=90) has f = 24 px per unit of x / z; one cube unit is 0.5 m
(cloud.py: SCENE_BOUNDS spans 1 m); the demos' motions are 125 substeps recorded every 25,
so T = 5 frames a keyframe.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfglib
from cpjax.render import cameras as camlib
from cpjax.render import cloud as cl
from cpjax.render import egocentric as eg
from cpjax.render import views as vw
from cpjax.render import zbuffer
from cpjax.schema import PROPRIO
from cpjax.sim import dataset

TASK = "push_buttons"
CFG = eg.EgoConfig(size=48)
_, HALF = cl.cube_frame()  # metres per cube unit (0.5)


# The demos (conftest's record_all_demos: cpu_tiny physics, every camera, 48 px) record every 25 substeps.
RECORD_EVERY = cfglib.preset("cpu_tiny").sim.control.record_every  # 25


@pytest.fixture(scope="module")
def demos(record_all_demos):
    return dataset.load_task(record_all_demos, TASK)


def _episode(d, e):
    """Demo e's valid motion frames, flattened to time order: dict of [F, ...] (F = n_keyframes T)."""
    k, t = d["motion_rgb"].shape[1:3]
    n = int(d["n_keyframes"][e]) * t
    flat = lambda a: a[e].reshape(k * t, *a.shape[3:])[:n]  # noqa: E731
    out = {name: flat(d[f"motion_{name}"]) for name in ("rgb", "depth", "intrinsics", "cam2world")}
    out["ee_pos"] = flat(d["ee_pos"])
    out["target"] = np.repeat(d["action"][e][:, None, :3], t, axis=1).reshape(k * t, 3)[:n]
    return out


@jax.jit
def _ego_video(rgb, depth, intrinsics, cam2world, ee_pos, target):
    vp = eg.virtual_poses(cam2world[:, eg.WRIST], RECORD_EVERY, CFG)
    ego = jax.lax.map(lambda a: eg.ego_frames(*a, cfg=CFG), (rgb, depth, intrinsics, cam2world, vp, ee_pos, target))
    return vp, ego


def _stage1_camera(virtual_c2w):
    """The stage-1 camera built independently of egocentric.py: a pinhole at the virtual pose
    with CFG's field of view (`cameras.dynamic_camera`), drawing up to DYN_FAR x zoom as
    ego_frames' cameras do (the far plane sets the z-buffer's depth quantum, so it must match
    for the depth images to agree bit for bit; the test checks that they do)."""
    cam = camlib.dynamic_camera(virtual_c2w, CFG.fov, CFG.size)
    return dataclasses.replace(cam, far=jnp.float32(camlib.DYN_FAR * CFG.zoom))


@pytest.fixture(scope="module")
def rendered(demos):
    """Per demo: its episode arrays, the virtual poses, ego_frames' frames, and this test's own
    stage-1 render (10 channels: xyz of the winning point in cube units first, depth 6th)."""
    out = []
    for e in range(len(demos["n_keyframes"])):
        ep = _episode(demos, e)
        vp, ego = jax.device_get(_ego_video(*(jnp.asarray(ep[k]) for k in ("rgb", "depth", "intrinsics", "cam2world",
                                                                             "ee_pos", "target"))))
        imgs = []
        for i in range(len(vp)):
            cloud = cl.to_cube(cl.fuse(ep["rgb"][i], ep["depth"][i], ep["intrinsics"][i], ep["cam2world"][i]))
            img = vw.render_views(_stage1_camera(vp[i]), cloud.xyz, cloud.rgb, cloud.valid, radius=CFG.radius).images[0]
            imgs.append(np.asarray(img))
        out.append(dict(ep=ep, vp=np.asarray(vp), ego=ego, img=np.stack(imgs)))
    return out


def test_render_is_ego_frames_stage_one(rendered):
    # The camera this module renders with is ego_frames' stage-1 camera: identical depth images.
    for r in rendered:
        np.testing.assert_array_equal(r["img"][..., 6], r["ego"].depth[:, 0])
        assert r["ego"].rgb.dtype == np.uint8 and r["ego"].rgb.shape[1:] == (2, CFG.size, CFG.size, 3)
        assert np.all((r["img"][..., 6] == zbuffer.BG_DEPTH) | (r["img"][..., 6] >= camlib.DYN_NEAR))


def test_label_is_where_the_rendered_end_effector_is(rendered):
    # Pixels whose drawn point lies within R of the tool centre point (between the fingers:
    # finger pads, a button it presses) must gather around the label uv. Tolerance: a point
    # within R = 3 cm = 0.06 cube units of the TCP, which sits >= 0.6 cube units in front of
    # the camera (12 cm pullback + the wrist camera's 11.6 cm to the TCP, more while the camera
    # lags), projects within f R / (z - R) = 24 x 0.06 / 0.54 = 2.7 px of it, and a splat
    # (radius 1) draws it up to 1 px further: 3.7 px bounds every such pixel, their centroid
    # sits nearer (measured <= 2.1 px on these demos). The label is the projection, blind to
    # occlusion: while the camera trails high above the hand, the hand hides the TCP and no
    # pixel is near it, so only frames with >= 3 such pixels count. A label in the wrong frame
    # (e.g. the TCP in world metres against a cube-unit cloud, or (row, column) for (column,
    # row)) is off by many pixels.
    r_cube = 0.03 / HALF
    checked, worst = 0, 0.0
    for r in rendered:
        ee = np.asarray(cl.normalise(jnp.asarray(r["ep"]["ee_pos"])))
        for i in range(len(ee)):
            if not r["ego"].visible[i, 0]:
                continue
            img = r["img"][i]
            hit = img[..., 6] != zbuffer.BG_DEPTH
            near = hit & (np.linalg.norm(img[..., :3] - ee[i], axis=-1) < r_cube)
            if near.sum() < 3:
                continue
            rows, cols = np.nonzero(near)
            off = float(np.hypot(cols.mean() - r["ego"].uv[i, 0, 0], rows.mean() - r["ego"].uv[i, 0, 1]))
            worst = max(worst, off)
            checked += 1
    assert checked >= 8, f"only {checked} frames show points near the end-effector"
    assert worst <= 3.0, worst


def test_stage_two_is_stage_one_magnified_about_the_target(rendered):
    # Stage 2 draws the cloud inside the zoomed box about the target, from stage 1's pose,
    # magnified zoom x about the target's projection (egocentric.digital_zoom). Built here
    # from this module's own stage-1 camera: focal lengths x zoom and the principal point
    # c' = zoom (c - uv_t) + c, uv_t the target's stage-1 pixel, so the target lands on the
    # image centre and every pixel is zoom x its offset from uv_t at stage 1. ego_frames draws
    # in the zoomed cube's frame (cloud and camera position scaled by zoom about the target:
    # the same projection, depth x zoom); this camera draws the cropped cloud in the cube
    # frame, with near / far / zoom so that the same points are in range. Pixels whose
    # projections round differently in the two frames, and z-buffer ties (keys quantise depth
    # in (far - near) / (2^18 - 2) steps, zbuffer.key_bits), may differ.
    ib, db = zbuffer.key_bits(4 * 48 * 48)
    quantum = (camlib.DYN_FAR * CFG.zoom - camlib.DYN_NEAR) / ((1 << db) - 2)
    tol = (CFG.zoom + 1) * quantum + 1e-5
    z = np.float32(CFG.zoom)
    frames = agree = hits = close = 0
    for r in rendered:
        ego, ep = r["ego"], r["ep"]
        ee = np.asarray(cl.normalise(jnp.asarray(ep["ee_pos"])))
        c = np.asarray(cl.normalise(jnp.asarray(ep["target"])))
        for i in range(len(ee)):
            cam1 = _stage1_camera(r["vp"][i])
            uv_t, z_t = (np.asarray(x) for x in camlib.project(cam1, jnp.asarray(c[i])))
            if z_t <= camlib.DYN_NEAR:
                continue
            cam2 = dataclasses.replace(cam1, focal=z * cam1.focal, centre=z * (cam1.centre - uv_t) + cam1.centre,
                                       near=jnp.float32(camlib.DYN_NEAR / CFG.zoom), far=jnp.float32(camlib.DYN_FAR))
            np.testing.assert_allclose(camlib.project(cam2, jnp.asarray(c[i]))[0], cam1.centre, atol=1e-3)
            # The label: zoom x its stage-1 offset from the target's pixel, in view only inside the box.
            uv_e, z_e = camlib.project(cam2, jnp.asarray(ee[i]))
            if z_e > camlib.DYN_NEAR:
                np.testing.assert_allclose(ego.uv[i, 1], z * (ego.uv[i, 0] - uv_t) + np.asarray(cam1.centre),
                                           rtol=1e-4, atol=1e-2)
            in_box = bool(np.all(np.abs(z * (ee[i] - c[i])) <= 1.0))
            assert bool(ego.visible[i, 1]) == (in_box and bool(camlib.visible(cam2, uv_e, z_e)))
            # The render: the same cropped cloud's points win, at zoom x their cube depth.
            cloud = cl.to_cube(cl.fuse(ep["rgb"][i], ep["depth"][i], ep["intrinsics"][i], ep["cam2world"][i]))
            inside = cloud.valid & jnp.all(jnp.abs(z * (cloud.xyz - c[i])) <= 1.0, axis=-1)
            img = np.asarray(vw.render_views(cam2, cloud.xyz, cloud.rgb, inside, radius=CFG.radius).images[0])
            hit_ref, d2 = img[..., 6] != zbuffer.BG_DEPTH, ego.depth[i, 1]
            hit2 = d2 != zbuffer.BG_DEPTH
            frames += 1
            agree += int(np.sum(hit_ref == hit2))
            both = hit_ref & hit2
            hits += int(both.sum())
            close += int(np.sum(np.abs(d2[both] - z * img[..., 6][both]) <= tol))
    size = CFG.size * CFG.size
    assert frames >= 10 and hits > 0
    assert agree >= 0.99 * frames * size, agree / (frames * size)
    assert close >= 0.99 * hits, close / hits  # measured on these demos: every pixel, both


def _rot(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _c2w(rots, pos):
    c2w = np.tile(np.eye(4, dtype=np.float32), (len(rots), 1, 1))
    c2w[:, :3, :3], c2w[:, :3, 3] = rots, pos
    return jnp.asarray(c2w, jnp.float32)


def test_virtual_poses_rotation_pullback_and_lag():
    rng = np.random.default_rng(0)
    t = 12
    rots = np.stack([_rot(rng) for _ in range(t)])
    pos = rng.uniform(-0.3, 0.3, (t, 3)) + [0.2, 0.0, 1.0]
    c2w = _c2w(rots, pos)
    target = pos - 0.12 * rots[:, :, 2]  # 12 cm back along each frame's optical axis (+z)
    # No lag: exactly the pulled-back wrist pose, rotation untouched, bottom row kept.
    vp = np.asarray(eg.virtual_poses(c2w, RECORD_EVERY, eg.EgoConfig(lag_substeps=0.0)))
    np.testing.assert_array_equal(vp[:, :3, :3], np.asarray(c2w)[:, :3, :3])
    np.testing.assert_allclose(vp[:, :3, 3], target, atol=1e-6)
    np.testing.assert_array_equal(vp[:, 3], np.tile([0, 0, 0, 1], (t, 1)))
    # Lag: the rotation still follows at once; the position starts at frame 0's target.
    cfg = eg.EgoConfig()
    vp = np.asarray(eg.virtual_poses(c2w, RECORD_EVERY, cfg))
    np.testing.assert_array_equal(vp[:, :3, :3], np.asarray(c2w)[:, :3, :3])
    np.testing.assert_allclose(vp[0, :3, 3], target[0], atol=1e-6)
    # A step of the target at frame 4 (the hand jumps 30 cm, rotation fixed): the camera
    # closes a fraction g = 1 - exp(-25 / 200) = 0.1175 of the gap each frame, so the gap
    # after frame j >= 4 is (1 - g)^(j - 3) of the step.
    g = cfg.follow_gain(RECORD_EVERY)
    assert g == pytest.approx(1.0 - math.exp(-RECORD_EVERY / 200.0))
    a, b = np.array([0.3, 0.1, 1.2]), np.array([0.3, -0.2, 1.2])
    rot = _rot(rng)
    step = np.where(np.arange(t)[:, None] < 4, a, b)
    vp = np.asarray(eg.virtual_poses(_c2w(np.stack([rot] * t), step), RECORD_EVERY, cfg))
    pa, pb = a - 0.12 * rot[:, 2], b - 0.12 * rot[:, 2]
    np.testing.assert_allclose(vp[:4, :3, 3], np.tile(pa, (4, 1)), atol=1e-6)
    expect = pb + (pa - pb) * (1.0 - g) ** (np.arange(4, t) - 3)[:, None]
    np.testing.assert_allclose(vp[4:, :3, 3], expect, atol=1e-5)
    # The lag is in substeps, not frames: recorded every 50 substeps, 2 frames close the gap
    # as much as 4 frames recorded every 25.
    vp50 = np.asarray(eg.virtual_poses(_c2w(np.stack([rot] * t), step), 2 * RECORD_EVERY, cfg))
    np.testing.assert_allclose(vp50[5, :3, 3], vp[7, :3, 3], atol=1e-5)


def test_raw_wrist_label_barely_moves_virtual_label_does(demos, rendered):
    # The motivation: the wrist camera rides on the hand, so the TCP projects to one pixel
    # all demo long (up to float rounding and the fingers' small sway of the TCP, as images
    # and end-effector are of one instant), while the virtual camera's lag moves the label
    # across the image (several pixels at 48 px). 3x is the margin.
    wf = jax.jit(jax.vmap(lambda *a: eg.wrist_frame(*a, cfg=CFG)))
    for r in rendered:
        ep = r["ep"]
        w = jax.device_get(wf(ep["rgb"][:, eg.WRIST], ep["depth"][:, eg.WRIST], ep["intrinsics"][:, eg.WRIST],
                              ep["cam2world"][:, eg.WRIST], ep["ee_pos"]))
        assert np.all(w.visible) and np.all(r["ego"].visible[:, 0])
        spread = lambda uv: float(np.sqrt(np.mean(np.sum((uv - uv.mean(0)) ** 2, -1))))  # noqa: E731
        sw, sv = spread(w.uv), spread(r["ego"].uv[:, 0])
        assert sw < 2.0 and sv > 3.0 * sw, (sw, sv)
        # At rest (most frames) the wrist label is one pixel to 0.5 px.
        med = np.median(w.uv, 0)
        assert np.mean(np.all(np.abs(w.uv - med) < 0.5, -1)) >= 0.6
        # The frame's format: at its own size, the raw depth in cube units, -1 where no hit.
        d = ep["depth"][:, eg.WRIST]
        np.testing.assert_allclose(w.depth, np.where(d > 0, d / HALF, zbuffer.BG_DEPTH), rtol=1e-6)
        np.testing.assert_array_equal(w.rgb, ep["rgb"][:, eg.WRIST])
    # Resized to half: uv scales about pixel centres, depth samples the nearest source pixel.
    half_cfg = eg.EgoConfig(size=24)
    ep = rendered[0]["ep"]
    a = (ep["rgb"][0, eg.WRIST], ep["depth"][0, eg.WRIST], ep["intrinsics"][0, eg.WRIST], ep["cam2world"][0, eg.WRIST],
         ep["ee_pos"][0])
    full, small = eg.wrist_frame(*a, cfg=CFG), eg.wrist_frame(*a, cfg=half_cfg)
    assert small.rgb.shape == (24, 24, 3) and small.depth.shape == (24, 24)
    np.testing.assert_allclose(small.uv, (np.asarray(full.uv) + 0.5) * 0.5 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(small.depth, np.asarray(full.depth)[1::2, 1::2])


def test_look_offset_turns_each_video_by_a_fixed_bounded_rotation():
    rng = np.random.default_rng(3)
    t = 6
    rots = np.stack([_rot(rng) for _ in range(t)])
    c2w = _c2w(rots, rng.uniform(-0.3, 0.3, (t, 3)) + [0.2, 0.0, 1.0])
    plain = np.asarray(eg.virtual_poses(c2w, RECORD_EVERY, eg.EgoConfig()))
    cfg = eg.EgoConfig(look=10.0)
    with pytest.raises(ValueError, match="look > 0 needs the video's key"):
        eg.virtual_poses(c2w, RECORD_EVERY, cfg)
    angles = []
    for episode in range(20):
        vp = np.asarray(eg.virtual_poses(c2w, RECORD_EVERY, cfg, eg.video_key(episode)))
        # The position is the plain chase camera's: the turn is about the camera's own centre.
        np.testing.assert_allclose(vp[:, :3, 3], plain[:, :3, 3], atol=1e-6)
        # One rotation R for the whole video, in the camera's frame: wrist rot @ R.
        r = np.einsum("tji,tjk->tik", rots, vp[:, :3, :3])
        np.testing.assert_allclose(r, np.broadcast_to(r[0], r.shape), atol=1e-5)
        np.testing.assert_allclose(r[0] @ r[0].T, np.eye(3), atol=1e-5)
        # R = Rx(a) Ry(b): its third column is the new optical axis (sin b, -sin a cos b, cos a cos b).
        b = np.degrees(np.arcsin(r[0][0, 2]))
        a = np.degrees(np.arctan2(-r[0][1, 2], r[0][2, 2]))
        assert abs(a) <= 10.0 + 1e-3 and abs(b) <= 10.0 + 1e-3
        angles.append((a, b))
        # Reproducible: the same episode gives the same turn.
        again = np.asarray(eg.virtual_poses(c2w, RECORD_EVERY, cfg, eg.video_key(episode)))
        np.testing.assert_array_equal(vp, again)
    angles = np.array(angles)
    # Spread over the range (uniform on [-10, 10]: std 5.8 degrees), different per episode.
    assert np.all(angles.std(0) > 3.0) and len(np.unique(np.round(angles, 4), axis=0)) == 20


@pytest.mark.parametrize("field, value", [
    ("look", -1.0), ("look", 50.0), ("look", float("nan")), ("size", 4), ("size", 2048), ("fov", 0.0), ("fov", 180.0), ("fov", float("nan")), ("pullback", -0.01),
    ("pullback", float("inf")), ("lag_substeps", -1.0), ("lag_substeps", float("nan")), ("zoom", 0.5),
    ("zoom", float("inf")), ("radius", -1), ("radius", 5),
])
def test_config_rejects_out_of_range_fields(field, value):
    with pytest.raises(ValueError, match=rf"egocentric config: {field} must be"):
        eg.EgoConfig(**{field: value})


def test_config_accepts_its_edges():
    # No pullback, no lag, no zoom, a 1-pixel splat: all legal (the lag's gain is then 1).
    cfg = eg.EgoConfig(size=8, pullback=0.0, lag_substeps=0.0, zoom=1.0, radius=0)
    assert cfg.follow_gain(RECORD_EVERY) == 1.0
    assert hash(cfg) == hash(eg.EgoConfig(size=8, pullback=0.0, lag_substeps=0.0, zoom=1.0, radius=0))


def test_motion_frames_are_of_one_instant(demos):
    # The wrist camera is rigid on the hand, so the tool centre point (recorded from qpos) sits
    # at one place in the wrist camera's frame (recorded from the rendered poses) in every
    # frame, to float rounding. Rendering from poses one substep behind qpos, as a step leaves
    # them, moved it by up to ~1 cm on fast motions; this pins the recomputed kinematics.
    # Proprioception is of the same instant: its hand position is the end-effector's and its
    # keyframe index is the motion's.
    for e in range(len(demos["n_keyframes"])):
        fr = _episode(demos, e)
        c2w = fr["cam2world"][:, eg.WRIST]
        in_cam = np.einsum("fij,fj->fi", np.linalg.inv(c2w), np.c_[fr["ee_pos"], np.ones(len(c2w))])[:, :3]
        assert np.ptp(in_cam, axis=0).max() < 1e-4, np.ptp(in_cam, axis=0)
        t = demos["motion_rgb"].shape[2]
        n = int(demos["n_keyframes"][e])
        proprio = demos["motion_proprio"][e, :n]  # [n, T, 11]
        np.testing.assert_allclose(proprio[..., PROPRIO["hand_pos"]], demos["ee_pos"][e, :n], atol=1e-6)
        np.testing.assert_array_equal(proprio[..., PROPRIO["keyframe"]][..., 0], np.repeat(np.arange(n)[:, None], t, 1))
