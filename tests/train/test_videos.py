"""Egocentric video datasets (`cpjax.train.videos`) from two simulated push_buttons demos
(cpu_tiny physics, record_all, 48 x 48 cameras; conftest's record_all_demos, simulated once a worker,
tens of seconds on a small CPU), rendered once at EgoConfig(size=48) and shared:

  - ensure_videos writes a checksummed dataset with the fields and shapes of the module
    docstring, reuses it, and refuses another config, a task it lacks, and demos without
    motion frames;
  - a video's frames are the demo's motion frames in time order (ee_pos, keyframe index and
    the virtual camera's rotation match the demo's frame by frame; padding is never visible);
  - load_clips: shapes, the clip order (two stages a demo, virtual; one, wrist), value ranges,
    episode ranges, and resizing that keeps the labels on the same spot.

Numbers: each motion is 125 substeps recorded every 25, so T = 5 frames a keyframe; the demos
pad to K = 6 keyframes, so F = K T = 30 frames, and both demos use 4 keyframes: 20 valid.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfglib
from cpjax.errors import BadInput
from cpjax.render import cameras as camlib
from cpjax.render import egocentric as eg
from cpjax.render import zbuffer
from cpjax.sim import dataset
from cpjax.train import videos

TASK = "push_buttons"
CFG = eg.EgoConfig(size=48)
S = CFG.size


# The demos (conftest's record_all_demos: cpu_tiny physics, every camera, 48 px) record every 25 substeps.
RECORD_EVERY = cfglib.preset("cpu_tiny").sim.control.record_every  # 25


@pytest.fixture(scope="module")
def demos_root(record_all_demos):
    return record_all_demos


@pytest.fixture(scope="module")
def demos(demos_root):
    return dataset.load_task(demos_root, TASK)


@pytest.fixture(scope="module")
def made(demos_root, tmp_path_factory):
    """(the video dataset's path, the progress calls of making it)."""
    calls = []
    root = videos.ensure_videos(tmp_path_factory.mktemp("videos") / "ego", demos_root, (TASK,), CFG, RECORD_EVERY,
                                progress=lambda task, n: calls.append((task, n)))
    return root, calls


@pytest.fixture(scope="module")
def vids(made):
    return dataset.load_task(made[0], TASK, verify=True)  # every shard's sha256 against the manifest


def _shapes(e, k, t):
    f = k * t
    return {
        "rgb": ("uint8", (e, 2, f, S, S, 3)), "depth": ("float32", (e, 2, f, S, S)), "uv": ("float32", (e, 2, f, 2)),
        "visible": ("bool", (e, 2, f)), "wrist_rgb": ("uint8", (e, f, S, S, 3)), "wrist_depth": ("float32", (e, f, S, S)),
        "wrist_uv": ("float32", (e, f, 2)), "wrist_visible": ("bool", (e, f)), "frames": ("int32", (e,)),
        "keyframe": ("int32", (e, f)), "ee_pos": ("float32", (e, f, 3)), "virtual_cam2world": ("float32", (e, f, 4, 4)),
        "episode": ("int32", (e,)), "variation": ("int32", (e,)), "success": ("bool", (e,)),
    }


def test_ensure_videos_writes_the_documented_dataset(made, vids, demos, demos_root):
    root, calls = made
    assert calls == [(TASK, 2)]
    m = dataset.load_manifest(root)
    assert m["meta"]["ego"] == json.loads(json.dumps(dataclasses.asdict(CFG)))
    assert m["meta"]["record_every"] == RECORD_EVERY and m["meta"]["demos"] == str(demos_root)
    assert list(m["tasks"]) == [TASK] and m["tasks"][TASK]["episodes"] == 2
    e, k, t = demos["motion_rgb"].shape[:3]
    assert (e, k, t) == (2, 6, 5)
    want = _shapes(e, k, t)
    assert set(vids) == set(want)
    for name, (dtype, shape) in want.items():
        assert (str(vids[name].dtype), vids[name].shape) == (dtype, shape), name
    # Depths: the background is -1, everything drawn in front of the near plane.
    for name in ("depth", "wrist_depth"):
        d = vids[name]
        assert np.all((d == zbuffer.BG_DEPTH) | (d >= camlib.DYN_NEAR)) and np.any(d > 0), name


def test_second_call_reuses_the_dataset(made, demos_root, monkeypatch):
    root, _ = made
    before = (root / dataset.MANIFEST_NAME).read_bytes()

    def forbidden(*a, **k):
        raise AssertionError("rendered again")

    monkeypatch.setattr(videos, "shard_videos", forbidden)
    monkeypatch.setattr(videos, "episode_video", forbidden)
    calls = []
    assert videos.ensure_videos(root, demos_root, (TASK,), CFG, RECORD_EVERY, progress=lambda *a: calls.append(a)) == root
    assert calls == [] and (root / dataset.MANIFEST_NAME).read_bytes() == before


def test_existing_dataset_refuses_another_config_or_task(made, demos_root):
    root, _ = made
    with pytest.raises(videos.VideoError, match="another egocentric config"):
        videos.ensure_videos(root, demos_root, (TASK,), dataclasses.replace(CFG, fov=80.0), RECORD_EVERY)
    with pytest.raises(videos.VideoError, match="no videos of task 'stack_blocks'"):
        videos.ensure_videos(root, demos_root, (TASK, "stack_blocks"), CFG, RECORD_EVERY)


def test_demos_without_motion_frames_or_at_another_rate_are_refused(demos_root, demos, tmp_path):
    # A demo dataset recorded with record_wrist only (sim.record_all off): the wrist camera's
    # frames and ee_pos along motions, no motion_* fields. Built from the module's demos
    # rather than simulated (another compile of the demo program, ~a minute on this CPU).
    meta = dataset.load_manifest(demos_root)["meta"]
    meta["sim"]["record_all"] = False
    shard = {k: v for k, v in demos.items() if not k.startswith("motion_")}
    shard.update(wrist_rgb=demos["motion_rgb"][:, :, :, eg.WRIST], wrist_depth=demos["motion_depth"][:, :, :, eg.WRIST],
                 wrist_cam2world=demos["motion_cam2world"][:, :, :, eg.WRIST])
    wrist_only = tmp_path / "wrist_demos"
    with dataset.DatasetWriter(wrist_only, meta=meta) as w:
        w.add_shard(TASK, shard)
    out = tmp_path / "ego"
    with pytest.raises(videos.VideoError, match="no 'motion_rgb'.*record_all"):
        videos.ensure_videos(out, wrist_only, (TASK,), CFG, RECORD_EVERY)
    assert not out.exists()  # atomic: nothing left behind
    # The follow's lag is in substeps, so the recording rate must be the demos' own.
    with pytest.raises(videos.VideoError, match="recorded every 25 substeps, not 50"):
        videos.ensure_videos(out, demos_root, (TASK,), CFG, 50)
    with pytest.raises(videos.VideoError, match="record_every must be > 0"):
        videos.ensure_videos(out, demos_root, (TASK,), CFG, 0)
    # A task the demos lack: the demo dataset's own error (a BadInput), nothing written.
    with pytest.raises(BadInput, match="stack_blocks"):
        videos.ensure_videos(out, demos_root, ("stack_blocks",), CFG, RECORD_EVERY)
    assert not out.exists()


def test_frames_are_the_demos_motion_in_time_order(vids, demos):
    e, k, t = demos["motion_rgb"].shape[:3]
    f = k * t
    np.testing.assert_array_equal(vids["frames"], demos["n_keyframes"] * t)
    np.testing.assert_array_equal(vids["frames"], [20, 20])
    for name in ("episode", "variation", "success"):
        np.testing.assert_array_equal(vids[name], demos[name])
    # Keyframe k's T frames, then k + 1's: the keyframe index steps up by one every T frames.
    np.testing.assert_array_equal(vids["keyframe"], np.tile(np.repeat(np.arange(k), t), (e, 1)))
    assert np.all(np.diff(vids["keyframe"], axis=1) >= 0)
    # The same instants as the demo's, in the same order: the TCP and the wrist camera's
    # rotation (the virtual camera's, unlagged) match frame by frame.
    np.testing.assert_array_equal(vids["ee_pos"], demos["ee_pos"].reshape(e, f, 3))
    wrist = demos["motion_cam2world"][:, :, :, eg.WRIST].reshape(e, f, 4, 4)
    np.testing.assert_array_equal(vids["virtual_cam2world"][..., :3, :3], wrist[..., :3, :3])
    # The follow starts at the first frame's target: the wrist pulled back along its axis.
    np.testing.assert_allclose(vids["virtual_cam2world"][:, 0, :3, 3],
                               wrist[:, 0, :3, 3] - CFG.pullback * wrist[:, 0, :3, 2], atol=1e-6)
    # Padding frames (>= frames) are never visible; the valid ones mostly are (stage 1: all
    # on these demos), so the check is not vacuous.
    valid = np.arange(f)[None] < vids["frames"][:, None]
    assert not np.any(vids["visible"][:, :, ~valid[0]]) and not np.any(vids["wrist_visible"][~valid])
    assert vids["visible"][:, 0][valid].mean() >= 0.9 and vids["wrist_visible"][valid].mean() >= 0.9


def test_a_frame_is_ego_frames_of_that_instant(vids, demos):
    # Demo 1, keyframe 2's third frame: ego_frames of the demo's cameras at that instant,
    # zoomed at stage 2 about keyframe 2's action (the motion's target), from the video's own
    # virtual pose. Equal to the video's frame: the shard's flattening, targets and stage
    # order are those of the docstring.
    e, k, j = 1, 2, 2
    t = demos["motion_rgb"].shape[2]
    i = k * t + j
    args = [demos[f"motion_{n}"][e, k, j] for n in ("rgb", "depth", "intrinsics", "cam2world")]
    one = jax.device_get(eg.ego_frames(*args, jnp.asarray(vids["virtual_cam2world"][e, i]), demos["ee_pos"][e, k, j],
                                       demos["action"][e, k, :3], CFG))
    np.testing.assert_array_equal(one.rgb, vids["rgb"][e, :, i])
    np.testing.assert_array_equal(one.depth, vids["depth"][e, :, i])
    np.testing.assert_allclose(one.uv, vids["uv"][e, :, i], atol=1e-4)
    np.testing.assert_array_equal(one.visible, vids["visible"][e, :, i])
    w = jax.device_get(eg.wrist_frame(*(a[eg.WRIST] for a in args), demos["ee_pos"][e, k, j], CFG))
    np.testing.assert_array_equal(w.rgb, vids["wrist_rgb"][e, i])
    np.testing.assert_array_equal(w.depth, vids["wrist_depth"][e, i])
    np.testing.assert_allclose(w.uv, vids["wrist_uv"][e, i], atol=1e-4)


def test_load_clips_virtual_and_wrist(made, vids):
    root, _ = made
    c = videos.load_clips(root, (TASK,), (0, 2))
    assert c.video.shape == (4, 30, S, S, 4) and c.video.dtype == np.float16
    assert c.uv.shape == (4, 30, 2) and c.visible.shape == (4, 30)
    # Two clips a demo, stage 1 then stage 2.
    np.testing.assert_array_equal(c.stage, [0, 1, 0, 1])
    np.testing.assert_array_equal(c.task, [0, 0, 0, 0])
    np.testing.assert_array_equal(c.lengths, [20, 20, 20, 20])
    # Padding is never visible (pretrain_gaze's evaluation and mean prior count visible frames only).
    assert not c.visible[np.arange(30)[None] >= c.lengths[:, None]].any()
    rgb, depth = c.video[..., :3], c.video[..., 3]
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0 and rgb.max() > 0.5
    assert np.all((depth == zbuffer.BG_DEPTH) | (depth > 0)) and np.any(depth == zbuffer.BG_DEPTH)
    # Half precision (Clips' video): k / 255 to within float16's half step at 1, depth rounded.
    np.testing.assert_allclose(rgb, vids["rgb"].reshape(4, 30, S, S, 3) / 255.0, atol=2.5e-4)
    np.testing.assert_array_equal(depth, vids["depth"].reshape(4, 30, S, S).astype(np.float16))
    np.testing.assert_array_equal(c.uv, vids["uv"].reshape(4, 30, 2))
    np.testing.assert_array_equal(c.visible, vids["visible"].reshape(4, 30))
    # The raw wrist camera: one clip a demo.
    w = videos.load_clips(root, (TASK,), (0, 2), source="wrist")
    assert w.video.shape == (2, 30, S, S, 4)
    np.testing.assert_array_equal(w.stage, [0, 0])
    np.testing.assert_array_equal(w.lengths, [20, 20])
    assert not w.visible[np.arange(30)[None] >= w.lengths[:, None]].any()
    np.testing.assert_allclose(w.video[..., :3], vids["wrist_rgb"] / 255.0, atol=2.5e-4)
    np.testing.assert_array_equal(w.video[..., 3], vids["wrist_depth"].astype(np.float16))
    np.testing.assert_array_equal(w.uv, vids["wrist_uv"])
    # A sub-range of demos, and the same task twice: task indices follow the tuple asked for.
    one = videos.load_clips(root, (TASK,), (1, 2))
    np.testing.assert_array_equal(one.video, c.video[2:])
    two = videos.load_clips(root, (TASK, TASK), (0, 2), source="wrist")
    np.testing.assert_array_equal(two.task, [0, 0, 1, 1])
    np.testing.assert_array_equal(two.video[2:], w.video)


def test_load_clips_refuses_what_is_not_there(made):
    root, _ = made
    with pytest.raises(videos.VideoError, match="has 2 videos, demos 0..2 asked for"):
        videos.load_clips(root, (TASK,), (0, 3))
    with pytest.raises(videos.VideoError, match="stack_blocks"):
        videos.load_clips(root, (TASK, "stack_blocks"), (0, 1))
    with pytest.raises(videos.VideoError, match="unknown clip source 'front'"):
        videos.load_clips(root, (TASK,), (0, 1), source="front")


@pytest.mark.parametrize("size", [24, 72])
def test_resized_clips_keep_their_labels(made, size):
    root, _ = made
    c = videos.load_clips(root, (TASK,), (0, 2))
    r = videos.load_clips(root, (TASK,), (0, 2), size=size)
    assert r.video.shape == (4, 30, size, size, 4)
    np.testing.assert_array_equal(videos.resize_clips(c, size).video, r.video)
    # Pixel centres at integers: the label's position in units of the image side is kept.
    np.testing.assert_allclose(r.uv, (c.uv + 0.5) * size / S - 0.5, atol=1e-5)
    np.testing.assert_allclose((r.uv + 0.5) / size, (c.uv + 0.5) / S, atol=1e-6)
    for name in ("visible", "lengths", "task", "stage"):
        np.testing.assert_array_equal(getattr(r, name), getattr(c, name))
    rgb, depth = r.video[..., :3], r.video[..., 3]
    assert r.video.dtype == np.float16
    assert rgb.min() >= -1e-3 and rgb.max() <= 1.0 + 1e-3
    # Depth is sampled, never averaged with the background: nearest source pixel.
    idx = np.clip(((np.arange(size) + 0.5) * S / size).astype(int), 0, S - 1)
    np.testing.assert_array_equal(depth, c.video[:, :, idx][:, :, :, idx, 3])
    if size == 24:
        np.testing.assert_array_equal(depth, c.video[:, :, 1::2, 1::2, 3])
