"""`python -m cpjax.train.ablate` without training: a fake launcher writes each run's
results.json (and, for a run it "kills", only a checkpoint), so the command's planning,
resuming, refusals and table run in seconds. The real launcher runs a one-line Python."""

import json
import math
import sys

import cv2
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.train import ablate

V2 = cfgmod.VARIANTS[:2]  # the first two variants; the tests do not need C-F to exist
TASKS = ("push_buttons", "slide_block_to_color_target")
SETS = ["--set", "train.tasks=" + ",".join(TASKS), "--set", "train.steps=50", "--set", "train.warmup=5"]


def _flag(argv, name):
    return argv[argv.index(name) + 1]


def _sets(argv):
    return dict(argv[i + 1].split("=", 1) for i, a in enumerate(argv) if a == "--set")


class FakeLaunch:
    """Stands in for `ablate.launch_run`: records (variant, seed, resumed) of each call and
    writes results.json with success `score(variant, seed, task)`; call number `fail_at`
    (1-based) instead leaves a checkpoint but no results and exits 1, as a killed run does."""

    def __init__(self, fail_at=None):
        self.calls, self.argvs, self.fail_at = [], [], fail_at

    @staticmethod
    def score(variant, seed, task):
        return 0.1 * (seed + 1) + 0.05 * V2.index(variant) + 0.01 * TASKS.index(task)

    def __call__(self, argv, log):
        sets = _sets(argv)
        v, s = sets["variant"], int(sets["train.seed"])
        self.calls.append((v, s, "--resume" in argv))
        self.argvs.append(argv)
        run_dir = ablate.Path(_flag(argv, "--out"))
        (run_dir / "checkpoint").mkdir(parents=True, exist_ok=True)
        (run_dir / "checkpoint" / "meta.json").write_text("{}")
        log.write_text("fake pipeline\n")
        if len(self.calls) == self.fail_at:
            return 1
        res = {t: {"success_mean": self.score(v, s, t), "success_std": 0.0, "per_seed": [self.score(v, s, t)],
                   "episodes": 10, "seeds": 1} for t in TASKS}
        (run_dir / "results.json").write_text(json.dumps(res))
        return 0


def _main(capsys, out, *extra, launch=None):
    rc = ablate.main(["--out", str(out), "--variants", ",".join(V2), "--seeds", "2", *SETS, *extra],
                     launch=launch or FakeLaunch())
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_plan_runs_every_variant_of_a_seed_before_the_next_seed():
    assert ablate.plan(("A", "B"), 2, 5) == [("A", 5), ("B", 5), ("A", 6), ("B", 6)]
    assert ablate.parse_variants(" B, A") == ("B", "A")


def test_run_state(tmp_path):
    assert ablate.run_state(tmp_path / "absent") == "fresh"
    (tmp_path / "checkpoint").mkdir()
    assert ablate.run_state(tmp_path) == "fresh"  # a checkpoint folder without meta.json is not one
    (tmp_path / "checkpoint" / "meta.json").write_text("{}")
    assert ablate.run_state(tmp_path) == "resume"
    (tmp_path / "results.json").write_text("{}")
    assert ablate.run_state(tmp_path) == "done"


def test_run_argv_sets_variant_and_seed_before_the_users_overrides(tmp_path):
    argv = ablate.run_argv("cpu_tiny", "B", 7, ["train.steps=50"], tmp_path / "B_seed7", "demos", True)
    assert argv[:3] == [sys.executable, "-m", "cpjax.train"]
    assert argv[3:] == ["--config", "cpu_tiny", "--set", "variant=B", "--set", "train.seed=7", "--set",
                        "train.steps=50", "--out", str(tmp_path / "B_seed7"), "--data", "demos", "--resume"]
    assert "--data" not in ablate.run_argv("cpu_tiny", "A", 0, [], tmp_path, None, False)


def test_summarise_mean_std_over_seeds_and_the_average():
    runs = {"A": {"0": {"p": 0.4, "s": 0.2}, "1": {"p": 0.6, "s": 0.2}, "2": {"p": 0.8, "s": 0.0}},
            "B": {"0": {"p": 0.5, "s": 0.1}, "2": {"p": 0.7}},  # seed 1 missing, seed 2 without task s
            "C": {}}
    sm = ablate.summarise(runs, ("p", "s"))
    # p: mean 0.6, deviations -0.2, 0, 0.2: population variance 0.08 / 3, std 0.2 sqrt(2/3).
    assert sm["A"]["p"] == pytest.approx({"mean": 0.6, "std": 0.2 * math.sqrt(2 / 3), "n": 3})
    # s: mean 0.4 / 3; deviations 1/15, 1/15, -2/15: variance (6 / 225) / 3, std 0.2 sqrt(2) / 3.
    assert sm["A"]["s"] == pytest.approx({"mean": 0.4 / 3, "std": 0.2 * math.sqrt(2) / 3, "n": 3})
    # The average is over each seed's mean across tasks, 0.3, 0.4, 0.4: mean 11/30, deviations
    # -2/30, 1/30, 1/30, std sqrt(6 / 900 / 3) = sqrt(2) / 30. The tasks move against each other,
    # so the average spreads less than either task: not an average of the tasks' stds.
    assert sm["A"]["average"] == pytest.approx({"mean": 11 / 30, "std": math.sqrt(2) / 30, "n": 3})
    # B: n counts the seeds present; the average only those with every task (seed 0 alone).
    assert sm["B"]["p"] == pytest.approx({"mean": 0.6, "std": 0.1, "n": 2})
    assert sm["B"]["s"] == {"mean": 0.1, "std": 0.0, "n": 1}
    assert sm["B"]["average"] == pytest.approx({"mean": 0.3, "std": 0.0, "n": 1})
    assert sm["C"]["average"] == {"mean": None, "std": None, "n": 0}


def test_markdown_has_a_row_a_variant_and_marks_missing_seeds():
    runs = {"A": {"0": {"p": 0.4}, "1": {"p": 0.6}, "2": {"p": 0.8}}, "B": {"0": {"p": 0.5}}, "C": {}}
    md = ablate.markdown(ablate.summarise(runs, ("p",)), ("p",), 3, "the caption")
    lines = md.splitlines()
    assert lines[0] == "the caption"
    assert lines[2] == "| variant | p | average |"
    rows = lines[4:]
    assert [r.split("|")[1].strip() for r in rows] == ["A", "B", "C"]
    assert rows[0] == "| A | 60.0 +- 16.3 | 60.0 +- 16.3 |"  # 0.2 sqrt(2/3) = 0.1633
    assert rows[1] == "| B | 50.0 +- 0.0 (1/3) | 50.0 +- 0.0 (1/3) |"
    assert rows[2] == "| C | - (0/3) | - (0/3) |"


def test_bar_chart_draws_bars_in_the_variants_colours():
    runs = {"A": {"0": {"p": 0.5}}, "B": {"0": {"p": 1.0}}, "C": {}}
    img = ablate.bar_chart(ablate.summarise(runs, ("p",)), ("p",), "title", height=300, width=500)
    assert img.shape == (300, 500, 3) and img.dtype == np.uint8
    for colour in ablate.COLOURS[:2]:
        assert np.all(img == colour, axis=-1).sum() > 100  # a bar of each variant with runs
    assert ablate.bar_chart(ablate.summarise(runs, ("p",)), ("p",)).shape == (480, ablate.chart_width(2, 3), 3)


def test_resume_after_a_failed_run(tmp_path, capsys):
    out = tmp_path / "abl"
    first = FakeLaunch(fail_at=3)
    rc, stdout, err = _main(capsys, out, launch=first)
    a, b = V2
    assert rc == 1
    assert first.calls == [(a, 0, False), (b, 0, False), (a, 1, False)]
    errors = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and err.splitlines()[-1] == errors[0]
    assert f"run {a}_seed1" in errors[0] and "exit code 1" in errors[0]
    assert str(out / f"{a}_seed1" / "pipeline.log") in errors[0]
    table = json.loads((out / "table.json").read_text())
    assert table["runs"] == {a: {"0": {t: FakeLaunch.score(a, 0, t) for t in TASKS}},
                             b: {"0": {t: FakeLaunch.score(b, 0, t) for t in TASKS}}}
    assert table["summary"][a]["average"]["n"] == 1 and table["tasks"] == list(TASKS)
    assert "(1/2)" in (out / "table.md").read_text()

    second = FakeLaunch()
    rc, stdout, err = _main(capsys, out, launch=second)
    assert rc == 0, err
    # Only what was left: the run with a checkpoint resumed, the one never started fresh.
    assert second.calls == [(a, 1, True), (b, 1, False)]
    assert second.argvs[0][-1] == "--resume"
    table = json.loads((out / "table.json").read_text())
    assert table["seeds"] == [0, 1] and table["variants"] == list(V2)
    assert {v: sorted(r) for v, r in table["runs"].items()} == {a: ["0", "1"], b: ["0", "1"]}
    # A's push_buttons over seeds 0 and 1: 0.1 and 0.2, mean 0.15, population std 0.05.
    assert table["summary"][a][TASKS[0]] == pytest.approx({"mean": 0.15, "std": 0.05, "n": 2})
    lines = stdout.strip().splitlines()
    assert json.loads(lines[-1])["runs_done"] == 4 and json.loads(lines[-1])["runs_total"] == 4
    assert f"| {a} | 15.0 +- 5.0 | 16.0 +- 5.0 | 15.5 +- 5.0 |" in lines  # 0.11, 0.21 for the second task
    assert (out / "table.md").read_text().strip() == "\n".join(lines[:-1])

    png = cv2.imdecode(np.frombuffer((out / "table.png").read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert png.shape == (480, ablate.chart_width(len(TASKS) + 1, 2), 3)
    assert (png != 255).any(axis=-1).mean() > 0.05  # bars, axes and labels, not a blank page

    # A third call with more seeds runs only the new seed's runs; a repeat runs nothing.
    third = FakeLaunch()
    assert _main(capsys, out, "--seeds", "3", launch=third)[0] == 0
    assert third.calls == [(a, 2, False), (b, 2, False)]
    fourth = FakeLaunch()
    rc, stdout, _ = _main(capsys, out, launch=fourth)
    assert rc == 0 and fourth.calls == []
    assert json.loads(stdout.strip().splitlines()[-1])["runs_total"] == 6  # the table keeps seed 2


def test_a_run_that_writes_no_results_fails(tmp_path, capsys):
    def launch(argv, log):
        return 0

    rc, _, err = _main(capsys, tmp_path / "abl", launch=launch)
    assert rc == 1 and err.splitlines()[-1].startswith("error:") and "no results.json" in err


@pytest.mark.parametrize("extra, says", [
    (["--variants", "A,Z"], "unknown variant 'Z'"),
    (["--variants", "A,A"], "named twice"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--set", "train.steps=abc"], "train.steps"),
    (["--set", "variant=A"], "--variants"),
    (["--config", "nope"], "unknown config preset"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, says):
    launch = FakeLaunch()
    rc, _, err = _main(capsys, tmp_path / "abl", *extra, launch=launch)
    assert rc == 2 and launch.calls == []
    assert len(err.splitlines()) == 1 and err.startswith("error:") and says in err, err
    assert not (tmp_path / "abl").exists()  # nothing started


@pytest.mark.parametrize("extra", [["--config", "gpu_small"], ["--set", "train.steps=60"]])
def test_an_out_of_another_config_is_refused(tmp_path, capsys, extra):
    out = tmp_path / "abl"
    assert _main(capsys, out)[0] == 0
    launch = FakeLaunch()
    rc, _, err = _main(capsys, out, *extra, launch=launch)
    assert rc == 2 and launch.calls == [] and len(err.splitlines()) == 1
    assert "another --out" in err and "train.steps=50" in err
    (out / "ablate.json").unlink()  # the settings in table.json are enough to refuse it
    assert _main(capsys, out, *extra, launch=launch)[0] == 2 and launch.calls == []


def test_launch_run_logs_stdout_and_returns_the_exit_code(tmp_path):
    log = tmp_path / "run" / "pipeline.log"
    argv = [sys.executable, "-c", "import sys; print('report'); sys.exit(3)"]
    assert ablate.launch_run(argv, log) == 3
    assert ablate.launch_run(argv, log) == 3
    assert log.read_text() == "report\nreport\n"  # a resumed run's log keeps the first attempt's
