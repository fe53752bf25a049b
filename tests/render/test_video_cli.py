"""`python -m cpjax.render video`: egocentric videos of simulated demos (wrist | stage 1 |
stage 2, the end-effector marked), videos.json, and bad input. One tiny demo is simulated and
compiled once for the module (tens of seconds on a small CPU) and reused."""

import contextlib
import io
import json
import os
import shutil

import cv2
import numpy as np
import pytest

from cpjax.render.__main__ import main

SIZE = 32
ARGS = ["video", "--task", "push_buttons", "--seed", "0", "--episodes", "1", "--config", "cpu_tiny",
        "--image-size", "32", "--size", str(SIZE)]


def _run(capsys, argv):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f[..., ::-1])  # BGR -> RGB
    cap.release()
    return np.stack(frames)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """(output directory, the last line's report) of one run."""
    out = tmp_path_factory.mktemp("video") / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main([*ARGS, "--out", str(out)])
    assert rc == 0, stderr.getvalue()
    return out, json.loads(stdout.getvalue().strip().splitlines()[-1])


def test_video_per_demo_three_panels_frames_of_the_demo(made):
    out, rep = made
    assert sorted(os.listdir(out)) == ["push_buttons_0.mp4", "videos.json"]
    meta = json.loads((out / "videos.json").read_text())
    (v,) = meta["videos"]
    assert v["file"] == "push_buttons_0.mp4" and v["episode"] == 0 and rep["frames"] == [v["frames"]]
    assert meta["panels"] == ["wrist", "stage1", "stage2"] and meta["size"] == SIZE and meta["image_size"] == 32
    assert v["frames"] > 0 and v["frames"] % 5 == 0  # whole motions of T = 125 / 25 recorded substeps
    frames = _frames(out / v["file"])
    s = SIZE * meta["scale"]
    assert frames.shape == (v["frames"], s, 3 * s, 3)  # the demo's valid frames, 3 panels side by side
    for p in range(3):
        assert frames[:, :, p * s:(p + 1) * s].std() > 10, meta["panels"][p]  # no blank panel
    # The end-effector's green cross is drawn: strongly green pixels, which the scenes lack.
    green = (frames[..., 1] > 200) & (frames[..., 0] < 100) & (frames[..., 2] < 100)
    assert green.any()


def test_videos_json_visibility_and_uv_ranges_sane(made):
    out, rep = made
    meta = json.loads((out / "videos.json").read_text())
    (v,) = meta["videos"]
    assert meta["task"] == "push_buttons" and meta["episodes"] == 1 and meta["fps"] >= 1
    assert meta["ego"]["size"] == SIZE and meta["ego"]["fov"] == 90.0
    for p in meta["panels"]:
        assert 0.0 <= v["visible_fraction"][p] <= 1.0
        assert rep["visible_fraction"][p] == v["visible_fraction"][p]
        r = v["uv_range"][p]
        if v["visible_fraction"][p] > 0:
            (u0, v0), (u1, v1) = r
            assert -0.5 <= u0 <= u1 <= SIZE - 0.5 and -0.5 <= v0 <= v1 <= SIZE - 0.5, (p, r)  # on the image
        else:
            assert r is None
    # Stage 1 follows the hand from behind: the end-effector is in view in most frames.
    assert v["visible_fraction"]["stage1"] >= 0.5
    assert isinstance(v["expert_success"], bool) and v["instruction"]


def test_overwrite_replaces_its_own_output(made, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(made[0], out)
    (out / "stale.mp4").write_bytes(b"old")
    rc, stdout, err = _run(capsys, [*ARGS, "--out", str(out), "--overwrite"])
    assert rc == 0, err
    assert sorted(os.listdir(out)) == ["push_buttons_0.mp4", "videos.json"]  # replaced, not merged
    assert json.loads(stdout.strip().splitlines()[-1])["frames"] == made[1]["frames"]  # same seed, same demo
    assert sorted(os.listdir(tmp_path)) == ["out"]  # no temporaries left beside it


@pytest.mark.parametrize("argv, message", [
    (["--task", "open_fridge"], "unknown task 'open_fridge'"),
    (["--task", "push_buttons", "--episodes", "0"], "--episodes must be >= 1"),
    (["--task", "push_buttons", "--size", "2"], "size must be in 8..1024"),
    (["--task", "push_buttons", "--fov", "200"], "fov must be in (0, 180)"),
    (["--task", "push_buttons", "--image-size", "2"], "--image-size must be >= 8"),
    (["--task", "push_buttons", "--seed", "-1"], "--seed must be >= 0"),
    (["--task", "push_buttons", "--config", "huge"], "unknown config preset 'huge'"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, argv, message):
    rc, stdout, err = _run(capsys, ["video", *argv, "--out", str(tmp_path / "out")])
    assert rc == 2 and stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("overwrite, message", [
    (False, "exists; pass --overwrite"),
    (True, "not a directory of videos"),  # --overwrite replaces only what this command wrote
])
def test_existing_output_refused_and_kept(tmp_path, capsys, overwrite, message):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("mine")
    rc, _, err = _run(capsys, ["video", "--task", "push_buttons", "--out", str(out)] + ["--overwrite"] * overwrite)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], err
    assert os.listdir(tmp_path) == ["out"] and os.listdir(out) == ["mine.txt"]
    assert (out / "mine.txt").read_text() == "mine"


def test_existing_file_refused_even_with_overwrite(tmp_path, capsys):
    out = tmp_path / "out"
    out.write_text("mine")
    rc, _, err = _run(capsys, ["video", "--task", "push_buttons", "--out", str(out), "--overwrite"])
    assert rc == 2 and err.startswith("error:") and "is a file" in err and out.read_text() == "mine"
    assert os.listdir(tmp_path) == ["out"]
