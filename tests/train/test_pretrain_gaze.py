"""`python -m cpjax.train.pretrain_gaze` end to end on a tiny setting: push_buttons' expert, 2 + 1
demos with every camera recorded (32 x 32), 32 x 32 egocentric videos resized to cpu_tiny GLC's
64, 24 LAMB steps of 2 clips. The module runs it once (demos, videos, training, the error
table) and the tests read that run: the report's table, the loss falling on real clips, the
checkpoint at step 12 resumed to the same step 24 bit for bit, and the one-line refusals.
"""

import contextlib
import io
import json
import shutil

import jax
import numpy as np
import pytest

from cpjax.train import checkpoint, gaze
from cpjax.train import pretrain_gaze as pg
from cpjax.train import videos as vid

TASK = "push_buttons"
STEPS, HALF = 24, 12
SETS = [f"tasks={TASK}", "episodes=2", "val_episodes=1", "sim.batch=3", "sim.scene.image_size=32", "ego.size=32",
        "gaze.batch=2", f"gaze.steps={STEPS}", "gaze.warmup=2", "log_every=1", f"ckpt_every={HALF}", "eval_batch=4"]


def _args(root, out, *extra):
    args = ["--config", "cpu_tiny", "--data", str(root / "demos"), "--videos", str(root / "videos"), "--out", str(out)]
    for s in SETS:
        args += ["--set", s]
    return args + list(extra)


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The uninterrupted run, with a copy of its checkpoint as it stood after step HALF."""
    root = tmp_path_factory.mktemp("gaze")
    saved = root / "at_half"
    real_save = checkpoint.save

    def save(path, state, cfg, **kw):
        real_save(path, state, cfg, **kw)
        if int(state.step) == HALF:
            shutil.copytree(path, saved)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(checkpoint, "save", save)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = pg.main(_args(root, root / "run"))
    assert rc == 0
    return {"root": root, "out": root / "run", "half": saved, "stdout": buf.getvalue()}


def test_report_is_the_error_table(run):
    report = json.loads((run["out"] / pg.REPORT_NAME).read_text())
    assert _last_json(run["stdout"]) == report  # the last stdout line is the report
    assert report["tasks"] == [TASK] and report["train_clips"] == 4 and report["steps"] == STEPS
    for source in vid.SOURCES:  # the virtual videos and the raw wrist camera's
        table = report[source]
        # One held-out demo: two virtual clips (a stage's cube each), one raw wrist clip.
        assert table["val_clips"] == (2 if source == "virtual" else 1)
        assert set(table) == {"all", TASK, "val_clips"}
        assert table["all"] == table[TASK]  # one task: the pooled row is the task's
        for prior in ("model", "centre", "train_mean"):
            row = table["all"][prior]
            assert row["frames"] > 0
            assert 0 <= row["median"] <= row["p90"] <= 64 * np.sqrt(2)
            assert 0 <= row["within_2pct"] <= row["within_5pct"] <= row["within_10pct"] <= 1
        # The priors see the same frames as the model.
        assert table["all"]["centre"]["frames"] == table["all"]["model"]["frames"]
    # The raw wrist camera's label hardly moves, so the training mean is nearly exact there:
    # the paper's motivation for the virtual camera.
    assert report["wrist"]["all"]["train_mean"]["median"] < report["virtual"]["all"]["train_mean"]["median"]


def test_loss_falls_on_real_clips(run):
    rows = [json.loads(x) for x in (run["out"] / pg.METRICS_NAME).read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    loss = np.array([r["loss"] for r in rows])
    assert np.all(np.isfinite(loss))
    # Batches of 2 clips make single steps noisy (measured: 2.79 2.82 2.79 2.68 at the start,
    # 2.25 2.58 1.91 2.26 at the end), so the first and last four steps' means are compared
    # (measured: 0.81 of the start). Stage 2's magnified clips (render.egocentric.digital_zoom)
    # show the hand only near the target, so it takes more steps to fall than stage 1 alone.
    assert loss[-4:].mean() < 0.9 * loss[:4].mean(), loss


def test_resume_gives_the_same_steps_bit_for_bit(run, tmp_path):
    # A run stopped after its step-HALF checkpoint (with the metrics logged after it, which the
    # resume drops and trains again) continues to exactly the uninterrupted run's state.
    out = tmp_path / "resumed"
    shutil.copytree(run["half"], out / pg.CKPT_NAME)
    lines = (run["out"] / pg.METRICS_NAME).read_text().splitlines()
    (out / pg.METRICS_NAME).write_text("\n".join(lines[:HALF + 2]) + "\n")
    assert pg.main(_args(run["root"], out, "--resume")) == 0
    assert (out / pg.METRICS_NAME).read_text().splitlines() == lines
    cfg = pg.config_of_args("cpu_tiny", SETS)
    template = gaze.init_gaze_state(cfg.gaze)
    a = checkpoint.restore(run["out"] / pg.CKPT_NAME, template, cfg)
    b = checkpoint.restore(out / pg.CKPT_NAME, template, cfg)
    assert int(a.step) == int(b.step) == STEPS
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_refuses_to_overwrite_or_resume_what_is_not_there(run, tmp_path, capsys):
    assert pg.main(_args(run["root"], run["out"])) == 2  # a checkpoint is there: --resume or another --out
    assert "pass --resume" in capsys.readouterr().err
    assert pg.main(_args(run["root"], tmp_path / "none", "--resume")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    # Another learning rate is another run: resuming with it is refused, naming the field.
    assert pg.main(_args(run["root"], run["out"], "--resume", "--set", "gaze.peak_lr=0.5")) == 2
    err = capsys.readouterr().err.strip()
    assert "gaze.peak_lr" in err and "\n" not in err


@pytest.mark.parametrize("extra,words", [
    (["--config", "huge"], "unknown config preset 'huge'"),
    (["--set", "gaze.stepz=3"], "gaze.stepz"),
    (["--set", "tasks=push_buttons,fly_to_moon"], "fly_to_moon"),
    (["--set", "episodes=0"], "episodes"),
    (["--set", "gaze.steps=ten"], "gaze.steps"),
    (["--set", "sim.record_all=false"], "sim.record_all=true"),
    (["--set", "sim.control.record_every=0"], "record_every"),
    (["--set", "tasks="], "no task"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, extra, words):
    args = ["--out", str(tmp_path / "out"), "--data", str(tmp_path / "d"), "--videos", str(tmp_path / "v"), *extra]
    assert pg.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and words in err, err
    assert list(tmp_path.iterdir()) == []
