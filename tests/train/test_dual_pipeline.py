"""`python -m cpjax.train --set variant=F` end to end on the CPU, at toy sizes: demos recorded
with every camera, the gaze pretraining run into the cache, training with the frozen GLC,
validation and an evaluation sweep with the clip ring in the loop; a checkpoint's frozen GLC
is the pretraining's, and variants D and E find the same pretraining instead of running
another."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from cpjax.train import checkpoint, gaze, gaze_presets
from cpjax.train.__main__ import main
from cpjax.train.state import init_state

TOY = ["--set", "train.episodes=2", "--set", "train.val_episodes=1", "--set", "train.steps=2", "--set", "train.warmup=1",
       "--set", "train.batch=2", "--set", "eval.episodes=2", "--set", "eval.max_steps=2", "--set", "sim.scene.image_size=48",
       "--set", "net.image_size=16", "--set", "net.patch=4", "--set", "net.width=32", "--set", "net.heads=2",
       "--set", "net.im_channels=8", "--set", "net.head_hidden=16",
       "--set", "dynamic.gaze_set=tasks=push_buttons;episodes=1;val_episodes=1;gaze.steps=2;gaze.warmup=1;gaze.batch=2;"
                "eval_batch=2;ego.size=32;gaze.glc.image_size=32;sim.scene.image_size=48"]


def _report(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("dual_cache")


def test_variant_f_runs_the_whole_pipeline_and_d_e_reuse_its_pretraining(cache, tmp_path, capsys):
    rc = main(["--set", "variant=F", "--cache", str(cache), "--out", str(tmp_path / "F")] + TOY)
    assert rc == 0
    rep = _report(capsys)
    assert rep["variant"] == "F" and rep["steps"] == 2 and rep["gaze"].startswith(str(cache / "gaze"))
    assert set(rep["success"]) == {"push_buttons"} and rep["validation"]["push_buttons"]["samples"] > 0
    assert (cache / "gaze").is_dir() and len(list((cache / "gaze").iterdir())) == 1
    # The checkpoint holds the pretraining's GLC as it came out of pretraining, bit for bit.
    ck = tmp_path / "F" / "checkpoint"
    cfg = checkpoint.config_of(ck)
    state = checkpoint.restore(ck, init_state(cfg), cfg)
    pre = gaze_presets.of_policy(cfg)
    gz = checkpoint.restore(f"{rep['gaze']}/checkpoint", gaze.init_gaze_state(pre.gaze), pre, gaze_presets.RESUMABLE)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.frozen), jax.tree.leaves(gz.params)))
    # D and E name the same pretraining: found in the cache, not run again (the pipeline calls
    # ensure_pretrained with the config's of_policy, which is F's).
    from cpjax.train import pretrain_gaze

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pretrain_gaze, "pretrain", lambda *a, **k: pytest.fail("pretrained again"))
        for v in ("D", "E"):
            other = dataclasses.replace(cfg, variant=v)
            params, where = pretrain_gaze.ensure_pretrained(gaze_presets.of_policy(other), cache)
            assert str(where) == rep["gaze"]
            assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(gz.params)))
