"""The robustness table's settings and summary (`cpjax.train.robustness`): which settings a task
gets, the paired drop against none, the n/a cells with their reasons, and the command's
one-line refusals. The sweep itself is `evaluate`'s program with per-episode strengths, whose
strength-zero identity tests/train/test_end_to_end.py checks."""

import numpy as np
import pytest

from cpjax.errors import EXIT_BAD_INPUT
from cpjax.sim import perturb
from cpjax.sim.tasks import get_task
from cpjax.train import robustness as rb


def test_a_task_gets_none_each_factor_that_applies_and_all():
    rows, skipped = perturb.table_settings(get_task("stack_cups"))
    names = [n for n, _ in rows]
    assert names[0] == rb.NONE and names[-1] == perturb.ALL
    assert "mo_colour" not in names and "mo_texture" in names and "distractor" in names and "mo_size" in names
    assert set(skipped) == {"mo_colour", "ro_colour", "ro_texture", "friction", "mass", "ro_size"}
    assert "instruction" in skipped["mo_colour"]
    strengths = dict(rows)
    assert not strengths[rb.NONE].any()
    # "all" is exactly the factors that apply, each at strength 1.
    on = {f for f, s in zip(perturb.FACTOR_NAMES, strengths[perturb.ALL]) if s == 1.0}
    assert on == set(names[1:-1])
    # A single factor turns on its own column only.
    col = perturb.FACTOR_NAMES.index("camera_pose")
    assert np.flatnonzero(strengths["camera_pose"]).tolist() == [col]


def test_summary_is_per_seed_with_the_drop_against_none():
    # success [settings, seeds, episodes]: none 3/4 and 2/4, a factor 1/4 and 0/4.
    success = np.array([[[1, 1, 1, 0], [1, 1, 0, 0]], [[1, 0, 0, 0], [0, 0, 0, 0]]], bool)
    s = rb.summarise(success, [rb.NONE, "light_colour"])
    assert s[rb.NONE]["per_seed"] == [0.75, 0.5] and s[rb.NONE]["mean"] == 0.625 and s[rb.NONE]["drop"] == 0.0
    assert s["light_colour"]["mean"] == 0.125 and s["light_colour"]["drop"] == 0.5
    assert s["light_colour"]["std"] == pytest.approx(0.125)


def test_table_marks_what_does_not_apply():
    results = {"stack_cups": {"settings": {rb.NONE: {"mean": 0.5, "std": 0.1, "drop": 0.0},
                                           "camera_pose": {"mean": 0.2, "std": 0.0, "drop": 0.3}},
                              "not_applied": {"mo_colour": "the cups' colours are the instruction's"},
                              "episodes": 25, "seeds": 3}}
    md = rb.markdown(results, ("mo_colour", "camera_pose"))
    row = [line for line in md.splitlines() if line.startswith("| stack_cups")][0]
    assert row == "| stack_cups | 50.0 +- 10.0 | n/a | 20.0 +- 0.0 (-30.0) | n/a |", row
    assert "- stack_cups, mo_colour: n/a, the cups' colours are the instruction's" in md
    img = rb.heatmap(results, ("mo_colour", "camera_pose"))
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3


@pytest.mark.parametrize("argv,needle", [
    (["--factors", "all"], "name factors"),
    (["--factors", "mo_color"], "unknown factor 'mo_color'"),
    (["--episodes", "0"], "--episodes"),
    (["--tasks", "no_such_task"], "no_such_task"),
])
def test_refusals_are_one_line(argv, needle, capsys, tmp_path):
    assert rb.main(["--ckpt", str(tmp_path)] + argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
