"""Checkpoints: leaves keyed by tree path and verified on restore (a stage-1/stage-2 swap is
refused), crash safety under a real SIGKILL between the writer's steps, damaged files as
one-line errors, schema 1 checkpoints, the stored vocabulary, strict JSON.

No train step is compiled: states are small NamedTuples of NumPy arrays, or a tiny policy.
"""

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.errors import BadInput
from cpjax.nets import policy
from cpjax.train import checkpoint

CFG = cfgmod.preset("cpu_tiny")


class Params(NamedTuple):
    a: np.ndarray
    b: np.ndarray


class State(NamedTuple):
    params: Params
    step: np.ndarray
    key: np.ndarray


def _state(step=3):
    """a and b have the same shape and different values, so a positional mix-up would pass the
    shape check and only names can tell them apart."""
    return State(Params(np.arange(12, dtype=np.float32).reshape(3, 4), -np.arange(12, dtype=np.float32).reshape(3, 4)),
                 np.int32(step), np.array([7, 9], np.uint32))


def _state_file(ck: Path) -> Path:
    return ck / json.loads((ck / "meta.json").read_text())["state"]


def _assert_same(got, want):
    lg, lw = jax.tree.leaves(got), jax.tree.leaves(want)
    assert len(lg) == len(lw)
    for x, y in zip(lg, lw):
        assert np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))


def _one_line_error(match, fn, *args, **kw) -> str:
    with pytest.raises(checkpoint.CheckpointError, match=match) as e:
        fn(*args, **kw)
    assert "\n" not in str(e.value)
    return str(e.value)


def test_round_trip_is_bit_exact_and_meta_lists_every_key(tmp_path):
    """Every leaf comes back bit for bit, bfloat16 included (NumPy stores it as raw 2-byte
    records); meta.json records each key's shape, dtype and the sha256 of its C-order bytes,
    and names the one state file in the directory."""

    class Mixed(NamedTuple):
        w: jax.Array
        h: jax.Array
        step: jax.Array

    st = Mixed(jnp.asarray([[1.5, -2.0, 3.25]], jnp.float32), jnp.asarray([1.5, -2.0, 3.25], jnp.bfloat16), jnp.int32(5))
    ck = checkpoint.save(tmp_path / "ck", st, CFG)
    back = checkpoint.restore(ck, st, CFG)
    _assert_same(back, st)
    assert str(back.h.dtype) == "bfloat16"
    meta = checkpoint.read_meta(ck)
    assert meta["schema"] == 2 and meta["step"] == 5
    assert meta["arrays"]["w"] == {"shape": [1, 3], "dtype": "float32",
                                   "sha256": hashlib.sha256(np.asarray(st.w).tobytes()).hexdigest()}
    assert meta["arrays"]["step"]["shape"] == [] and meta["arrays"]["h"]["dtype"] == "bfloat16"
    assert sorted(p.name for p in ck.iterdir()) == sorted(["meta.json", meta["state"]])


def test_keys_are_dotted_tree_paths():
    """Attribute names and sequence indices joined by '.': stable, readable, file-name safe."""
    keys, _, _ = checkpoint._named_leaves({"opt": (_state(),)})
    assert keys == ["opt.0.params.a", "opt.0.params.b", "opt.0.step", "opt.0.key"]


def test_a_reordered_tree_restores_by_name(tmp_path):
    """A `like` whose fields come in another order (b before a, step before params) gets each
    array by its name: positional restore would put a's values into b (same shape)."""

    class Params2(NamedTuple):
        b: np.ndarray
        a: np.ndarray

    class State2(NamedTuple):
        step: np.ndarray
        key: np.ndarray
        params: Params2

    st = _state()
    checkpoint.save(tmp_path / "ck", st, CFG)
    like = State2(np.int32(0), np.zeros(2, np.uint32), Params2(np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32)))
    back = checkpoint.restore(tmp_path / "ck", like, CFG)
    assert type(back) is State2
    np.testing.assert_array_equal(back.params.a, st.params.a)
    np.testing.assert_array_equal(back.params.b, st.params.b)
    assert int(back.step) == 3


def test_swapped_stage_weights_are_refused_naming_the_key(tmp_path):
    """The policy's two stages have identical shapes, so a state file with stage 1's arrays
    stored under stage 2's keys and vice versa passes every shape check; the sha256 in
    meta.json catches it. The key named is the first one, in flatten order, whose stage-1 and
    stage-2 arrays differ (zero-initialised biases and unit norm scales are equal, so
    swapping those changes nothing)."""
    net = dataclasses.replace(CFG.net, image_size=16, patch=4, width=32, heads=2, im_channels=8, head_hidden=16)

    class PolicyState(NamedTuple):
        params: policy.PolicyParams
        step: jax.Array

    st = PolicyState(policy.init_policy(jax.random.PRNGKey(0), net), jnp.int32(0))
    assert jax.tree.map(jnp.shape, st.params.stage1) == jax.tree.map(jnp.shape, st.params.stage2)
    ck = checkpoint.save(tmp_path / "ck", st, CFG)
    f = _state_file(ck)
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    swap = {k: k.replace("stage1", "@").replace("stage2", "stage1").replace("@", "stage2") for k in arrays}
    with open(f, "wb") as out:
        np.savez(out, **{k: arrays[swap[k]] for k in arrays})
    keys, _, _ = checkpoint._named_leaves(st)
    first = next(k for k in keys if k.startswith("params.stage1.") and not np.array_equal(arrays[k], arrays[swap[k]]))
    _one_line_error(rf"{f}: array {first} does not match its sha256 .*\(corrupt or swapped\)", checkpoint.restore, ck, st, CFG)


def test_key_set_shape_and_dtype_mismatches_name_the_key(tmp_path):
    """Each refusal names the key: one `like` has and the checkpoint lacks, one the checkpoint
    has and `like` lacks, and one whose shape or dtype differs."""

    class More(NamedTuple):
        params: Params
        step: np.ndarray
        key: np.ndarray
        extra: np.ndarray

    class Less(NamedTuple):
        params: Params
        step: np.ndarray

    st = _state()
    ck = checkpoint.save(tmp_path / "ck", st, CFG)
    _one_line_error("no array extra, which this model has", checkpoint.restore, ck, More(*st, np.zeros(1)), CFG)
    _one_line_error("has an array key, which this model lacks", checkpoint.restore, ck, Less(st.params, st.step), CFG)
    wide = st._replace(params=Params(np.zeros((3, 5), np.float32), st.params.b))
    _one_line_error(r"array params.a is float32\[3, 4\], this model wants float32\[3, 5\]", checkpoint.restore, ck, wide, CFG)
    f64 = st._replace(params=Params(st.params.a, st.params.b.astype(np.float64)))
    _one_line_error(r"array params.b is float32\[3, 4\], this model wants float64\[3, 4\]", checkpoint.restore, ck, f64, CFG)


def _zero(f):
    f.write_bytes(b"")


def _truncate(f):
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _flip_a_data_bit(f):
    # The last byte of params.b's data (the member's end, past its .npy header): the zip's
    # CRC-32 or our sha256 must catch it.
    with zipfile.ZipFile(f) as z:
        info = z.getinfo("params.b.npy")
    raw = bytearray(f.read_bytes())
    h = info.header_offset  # local header: 30 bytes, then the name and the extra field
    start = h + 30 + int.from_bytes(raw[h + 26:h + 28], "little") + int.from_bytes(raw[h + 28:h + 30], "little")
    raw[start + info.compress_size - 1] ^= 0x01
    f.write_bytes(bytes(raw))


def _garbage(f):
    f.write_bytes(b"not an npz at all")


def _missing(f):
    f.unlink()


@pytest.mark.parametrize("damage", [_zero, _truncate, _flip_a_data_bit, _garbage, _missing])
def test_a_damaged_state_file_is_a_one_line_error_naming_it(tmp_path, damage):
    """Zero bytes, half a file, one flipped bit, not a zip, or no file: each is refused in one
    line naming the state file."""
    ck = checkpoint.save(tmp_path / "ck", _state(), CFG)
    f = _state_file(ck)
    damage(f)
    _one_line_error(rf"^{f}: ", checkpoint.restore, ck, _state(), CFG)


def test_damaged_meta_json_is_a_one_line_error_naming_it(tmp_path):
    ck = checkpoint.save(tmp_path / "ck", _state(), CFG)
    (ck / "meta.json").write_text('{"schema": 2, "step"')
    _one_line_error(rf"^{ck / 'meta.json'}: unreadable checkpoint metadata", checkpoint.restore, ck, _state(), CFG)
    # A meta.json naming a file outside the checkpoint directory is malformed, not followed.
    ck = checkpoint.save(tmp_path / "ck2", _state(), CFG)
    meta = json.loads((ck / "meta.json").read_text())
    (ck / "meta.json").write_text(json.dumps({**meta, "state": "../elsewhere.npz"}))
    _one_line_error("malformed checkpoint metadata", checkpoint.restore, ck, _state(), CFG)


def test_checkpoint_error_is_bad_input_and_a_missing_path_says_so(tmp_path):
    """CheckpointError is the project's user error (cli prints one line and exits 2)."""
    assert issubclass(checkpoint.CheckpointError, BadInput) and issubclass(checkpoint.CheckpointError, ValueError)
    _one_line_error("not a checkpoint", checkpoint.restore, tmp_path / "nothing", _state(), CFG)


# The writer's steps in order, for a first save (built beside the path, renamed into place) and
# for one replacing a checkpoint; test_the_kill_test_covers_every_step checks these lists.
FIRST_STEPS = ["state", "meta", "rename", "clean"]
REPLACE_STEPS = ["state", "meta", "clean"]

_WRITER = """
import os, signal, sys
from typing import NamedTuple
import numpy as np
from cpjax import config
from cpjax.train import checkpoint

class S(NamedTuple):
    w: np.ndarray
    step: np.ndarray

path, kill_in, kill_after = sys.argv[1], int(sys.argv[2]), sys.argv[3]
cfg = config.preset("cpu_tiny")
for i in (1, 2):
    if i == kill_in:
        checkpoint._after_step = lambda name: name == kill_after and os.kill(os.getpid(), signal.SIGKILL)
    checkpoint.save(path, S(np.full((256, 256), i, np.float32), np.int32(i)), cfg)
"""


class S(NamedTuple):
    w: np.ndarray
    step: np.ndarray


def _s(i):
    return S(np.full((256, 256), i, np.float32), np.int32(i))


def _kill_writer(ck: Path, kill_in: int, kill_after: str):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", _WRITER, str(ck), str(kill_in), kill_after], env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr


def test_the_kill_test_covers_every_step(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(checkpoint, "_after_step", seen.append)
    checkpoint.save(tmp_path / "ck", _s(1), CFG)
    assert seen == FIRST_STEPS
    seen.clear()
    checkpoint.save(tmp_path / "ck", _s(2), CFG)
    assert seen == REPLACE_STEPS


@pytest.mark.parametrize("kill_after", REPLACE_STEPS)
def test_a_writer_killed_while_replacing_leaves_a_complete_checkpoint(tmp_path, kill_after):
    """A process saves checkpoint 1, then is SIGKILLed after a step of saving checkpoint 2.
    Until meta.json is replaced it names checkpoint 1's state file, which is still there; from
    then on it names checkpoint 2's, complete and fsynced before: so a kill after "state"
    leaves 1, after "meta" or "clean" leaves 2, never none. The next save removes what the
    killed writer left (an orphan state file), leaving exactly meta.json and one state file."""
    ck = tmp_path / "ck"
    _kill_writer(ck, 2, kill_after)
    expected = 1 if kill_after == "state" else 2
    _assert_same(checkpoint.restore(ck, _s(0), CFG), _s(expected))
    assert len(list(ck.glob("state-*.npz"))) == (2 if kill_after in ("state", "meta") else 1)
    checkpoint.save(ck, _s(3), CFG)
    assert sorted(p.name for p in ck.iterdir()) == sorted(["meta.json", _state_file(ck).name])
    _assert_same(checkpoint.restore(ck, _s(0), CFG), _s(3))


@pytest.mark.parametrize("kill_after", FIRST_STEPS)
def test_a_writer_killed_in_its_first_save_leaves_none_or_all(tmp_path, kill_after):
    """A first checkpoint is built in a hidden sibling and renamed into place, so a kill before
    the rename leaves no checkpoint at the path (the training loop would otherwise read a
    half-built directory as a run to resume), one after it the whole of checkpoint 1; the
    next save removes the hidden sibling."""
    ck = tmp_path / "ck"
    _kill_writer(ck, 1, kill_after)
    if kill_after in ("state", "meta"):
        assert not ck.exists() and [p.name[:8] for p in tmp_path.iterdir()] == [".ck.tmp-"]
    else:
        _assert_same(checkpoint.restore(ck, _s(0), CFG), _s(1))
    checkpoint.save(ck, _s(3), CFG)
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]
    _assert_same(checkpoint.restore(ck, _s(0), CFG), _s(3))


def _schema1(ck: Path, st, cfg, vocab=("push", "the")):
    """A checkpoint as the schema 1 writer made it: `leaf_i` in flatten order, no records."""
    ck.mkdir()
    leaves = [np.asarray(x) for x in jax.tree.leaves(st)]
    np.savez(ck / "state.npz", **{f"leaf_{i}": x for i, x in enumerate(leaves)})
    meta = {"schema": 1, "step": int(st.step), "config": cfgmod.flatten(cfg), "vocab": list(vocab),
            "leaves": [[list(x.shape), str(x.dtype)] for x in leaves]}
    (ck / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


def test_a_schema1_checkpoint_restores_in_flatten_order_and_is_replaced_by_schema2(tmp_path):
    """Schema 1 stored no names: it restores in flatten order with shapes checked (a tree
    reordered since would not be caught, as before). A config field missing from it still
    reads from ADDED_FIELDS, its stored vocabulary is read, and the next save turns the
    directory into schema 2 (state.npz removed)."""
    ck = tmp_path / "ck"
    st = _state()
    _schema1(ck, st, CFG)
    _assert_same(checkpoint.restore(ck, st, CFG), st)
    assert checkpoint.read_vocab(ck) == ("push", "the")
    _one_line_error(r"array 0 is float32\[3, 4\], this model wants float32\[4, 3\]", checkpoint.restore, ck,
                    st._replace(params=Params(np.zeros((4, 3), np.float32), st.params.b)), CFG)
    meta = json.loads((ck / "meta.json").read_text())
    del meta["config"]["net.hand_pose"]
    (ck / "meta.json").write_text(json.dumps(meta))
    assert checkpoint.read_meta(ck)["config"]["net.hand_pose"] is False
    checkpoint.save(ck, _state(4), CFG)
    assert checkpoint.read_meta(ck)["schema"] == 2 and not (ck / "state.npz").exists()
    _assert_same(checkpoint.restore(ck, st, CFG), _state(4))


def test_vocabulary_is_stored_and_not_checked(tmp_path):
    """The vocabulary is stored for the caller to tokenize with; restore does not compare it
    with today's tasks (any list restores), and a checkpoint saved without one reads as ()."""
    ck = checkpoint.save(tmp_path / "ck", _state(), CFG, vocab=("zebra", "apple"))
    assert checkpoint.read_vocab(ck) == ("zebra", "apple")
    _assert_same(checkpoint.restore(ck, _state(), CFG), _state())
    assert checkpoint.read_vocab(checkpoint.save(tmp_path / "bare", _state(), CFG)) == ()


def test_non_finite_config_values_are_strict_json_strings(tmp_path):
    """meta.json has no Infinity/NaN tokens (a strict parser reads it); clip_norm=inf is stored
    as "inf", rebuilds the same config, matches it on restore, and differs from clip_norm=0.0."""
    inf = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, clip_norm=float("inf")))
    ck = checkpoint.save(tmp_path / "ck", _state(), inf)

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    meta = json.loads((ck / "meta.json").read_text(), parse_constant=refuse)
    assert meta["config"]["train.clip_norm"] == "inf"
    assert checkpoint.config_of(ck) == inf  # the string reads back as the float through the config parser
    _assert_same(checkpoint.restore(ck, _state(), inf), _state())
    _one_line_error("train.clip_norm='inf', this config has train.clip_norm=0.0", checkpoint.restore, ck, _state(), CFG)
