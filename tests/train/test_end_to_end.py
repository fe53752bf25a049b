"""`python -m cpjax.train` end to end on the CPU (demos -> training -> evaluation), and the
one-line errors of both command lines."""

import json

import pytest

from cpjax.errors import EXIT_BAD_INPUT
from cpjax.train.__main__ import main
from cpjax.train.evaluate import main as eval_main

# The default command, `python -m cpjax.train` (cpu_tiny: 32 push_buttons demos to train on and
# 8 held out, 600 steps, validation, 10 evaluation episodes; about 4 minutes on 2 cores with a
# warm compilation cache).
SMALL: list[str] = []


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("e2e")
    import io
    import threading
    from contextlib import redirect_stdout

    from cpjax import _compile

    compiles = []  # (thread name, programs) of every compile_all call

    def counted(lowered, workers=None):
        compiles.append((threading.current_thread().name, len(lowered)))
        return real(lowered, workers)

    real = _compile.compile_all
    buf = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, redirect_stdout(buf):
        mp.setattr(_compile, "compile_all", counted)
        rc = main(["--out", str(base / "run"), "--data", str(base / "demos")] + SMALL)
    return rc, buf.getvalue(), base, compiles


def test_tiny_pipeline_learns_push_buttons(run):
    rc, out, base, _ = run
    assert rc == 0
    report = json.loads(out.strip().splitlines()[-1])
    # An untrained policy succeeds in none of these 10 episodes: its first keypose is
    # unreachable in every one (measured: 10 failed actions at step 1); one success in ten is
    # a threshold only learning clears. This preset scored 3 / 10 and 4 / 10 in development
    # runs (and 2 / 10 with twice the steps), and 6 / 10 once the expert pressed deeper, so a
    # pass is not luck and a fail is unlikely to be (0 / 10 at a true rate of 0.3 has
    # probability 0.03).
    assert report["success"]["push_buttons"] >= 1 / 10, report
    # The fraction of the 40 demos whose expert succeeded, read back from the shards: the
    # expert's own rate is 100 of 100 on this preset (README), so one failure at most here.
    assert report["expert_success"]["push_buttons"] >= 39 / 40, report
    assert (base / "run" / "results.md").exists() and (base / "run" / "checkpoint" / "meta.json").exists()
    # Validation on the 8 held-out demos (2 to 6 keyframes each): every keyframe was scored.
    # The presses (odd keyframes: straight down from the hover pose the policy sees the hand
    # at) are the easy part: the README's run put all 13 within 1 cm (medians under 3 mm), while
    # an untrained policy's points land anywhere in the 1 m scene; the hovers (even keyframes)
    # need the right colour, which this preset mostly gets wrong.
    val = json.loads((base / "run" / "validation.json").read_text())["push_buttons"]
    assert val["demos"] == 8 and 16 <= val["samples"] <= 48, val
    assert report["validation"]["push_buttons"]["samples"] == val["samples"]
    presses = [r for k, r in val["per_keyframe"].items() if int(k) % 2 == 1]
    near = sum(r["within_10mm"] * r["samples"] for r in presses) / sum(r["samples"] for r in presses)
    assert near >= 0.75, val
    results = json.loads((base / "run" / "results.json").read_text())
    assert results["push_buttons"]["episodes"] == 10


def test_evaluate_cli_reads_the_checkpoint(run, capsys):
    # The pipeline's own sweep (10 episodes, 1 seed): the process already holds its compiled
    # program, so this costs the rollouts only.
    _, _, base, _ = run
    rc = eval_main(["--ckpt", str(base / "run"), "--episodes", "10", "--seeds", "1", "--out", str(base / "ev")])
    assert rc == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 10
    # Same checkpoint, same episode keys, same program: the restored policy repeats the
    # pipeline's sweep episode for episode.
    pipeline = json.loads((base / "run" / "results.json").read_text())["push_buttons"]
    again = json.loads((base / "ev" / "results.json").read_text())["push_buttons"]
    assert again["per_seed"] == pipeline["per_seed"] and again["per_variation"] == pipeline["per_variation"]


def test_a_perturbed_sweep_at_strength_zero_repeats_the_unperturbed_one(run, capsys):
    # --perturb all --strength 0: every factor that applies to push_buttons (the scene's: light,
    # table, walls, cameras) drawn into every episode and scaled to nothing, through the sweep's
    # whole path (its own compiled program, the episodes' model fields and Look). The episodes
    # must be the pipeline's, outcome for outcome; results go to RUN/perturb/SETTING.
    _, _, base, _ = run
    rc = eval_main(["--ckpt", str(base / "run"), "--episodes", "10", "--seeds", "1", "--perturb", "all", "--strength", "0"])
    assert rc == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["perturb"] == "all@0" and line["out"] == str(base / "run" / "perturb" / "all@0")
    pipeline = json.loads((base / "run" / "results.json").read_text())["push_buttons"]["per_episode"]
    zero = json.loads((base / "run" / "perturb" / "all@0" / "results.json").read_text())["push_buttons"]["per_episode"]
    assert zero == pipeline, (zero, pipeline)


def test_an_episode_scores_the_same_wherever_it_sits_in_the_sweep(run):
    # A sweep steps all its episodes side by side in one program, so an episode's outcome must
    # depend on its key alone, never on its batch position or its neighbours. Seeds 1000 and
    # 2000 (eval.seed 1000, 5 episodes x 2 seeds: the pipeline's batch of 10, so its compiled
    # program) put seed 2000's episodes at positions 5-9; eval.seed 2000 puts the same keys at
    # positions 0-4, beside other episodes (one more compile).
    import dataclasses

    from cpjax.train import checkpoint
    from cpjax.train.evaluate import evaluate
    from cpjax.train.state import init_state

    _, _, base, _ = run
    cfg = checkpoint.config_of(base / "run" / "checkpoint")
    params = checkpoint.restore(base / "run" / "checkpoint", init_state(cfg), cfg, only="net.").params
    first, _ = evaluate(params, cfg, ("push_buttons",), 5, 2)
    shifted = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, seed=cfg.eval.seed + 1000))
    then, _ = evaluate(params, shifted, ("push_buttons",), 5, 2)
    # Success and the keyframe steps taken (which differ from episode to episode, so the
    # comparison holds even where every episode fails).
    a, b = first["push_buttons"]["per_episode"], then["push_buttons"]["per_episode"]
    assert a["success"][1] == b["success"][0] and a["steps"][1] == b["steps"][0], (a, b)
    # The pipeline's sweep (10 episodes of seed 1000) begins with the same 5 episodes.
    p = json.loads((base / "run" / "results.json").read_text())["push_buttons"]["per_episode"]
    assert p["success"][0][:5] == a["success"][0] and p["steps"][0][:5] == a["steps"][0], (p, a)


def test_evaluation_compiles_while_training_runs(run):
    # The evaluation's one program (push_buttons) compiled in the precompile thread, started
    # before training; the sweep after training found it compiled and compiled nothing.
    rc, out, _, compiles = run
    report = json.loads(out.strip().splitlines()[-1])
    assert rc == 0 and report["eval_compiled_ahead"]["programs"] == 1, report
    ahead = [n for name, n in compiles if name.startswith("precompile")]
    assert ahead == [1], compiles
    # The main thread compiled at most the demo program (none if this worker already holds
    # it), and the evaluation's pass, the last, found its program compiled: an empty list.
    main_thread = [n for name, n in compiles if not name.startswith("precompile")]
    assert main_thread[-1] == 0 and sum(main_thread) <= 1, compiles


@pytest.mark.parametrize("argv,needle", [
    (["--config", "nope"], "unknown config preset 'nope'"),
    (["--set", "train.stepz=3"], "unknown config field 'train.stepz'"),
    (["--set", "train.steps=x"], "malformed value for 'train.steps'"),
    (["--set", "train.tasks=open_sesame"], "unknown task 'open_sesame'"),
    (["--set", "variant=G"], "unknown variant 'G'"),
    (["--set", "net.image_size=50"], "not a multiple of net.patch"),
    (["--set", "net.remat_policy=most"], "malformed value for 'net.remat_policy'"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys, tmp_path):
    rc = main(argv + ["--out", str(tmp_path / "r"), "--data", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_BAD_INPUT and needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "d").exists() and not (tmp_path / "r").exists()


def test_evaluate_bad_checkpoint_is_one_line(tmp_path, capsys):
    assert eval_main(["--ckpt", str(tmp_path / "none")]) == EXIT_BAD_INPUT
    assert "not a checkpoint" in capsys.readouterr().err


def test_a_failed_precompile_is_one_line_and_leaves_the_compile_to_evaluate(capsys):
    import concurrent.futures as cf

    from cpjax.train.pipeline import _joined

    failed = cf.Future()
    failed.set_exception(MemoryError("out of host memory"))
    assert _joined(failed) is None
    err = capsys.readouterr().err
    assert err == "evaluation programs not compiled ahead (MemoryError: out of host memory); compiling them now\n"
    done = cf.Future()
    done.set_result((3, 61.04))
    assert _joined(done) == {"programs": 3, "seconds": 61.0}


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A run directory holding a step-0 checkpoint of the default config (no training)."""
    from cpjax import config as cfgmod
    from cpjax.train import checkpoint
    from cpjax.train.state import init_state

    out = tmp_path_factory.mktemp("saved") / "run"
    cfg = cfgmod.preset("cpu_tiny")
    checkpoint.save(out / "checkpoint", init_state(cfg), cfg)
    return out


@pytest.mark.parametrize("extra,needle", [
    (["--resume", "--set", "train.episodes=5"], "checkpoint made with train.episodes=32, this config has train.episodes=5"),
    ([], "exists: pass --resume to continue it"),
    (["--resume", "--set", "net.width=32"], "checkpoint made with net.width=64, this config has net.width=32"),
])
def test_a_run_that_cannot_resume_is_refused_before_any_demo(saved_run, extra, needle, capsys, tmp_path):
    """A --resume of another config, or a new run over an existing checkpoint, used to make the
    whole demo set first and only then refuse; now nothing is generated."""
    rc = main(["--out", str(saved_run), "--data", str(tmp_path / "d")] + extra)
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_BAD_INPUT and needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_an_output_that_is_a_file_is_refused_before_any_demo(capsys, tmp_path):
    (tmp_path / "out").write_text("not a folder")
    rc = main(["--out", str(tmp_path / "out"), "--data", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_BAD_INPUT and "is a file, not a directory" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_evaluate_refuses_an_unwritable_out_before_its_sweep(saved_run, capsys, tmp_path):
    """`evaluate --out FILE` used to run the whole sweep and then fail on the write, losing its
    results; the place is now checked first."""
    (tmp_path / "results").write_text("a file")
    assert eval_main(["--ckpt", str(saved_run), "--out", str(tmp_path / "results")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert "is a file, not a directory" in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("extra,needle", [
    (["--perturb", "mo_colour"], "factor mo_colour does not apply to task push_buttons: task push_buttons names no manipulated"),
    (["--perturb", "mo_color"], "unknown factor 'mo_color'"),
    (["--perturb", "camera_pose", "--strength", "2"], "--strength must be in [0, 1]"),
    (["--strength", "0.5"], "--strength needs --perturb"),
    (["--displace", "target"], "displacement 'target' does not apply to push_buttons: it declares no displacement"),
    (["--displace", "sideways", "--tasks", "stack_two_blocks"], "unknown displacement 'sideways'; known: none, target, base"),
    (["--displace", "base", "--perturb", "mo_colour", "--tasks", "stack_two_blocks"], "--perturb and --displace are separate"),
])
def test_evaluate_refuses_a_setting_before_its_sweep(saved_run, extra, needle, capsys):
    """A factor or displacement that does not apply to a task is refused in one line, not
    skipped; nothing is written."""
    assert eval_main(["--ckpt", str(saved_run)] + extra) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert not (saved_run / "perturb").exists() and not (saved_run / "displace").exists()
