"""The command line: generate (determinism, dataset round trip), render, video, bad input."""

import json
import os

import mujoco
import numpy as np
import pytest

from cpjax.sim import dataset, generate
from cpjax.sim.__main__ import main
from cpjax import config as cfgmod

TINY = ["--config", "cpu_tiny", "--set", "sim.batch=2", "--set", "sim.scene.image_size=32",
        "--set", "sim.control.record_every=25"]


def _run(capsys, argv):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Two identical generate runs of push_buttons (3 episodes: a full and a padded batch)."""
    base = tmp_path_factory.mktemp("gen")
    outs = []
    for name in ("a", "b"):
        rc = main(["generate", "--tasks", "push_buttons", "--episodes", "3", "--out", str(base / name), "--seed", "4"] + TINY)
        assert rc == 0
        outs.append(base / name)
    return outs


def test_generate_reports_json_and_writes_dataset(generated, capsys):
    man = dataset.load_manifest(generated[0])
    task = man["tasks"]["push_buttons"]
    assert task["episodes"] == 3 and len(task["shards"]) == 2  # batch 2: shards of 2 and 1
    data = dataset.load_task(generated[0], "push_buttons")
    assert data["rgb"].shape[1:] == (6, 4, 32, 32, 3) and data["rgb"].dtype == np.uint8
    assert data["depth"].shape[1:] == (6, 4, 32, 32)
    assert data["wrist_rgb"].shape[1:3] == (6, 5)  # 125 substeps a keyframe / record_every 25
    assert data["ee_pos"].shape[1:] == (6, 5, 3)
    assert data["success"].all()
    assert list(data["episode"]) == [0, 1, 2]
    for v, text in zip(data["variation"], data["instruction"]):
        assert text.startswith("push the ") and text.count("button") == 1 + v % 3


def test_generate_last_line_is_json(tmp_path, capsys):
    # 2 episodes: the batch of the `generated` runs, so the compiled program is reused.
    rc, out, err = _run(capsys, ["generate", "--tasks", "push_buttons", "--episodes", "2", "--out", str(tmp_path / "d")] + TINY)
    assert rc == 0
    rep = json.loads(out.strip().splitlines()[-1])
    assert rep["tasks"]["push_buttons"]["expert_success"] == 1.0
    assert rep["demos_per_second"] > 0 and rep["device"]
    assert "generate [" in err  # the progress bar goes to stderr


def test_same_seed_same_bytes(generated):
    a, b = (dataset.load_manifest(p)["tasks"]["push_buttons"]["shards"] for p in generated)
    assert [s["sha256"] for s in a] == [s["sha256"] for s in b]
    for sa in a:
        assert (generated[0] / sa["file"]).read_bytes() == (generated[1] / sa["file"]).read_bytes()


def test_loader_reads_back_bit_for_bit(generated):
    from cpjax.sim.tasks import get_task

    cfg = cfgmod.apply_overrides(cfgmod.preset("cpu_tiny"), [TINY[i + 1] for i in range(2, len(TINY), 2)])
    direct = list(generate.demo_shards(get_task("push_buttons"), cfg.sim, 3, seed=4))
    # The process keeps one compiled program per (task, sim config, batch): 3 and 2 episodes
    # share batch 2 (sim.batch), so the second call compiles nothing.
    task = get_task("push_buttons")
    assert generate.demo_programs([task], cfg.sim, 3)[0] is generate.demo_programs([task], cfg.sim, 2)[0]
    for i, shard in enumerate(direct):
        back = dataset.load_shard(generated[0], "push_buttons", i)
        assert set(back) == set(shard)
        for k in shard:
            assert back[k].dtype == shard[k].dtype and np.array_equal(back[k], shard[k]), k


def test_render_writes_the_five_files(tmp_path, capsys):
    out = tmp_path / "r"
    rc, stdout, _ = _run(capsys, ["render", "--task", "slide_block_to_color_target", "--seed", "2", "--out", str(out)])
    assert rc == 0
    assert sorted(os.listdir(out)) == ["cameras.json", "cameras.png", "depth.npy", "qpos.npy", "scene.xml"]
    depth = np.load(out / "depth.npy")
    assert depth.shape == (4, 128, 128) and depth.dtype == np.float32 and (depth > 0).mean() > 0.9
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    assert [c["name"] for c in cams] == ["front", "left_shoulder", "right_shoulder", "wrist"]
    assert np.asarray(cams[0]["K"]).shape == (3, 3) and np.asarray(cams[0]["cam2world"]).shape == (4, 4)
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))  # the saved scene compiles again
    assert m.nq == np.load(out / "qpos.npy").shape[0]


def test_video(tmp_path, capsys):
    out = tmp_path / "v.mp4"
    rc, stdout, _ = _run(capsys, ["video", "--task", "push_buttons", "--seed", "1", "--variation", "0", "--out", str(out)])
    assert rc == 0 and out.stat().st_size > 10_000
    rep = json.loads(stdout.strip().splitlines()[-1])
    assert rep["expert_success"] and rep["frames"] == 2 * 125 // 5  # 2 keyframes, a frame every 5 substeps
    import cv2

    cap = cv2.VideoCapture(str(out))
    ok, frame = cap.read()
    assert ok and frame.shape == (256, 512, 3)  # front | wrist, 128 px each, drawn at 2x


@pytest.mark.parametrize("argv, message", [
    (["generate", "--tasks", "open_fridge", "--episodes", "1", "--out", "{tmp}/x"], "unknown task 'open_fridge'"),
    (["generate", "--tasks", "push_buttons", "--episodes", "1", "--out", "{tmp}/x", "--set", "sim.batch=two"], "malformed value for 'sim.batch'"),
    (["generate", "--tasks", "push_buttons", "--episodes", "1", "--out", "{tmp}/x", "--set", "sim.speed=2"], "unknown config field 'sim.speed'"),
    (["generate", "--tasks", "push_buttons", "--episodes", "1", "--out", "{tmp}/x", "--config", "huge"], "unknown config preset 'huge'"),
    (["generate", "--tasks", "push_buttons", "--episodes", "0", "--out", "{tmp}/x"], "--episodes must be >= 1"),
    (["render", "--task", "stack_blocks", "--variation", "60", "--out", "{tmp}/x"], "variation 60 out of range"),
    (["render", "--task", "stack_blocks", "--out", "/proc/cpjax/x"], "cannot be written"),
    (["video", "--task", "stack_blocks", "--out", "{tmp}/x.avi"], "must name an .mp4"),
    (["render", "--task", "push_buttons", "--perturb", "mo_colour", "--out", "{tmp}/x"],
     "factor mo_colour does not apply to task push_buttons"),
    (["render", "--task", "stack_cups", "--perturb", "lights", "--out", "{tmp}/x"], "unknown factor 'lights'"),
    (["video", "--task", "stack_cups", "--perturb", "each", "--out", "{tmp}/x.mp4"], "--perturb each is render's"),
    (["generate", "--tasks", "stack_cups", "--episodes", "1", "--perturb", "ro_colour", "--out", "{tmp}/x"],
     "factor ro_colour does not apply to task stack_cups"),
    (["video", "--task", "push_buttons", "--displace", "target", "--out", "{tmp}/x.mp4"],
     "displacement 'target' does not apply to push_buttons"),
    (["video", "--task", "stack_two_blocks", "--displace", "left", "--out", "{tmp}/x.mp4"], "unknown displacement 'left'"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc, out, err = _run(capsys, argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err
    assert os.listdir(tmp_path) == []


def test_existing_output_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc, _, err = _run(capsys, ["render", "--task", "push_buttons", "--out", str(out)])
    assert rc == 2 and "exists; pass --overwrite" in err
    assert os.listdir(out) == ["keep.txt"]
    rc, _, _ = _run(capsys, ["render", "--task", "push_buttons", "--out", str(out), "--overwrite"])
    assert rc == 0 and "keep.txt" not in os.listdir(out) and (out / "cameras.png").exists()
