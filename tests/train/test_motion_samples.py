"""Motion samples (`data.load_motion_samples`, RVT-2's demo augmentation): one sample per frame
recorded along a demo's motions (sim.record_all), labelled with the keyframe its motion heads
to; padding keyframes' motions dropped, `every` thinning, and the refusals.

The demos are real (push_buttons' expert, 2 episodes, 32x32 cameras), simulated once per
module; the variants (a failed demo, no motion frames) are rewritten from them with the
dataset writer, without simulating again.
"""

import dataclasses
import shutil

import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.schema import PROPRIO, Observation
from cpjax.sim import dataset
from cpjax.sim.tasks import vocabulary
from cpjax.train import data

VOCAB = vocabulary()
TASK = "push_buttons"
TEXT = (16, 1024)  # text_len, text_vocab


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    sim = cfgmod.preset("cpu_tiny").sim
    sim = dataclasses.replace(sim, record_all=True, batch=2, scene=dataclasses.replace(sim.scene, image_size=32))
    return data.ensure_demos(tmp_path_factory.mktemp("demos") / "d", (TASK,), 2, 0, sim)


@pytest.fixture(scope="module")
def raw(demos):
    return dataset.load_task(demos, TASK)


def _rewrite(src, dst, change):
    """A copy of the demos `src` at `dst`, its arrays passed through `change(arrays) -> arrays`."""
    with dataset.DatasetWriter(dst) as w:
        w.add_shard(TASK, change(dict(dataset.load_task(src, TASK))))
    return dst


def _load(root, **kw):
    return data.load_motion_samples(root, (TASK,), *TEXT, VOCAB, **kw)


def _frames(raw):
    """(episode, keyframe, frame) of every motion frame the loader should keep, in its order."""
    t = raw["motion_rgb"].shape[2]
    return [(e, k, f) for e in range(len(raw["success"])) if raw["success"][e]
            for k in range(raw["n_keyframes"][e]) for f in range(t)]


def test_one_sample_per_motion_frame_of_the_real_keyframes(demos, raw):
    assert raw["success"].all() and (raw["n_keyframes"] < raw["action"].shape[1]).all()  # padding to drop
    samples, index = _load(demos)
    t = raw["motion_rgb"].shape[2]
    n = int(raw["n_keyframes"].sum()) * t
    assert t > 1 and len(samples.action) == n == len(_frames(raw))
    np.testing.assert_array_equal(index.starts, [0])
    np.testing.assert_array_equal(index.counts, [n])
    np.testing.assert_array_equal(samples.task, np.zeros(n, np.int32))


def test_samples_are_the_recorded_frames_labelled_with_their_keyframe(demos, raw):
    samples, _ = _load(demos)
    e, k, f = map(np.array, zip(*_frames(raw)))
    for name in Observation._fields:
        np.testing.assert_array_equal(getattr(samples.obs, name), raw["motion_" + name][e, k, f], err_msg=name)
    assert samples.obs.proprio.dtype == np.float32 and samples.action.dtype == np.float32
    np.testing.assert_array_equal(samples.action, raw["action"][e, k])
    np.testing.assert_array_equal(samples.obs.proprio[:, PROPRIO["keyframe"]][:, 0], k)  # as recorded: k
    # The instruction's tokens as load_samples gives them, for the sample's demo.
    kf, _ = data.load_samples(demos, (TASK,), *TEXT, VOCAB)
    first = np.concatenate([[0], np.cumsum(raw["n_keyframes"])[:-1]])  # each demo's first keyframe sample
    np.testing.assert_array_equal(samples.tokens, kf.tokens[first[e]])
    np.testing.assert_array_equal(samples.token_mask, kf.token_mask[first[e]])


def test_a_motion_ends_at_its_keyframe(demos, raw):
    # The hand in the last frame of motion k is where keyframe k sends it (measured: within
    # 1.1 mm; the executor's IK tolerance is 1 cm), and farther at the motion's start.
    samples, _ = _load(demos)
    t = raw["motion_rgb"].shape[2]
    hand = samples.obs.proprio[:, PROPRIO["hand_pos"]].reshape(-1, t, 3)
    target = samples.action[:, :3].reshape(-1, t, 3)
    assert (samples.action.reshape(-1, t, 9) == samples.action.reshape(-1, t, 9)[:, :1]).all()  # one label a motion
    dist = np.linalg.norm(hand - target, axis=-1)  # [motions, T]
    assert dist[:, -1].max() < 0.02, dist[:, -1]
    assert (dist[:, 0] > dist[:, -1]).all(), dist
    e, k, f = map(np.array, zip(*_frames(raw)))
    np.testing.assert_allclose(hand.reshape(-1, 3), raw["ee_pos"][e, k, f], atol=1e-6)  # the tool centre point


def test_every_keeps_every_nth_frame(demos, raw):
    full, _ = _load(demos)
    t = raw["motion_rgb"].shape[2]
    for every in (2, t, t + 1):
        part, index = _load(demos, every=every)
        kept = len(range(0, t, every))  # frames 0, every, ...: half, rounded up, for every=2
        assert len(part.action) == int(index.counts[0]) == len(full.action) // t * kept
        pick = (np.arange(len(full.action)) % t) % every == 0
        np.testing.assert_array_equal(part.obs.rgb, full.obs.rgb[pick])
        np.testing.assert_array_equal(part.obs.proprio, full.obs.proprio[pick])
        np.testing.assert_array_equal(part.action, full.action[pick])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(data.DataError, match="every"):
            _load(demos, every=bad)


def test_episodes_and_failed_demos(demos, raw, tmp_path):
    full, _ = _load(demos)
    t = raw["motion_rgb"].shape[2]
    n0 = int(raw["n_keyframes"][0]) * t
    part, index = _load(demos, episodes=(1, 2))
    np.testing.assert_array_equal(index.counts, [len(full.action) - n0])
    np.testing.assert_array_equal(part.obs.rgb, full.obs.rgb[n0:])
    with pytest.raises(data.DataError, match="'push_buttons' has 2 demos, fewer than the 3 asked for"):
        _load(demos, episodes=(0, 3))
    # Demo 0 failed: dropped, unless successful_only=False.
    failed = _rewrite(demos, tmp_path / "failed", lambda a: a | {"success": np.array([False, True])})
    part, _ = _load(failed)
    np.testing.assert_array_equal(part.obs.depth, full.obs.depth[n0:])
    both, _ = _load(failed, successful_only=False)
    np.testing.assert_array_equal(both.action, full.action)


def test_demos_without_motion_frames_are_refused(demos, tmp_path):
    plain = _rewrite(demos, tmp_path / "plain", lambda a: {k: v for k, v in a.items() if not k.startswith("motion_")})
    with pytest.raises(data.DataError, match=r"sim\.record_all=true") as e:
        _load(plain)
    assert "\n" not in str(e.value) and str(plain) in str(e.value) and TASK in str(e.value)
    assert len(data.load_samples(plain, (TASK,), *TEXT, VOCAB)[0].action) > 0  # keyframe samples still load


def test_broken_demos_are_named(demos, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(demos, broken)
    shard = next((broken / TASK).glob("*.npz"))
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(data.DataError, match=shard.name):
        _load(broken)
    with pytest.raises(data.DataError, match="open_drawer"):
        data.load_motion_samples(demos, ("open_drawer",), *TEXT, VOCAB)
    nan = _rewrite(demos, tmp_path / "nan", lambda a: a | {"motion_depth": np.full_like(a["motion_depth"], np.nan)})
    with pytest.raises(data.DataError, match="non-finite values in 'motion_depth'"):
        _load(nan)
