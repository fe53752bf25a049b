"""Config validation: every field in range, nonsense refused in one line (exit 2) before any
work: no demos made, no checkpoint read, no program compiled."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.errors import EXIT_BAD_INPUT, BadInput
from cpjax.render import __main__ as render_cli
from cpjax.sim import __main__ as sim_cli
from cpjax.train import __main__ as train_cli
from cpjax.train import evaluate, pipeline

CHOICE_FIELDS = ("name", "variant", "net.attention", "net.remat_policy")  # checked against a list by validate


def _refused(fn, *args) -> str:
    """The one-line message of the BadInput fn(*args) raises."""
    with pytest.raises(BadInput) as e:
        fn(*args)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1, msg
    return msg


@pytest.mark.parametrize("name", list(cfgmod.PRESETS))
def test_every_preset_validates_and_round_trips(name):
    cfg = cfgmod.PRESETS[name]
    assert cfgmod.validate(cfg) is cfg
    assert cfgmod.from_flat(cfgmod.flatten(cfg)) == cfg
    assert pipeline.config_of_args(name, []) == cfg


def test_every_field_has_a_rule():
    """A field added to a config needs a range (numbers) or a place among the checked strings;
    RANGES names no field that does not exist."""
    flat = cfgmod.flatten(cfgmod.Config())
    numeric = {k for k, v in flat.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    text = {k for k, v in flat.items() if isinstance(v, str)}
    assert numeric == set(cfgmod.RANGES)
    assert text == set(CHOICE_FIELDS) | set(cfgmod.TEXT_FIELDS)
    assert all(isinstance(v, (bool, int, float, str)) for v in flat.values())


@pytest.mark.parametrize("override, needle", [
    ("train.lr=nan", "malformed value for 'train.lr': nan (must be finite)"),  # was: the paper's rate
    ("train.lr=inf", "'train.lr': inf (must be finite)"),
    ("train.lr=-inf", "'train.lr': -inf (must be finite)"),
    ("train.lr=1e999", "'train.lr': '1e999' (beyond float range)"),
    ("train.lr=1e39", "'train.lr': 1e+39 (must be <= 3.4028234663852886e+38"),
    ("train.lr=-0.1", "'train.lr': -0.1 (must be >= 0.0)"),
    ("train.aug_translation=nan", "'train.aug_translation': nan (must be finite)"),
    ("train.aug_yaw=181", "'train.aug_yaw': 181.0 (must be <= 180.0"),
    ("train.weight_decay=-1e-9", "'train.weight_decay': -1e-09 (must be >= 0.0)"),
    ("train.stage2_noise=-1", "'train.stage2_noise'"),
    ("train.clip_norm=nan", "'train.clip_norm': nan (must be finite)"),
    ("train.clip_norm=-inf", "'train.clip_norm': -inf (must be finite)"),
    ("net.zoom=0", "'net.zoom': 0.0 (must be > 0.0)"),
    ("sim.scene.timestep=0", "'sim.scene.timestep': 0.0 (must be > 0.0)"),
    ("sim.control.pos_tol=0", "'sim.control.pos_tol': 0.0 (must be > 0.0"),
    ("name=foo", "malformed value for 'name': 'foo' (a preset's name: cpu_tiny, gpu_small, paper)"),
    ("train.ckpt_every=0", "'train.ckpt_every': 0 (must be >= 1)"),  # was: ZeroDivisionError after step 1
    ("train.log_every=0", "'train.log_every': 0 (must be >= 1)"),
    ("train.batch=0", "'train.batch': 0 (must be >= 1)"),
    ("train.steps=0", "'train.steps': 0 (must be >= 1)"),
    ("train.episodes=0", "'train.episodes': 0 (must be >= 1)"),
    ("train.episodes=1000001", "'train.episodes': 1000001 (must be <= 1000000"),
    ("train.val_episodes=-1", "'train.val_episodes': -1 (must be >= 0)"),
    ("train.warmup=-1", "'train.warmup': -1 (must be >= 0)"),
    ("net.patch=0", "'net.patch': 0 (must be >= 1)"),  # these four were tracebacks
    ("net.heads=0", "'net.heads': 0 (must be >= 1)"),
    ("net.width=0", "'net.width': 0 (must be >= 1)"),
    ("net.image_size=0", "'net.image_size': 0 (must be >= 1)"),
    ("net.depth_view=0", "'net.depth_view': 0 (must be >= 1)"),
    ("net.rot_bins=0", "'net.rot_bins': 0 (must be >= 1)"),
    ("net.width=2147483648", "'net.width': 2147483648 (must be <= 2147483647: int32's largest)"),
    ("sim.batch=0", "'sim.batch': 0 (must be >= 1)"),
    ("sim.control.move_steps=0", "'sim.control.move_steps': 0 (must be >= 1)"),
    ("sim.control.n_via=0", "'sim.control.n_via': 0 (must be >= 1)"),
    ("sim.control.record_every=-25", "'sim.control.record_every': -25 (must be >= 0)"),
    ("eval.episodes=0", "'eval.episodes': 0 (must be >= 1)"),
    ("eval.seeds=0", "'eval.seeds': 0 (must be >= 1)"),
    ("eval.seeds=1001", "'eval.seeds': 1001 (must be <= 1000"),
    ("eval.max_steps=0", "'eval.max_steps': 0 (must be >= 1)"),
    (f"train.seed={2**64}", f"'train.seed': {2**64} (must be <= 2147483647"),  # was: OverflowError
    (f"train.demo_seed={2**31}", f"'train.demo_seed': {2**31} (must be <= 2147483647"),
    (f"eval.seed={2**32}", f"'eval.seed': {2**32} (must be <= 2147483647"),
    ("train.seed=-1", "'train.seed': -1 (must be >= 0)"),
    ("train.steps=1_000", "'train.steps': '1_000' (expected an integer)"),
    ("train.steps=١٢", "'train.steps': '١٢' (expected an integer)"),
    ("train.steps=1e3", "'train.steps': '1e3' (expected an integer)"),
    ("train.steps=" + "9" * 5000, "(too many digits)"),
    ("train.lr=1_0.5", "'train.lr': '1_0.5' (expected a number)"),
    ("train.lamb_8bit=2", "'train.lamb_8bit': '2' (expected true or false)"),
    ("train.warmup=700", "'train.warmup': 700 exceeds train.steps=600"),  # the cross-field checks stay
    ("net.image_size=50", "50 is not a multiple of net.patch=8"),
    ("net.width=66", "66 is not a multiple of net.heads=4"),
    ("sim.control.record_every=7", "'sim.control.record_every': 7 must divide arm_steps=100"),
    ("sim.record_stride=3", "'sim.record_stride': 3 must divide sim.scene.image_size=128"),
    ("sim.record_stride=0", "'sim.record_stride': 0 (must be >= 1)"),
    ("variant=G", "unknown variant 'G'; implemented variants: A, B, C, D, E, F"),
    ("train.cgc_stage2=true", "'train.cgc_stage2' is on but variant A trains no L_cgc (variants with it: B, F)"),
    ("train.cgc_tau=0", "'train.cgc_tau': 0.0 (must be > 0.0)"),
    ("net.attention=fast", "'net.attention': 'fast' (one of"),
    ("train.lr", "malformed override 'train.lr': expected section.field=value"),
])
def test_refused_in_one_line(override, needle):
    msg = _refused(cfgmod.apply_overrides, cfgmod.preset("cpu_tiny"), [override])
    assert needle in msg and len(msg) < 300, msg


def test_dual_variants_need_recording_and_a_gaze_preset_that_fits():
    """The dynamic-view stream reads frames recorded along motions, and its GLC and camera come
    from a gaze pretraining config: a bad one is refused in one line when the pipeline checks
    its config, before any work."""
    msg = _refused(cfgmod.apply_overrides, cfgmod.preset("cpu_tiny"), ["variant=E", "sim.control.record_every=0"])
    assert "needs sim.control.record_every > 0" in msg
    from cpjax.train.pipeline import config_of_args

    for sets, needle in ((["dynamic.gaze=huge"], "unknown config preset 'huge'"),
                         (["dynamic.gaze_set=ego.zoom=2"], "ego.zoom=2.0 differs from net.zoom=4.0"),
                         (["dynamic.gaze_set=ego.size=30"], "not a multiple of GLC's token grid"),
                         (["dynamic.gaze_set=gaze.nope=1"], "unknown config field 'gaze.nope'")):
        msg = _refused(config_of_args, "cpu_tiny", ["variant=F"] + sets)
        assert needle in msg and "\n" not in msg, msg


@pytest.mark.parametrize("override", [
    "train.val_episodes=0", "sim.control.record_every=0", "sim.control.settle_steps=0 sim.control.move_steps=70",
    "train.warmup=0",
    "train.lr=0", "train.clip_norm=0", "train.clip_norm=inf", "train.aug_yaw=180", "train.aug_translation=0",
    "name=gpu_small", "name=cpu_tiny", f"train.seed={cfgmod.SEED_MAX}", "eval.seed=0", "eval.seeds=1000",
    "train.episodes=1000000", "train.lr=+1e-4", "train.lr=.5", "train.steps=+600", "train.steps=0600",
])
def test_edges_accepted_and_round_trip(override):
    cfg = cfgmod.apply_overrides(cfgmod.preset("cpu_tiny"), override.split())
    assert cfgmod.from_flat(cfgmod.flatten(cfg)) == cfg


def test_a_name_override_is_a_label_a_checkpoint_can_rebuild():
    """`name` may only name a preset: a checkpoint rebuilds its config as that preset plus
    every stored field, so any other name made a run that could not be evaluated."""
    cfg = cfgmod.apply_overrides(cfgmod.preset("cpu_tiny"), ["name=paper"])
    assert cfg.name == "paper" and cfg.net == cfgmod.preset("cpu_tiny").net
    assert cfgmod.from_flat(cfgmod.flatten(cfg)) == cfg
    _refused(cfgmod.validate, dataclasses.replace(cfgmod.preset("cpu_tiny"), name="mine"))


def test_seed_range_is_where_prngkey_keys_are_distinct():
    """PRNGKey takes any int64 (OverflowError past it) but, with x64 off, keeps the low 32 bits:
    2**32 is seed 0 again. SEED_MAX plus the most any code adds to a seed stays below 2**32."""
    key = lambda s: np.asarray(jax.random.PRNGKey(s))  # noqa: E731
    assert not jax.config.jax_enable_x64
    assert (key(2**32) == key(0)).all() and (key(-1) == key(2**32 - 1)).all()
    with pytest.raises(OverflowError):
        jax.random.PRNGKey(2**63)
    derived = 1000 * (cfgmod.MAX_SEEDS - 1) + 1000 + 1  # eval.seed + 1000 s + t (+ 1), with t < 1000
    assert cfgmod.SEED_MAX + max(derived, 7919) < 2**32  # 7919: a scene's variation seed
    assert not (key(cfgmod.SEED_MAX + derived) == key(0)).all()


def test_number_syntax_is_strict_ascii():
    for text, value in (("1e-4", 1e-4), (".5", 0.5), ("5.", 5.0), ("-0.0", 0.0), ("inf", float("inf")),
                        ("+1E+2", 100.0)):
        assert cfgmod.number(text) == value
    for text in ("1_0.5", "0x10", "", " 1", "١.٥", "1e999", "1e", "e1", "1.2.3", "--1"):
        with pytest.raises(ValueError):
            cfgmod.number(text)
    assert cfgmod.integer("-0042") == -42
    for text in ("1_000", "1e3", "1.0", "", "+", "٣", "0x10", " 7", "7\n"):
        with pytest.raises(ValueError):
            cfgmod.integer(text)


def test_config_of_args_checks_tasks_and_instruction_length():
    assert "no task given" in _refused(pipeline.config_of_args, "cpu_tiny", ["train.tasks= , "])
    with pytest.raises(BadInput, match="unknown task 'open_sesame'"):
        pipeline.config_of_args("cpu_tiny", ["train.tasks=open_sesame"])
    msg = _refused(pipeline.config_of_args, "cpu_tiny", ["net.text_len=3"])
    assert msg.startswith("malformed value for 'net.text_len': 3 (the tasks' instructions have up to ")


# --- the command lines, in process: exit 2, one line on stderr, nothing started ------------

@pytest.fixture
def no_work(monkeypatch):
    """Every first step of real work fails the test if reached: making demos, training,
    reading a checkpoint, writing a dataset, sampling a scene."""
    def forbidden(*_a, **_k):
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr(pipeline.data, "ensure_demos", forbidden)
    monkeypatch.setattr(pipeline.loop, "train", forbidden)
    monkeypatch.setattr(evaluate.checkpoint, "config_of", forbidden)
    monkeypatch.setattr(sim_cli.dataset, "DatasetWriter", forbidden)
    monkeypatch.setattr(sim_cli.rollout, "sample_episode", forbidden)
    monkeypatch.setattr(render_cli, "sample_episode", forbidden)


def _one_line_exit_2(capsys, main, argv, needle):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_BAD_INPUT and len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err, err


@pytest.mark.parametrize("override, needle", [
    ("train.lr=nan", "'train.lr': nan (must be finite)"),
    ("name=foo", "'name': 'foo'"),
    ("train.ckpt_every=0", "'train.ckpt_every': 0"),
    ("net.heads=0", "'net.heads': 0"),
    (f"train.seed={2**64}", "'train.seed'"),
    ("net.text_len=2", "'net.text_len': 2"),
])
def test_train_refuses_before_any_work(override, needle, tmp_path, capsys, no_work):
    out, data = tmp_path / "X", tmp_path / "d"
    _one_line_exit_2(capsys, train_cli.main, ["--set", override, "--out", str(out), "--data", str(data)], needle)
    assert not out.exists() and not data.exists()


@pytest.mark.parametrize("argv, needle", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),  # was: the checkpoint's 10
    (["--seeds", "0"], "--seeds must be >= 1, got 0"),  # was: the checkpoint's 1
    (["--episodes", "-3"], "--episodes must be >= 1, got -3"),
    (["--episodes", "1000001"], "--episodes must be <= 1000000, got 1000001"),
    (["--seeds", "1001"], "--seeds must be <= 1000, got 1001"),
    (["--video", "-1"], "--video must be >= 0, got -1"),
    (["--tasks", ""], "no task given"),  # was: the trained tasks
    (["--tasks", " , "], "no task given"),
    (["--tasks", "open_sesame"], "unknown task 'open_sesame'"),
])
def test_evaluate_refuses_its_flags_before_reading_the_checkpoint(argv, needle, tmp_path, capsys, no_work):
    _one_line_exit_2(capsys, evaluate.main, ["--ckpt", str(tmp_path / "run")] + argv, needle)


def test_evaluate_flags_default_to_the_checkpoints():
    args = evaluate._parser().parse_args(["--ckpt", "x"])
    assert (args.episodes, args.seeds, args.video, evaluate.check_args(args)) == (None, None, 0, None)
    args = evaluate._parser().parse_args(["--ckpt", "x", "--tasks", "push_buttons", "--episodes", "1", "--seeds", "1"])
    assert evaluate.check_args(args) == ("push_buttons",)


GEN = ["generate", "--tasks", "push_buttons", "--out"]


@pytest.mark.parametrize("argv, needle", [
    (["--episodes", "1000000000000"], "--episodes must be <= 1000000, got 1000000000000 (a task"),
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--episodes", "2", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--episodes", "2", "--seed", str(2**31)], f"--seed must be <= 2147483647, got {2**31}"),
    (["--episodes", "2", "--set", "train.lr=nan"], "'train.lr': nan"),
    (["--episodes", "2", "--set", "sim.batch=0"], "'sim.batch': 0"),
])
def test_generate_refuses_before_any_work(argv, needle, tmp_path, capsys, no_work):
    out = tmp_path / "d"
    _one_line_exit_2(capsys, sim_cli.main, GEN + [str(out)] + argv, needle)
    assert not out.exists()


@pytest.mark.parametrize("main, argv, needle", [
    (sim_cli.main, ["render", "--task", "push_buttons", "--seed", str(2**64)], "--seed must be <= 2147483647"),
    (sim_cli.main, ["render", "--task", "push_buttons", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (sim_cli.main, ["render", "--task", "push_buttons", "--variation", "50"], "variation 50 out of range"),
    (sim_cli.main, ["video", "--task", "push_buttons", "--variation", "-1"], "variation -1 out of range"),
    (sim_cli.main, ["video", "--task", "push_buttons", "--seed", str(2**63)], "--seed must be <= 2147483647"),
    (render_cli.main, ["show", "--task", "push_buttons", "--seed", str(2**40)], "--seed must be <= 2147483647"),
    (render_cli.main, ["show", "--task", "push_buttons", "--variation", "99"], "variation 99 out of range"),
    (render_cli.main, ["show", "--task", "push_buttons", "--scale", "inf"], "--scale must be finite, got inf"),
    (render_cli.main, ["show", "--task", "push_buttons", "--scale", "nan"], "--scale must be finite, got nan"),
    (render_cli.main, ["show", "--task", "push_buttons", "--fov", "nan"], "--fov must be in (0, 180) degrees"),
])
def test_one_scene_commands_refuse_before_any_work(main, argv, needle, tmp_path, capsys, no_work):
    out = tmp_path / ("v.png" if main is render_cli.main else "v.mp4" if "video" in argv else "r")
    _one_line_exit_2(capsys, main, argv + ["--out", str(out)], needle)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("main, argv", [
    (evaluate.main, ["--ckpt", "x", "--episodes", "1_0"]),
    (evaluate.main, ["--ckpt", "x", "--seeds", "٣"]),
    (sim_cli.main, GEN + ["d", "--episodes", "1e3"]),
    (sim_cli.main, ["render", "--task", "push_buttons", "--out", "r", "--seed", "0x10"]),
    (render_cli.main, ["show", "--task", "push_buttons", "--out", "v.png", "--scale", "1_0"]),
])
def test_malformed_numbers_are_argparse_errors(main, argv, capsys, no_work):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "invalid" in capsys.readouterr().err
