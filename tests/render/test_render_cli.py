"""`python -m cpjax.render show`: the picture of one simulated scene, and bad input."""

import json
import os

import cv2
import pytest

from cpjax.render.__main__ import main


def _run(capsys, argv):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_show_draws_seven_views(tmp_path, capsys):
    out = tmp_path / "views.png"
    rc, stdout, _ = _run(capsys, ["show", "--task", "push_buttons", "--seed", "1", "--size", "48", "--out", str(out)])
    assert rc == 0
    rep = json.loads(stdout.strip().splitlines()[-1])
    assert rep["views"] == ["top", "front", "right", "top x4", "front x4", "right x4", "dynamic"]
    assert rep["blank_views"] == [] and 0.3 < rep["valid_point_fraction"] <= 1.0
    img = cv2.imread(str(out))
    assert img.shape == (2 * 48, 7 * 48, 3)  # colour row over depth row, 7 views side by side
    assert img.std() > 10  # not a blank picture


@pytest.mark.parametrize("argv, message", [
    (["show", "--task", "open_fridge", "--out", "{tmp}/v.png"], "unknown task 'open_fridge'"),
    (["show", "--task", "push_buttons", "--out", "{tmp}/v.jpg"], "must name a .png"),
    (["show", "--task", "push_buttons", "--out", "{tmp}/v.png", "--size", "4"], "--size must be in"),
    (["show", "--task", "push_buttons", "--out", "{tmp}/v.png", "--fov", "200"], "--fov must be in"),
    (["show", "--task", "push_buttons", "--out", "{tmp}/v.png", "--scale", "0"], "--scale must be > 0"),
    (["show", "--task", "stack_blocks", "--variation", "60", "--out", "{tmp}/v.png"], "variation 60 out of range"),
    (["show", "--task", "push_buttons", "--out", "/proc/cpjax/v.png"], "cannot be written"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc, _, err = _run(capsys, argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err
    assert os.listdir(tmp_path) == []


def test_existing_output_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "v.png"
    out.write_bytes(b"mine")
    rc, _, err = _run(capsys, ["show", "--task", "push_buttons", "--out", str(out)])
    assert rc == 2 and "exists; pass --overwrite" in err and out.read_bytes() == b"mine"


def test_keypoints_draws_each_mode_and_counts_them(tmp_path, capsys):
    """The keypoint picture of a scene: one sheet of the 3 static views a mode, and counts that
    agree with it (a keypoint valid in every view is valid in each, so no view has fewer)."""
    out = tmp_path / "kp"
    rc, stdout, _ = _run(capsys, ["keypoints", "--task", "push_buttons", "--seed", "0", "--size", "64",
                                  "--num", "50", "--out", str(out)])
    assert rc == 0
    rep = json.loads(stdout.strip().splitlines()[-1])
    assert sorted(os.listdir(out)) == ["exact.png", "keypoints.json", "noisy.png"]
    for mode in ("exact", "noisy"):
        counts = rep[mode]
        assert 0 < counts["in_every_view"] <= 50 and min(counts["valid_per_view"]) >= counts["in_every_view"]
        assert cv2.imread(str(out / f"{mode}.png")).shape[1] == 3 * 64
    assert json.loads((out / "keypoints.json").read_text())["exact"] == rep["exact"]
    rc, _, err = _run(capsys, ["keypoints", "--task", "push_buttons", "--num", "0", "--out", str(tmp_path / "k2")])
    assert rc == 2 and "--num must be in" in err and not (tmp_path / "k2").exists()
