"""The NaN guard never lets poisoned parameters out: a step whose update is not finite returns
its input state bit for bit (even where the loss and the gradient were finite), `checkpoint.save`
refuses a state holding an inf or nan before writing anything, and `checkpoint.restore` refuses
a checkpoint holding one (schema 1 and 2) unless asked to load it for debugging.

One step is compiled, with a learning rate of 1e38 (constant after one warm-up step), shared by
the module's tests; the checkpoint tests need no compiled step.
"""

import hashlib
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpjax import config as cfgmod
from cpjax.sim.tasks import vocabulary
from cpjax.train import checkpoint, data
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.state import init_state
from cpjax.train.step import make_train_step

sys.path.insert(0, str(Path(__file__).parent))
from test_train import tiny_config, write_demos  # noqa: E402

# lr(0) = 0 (the warm-up), then 1e38: train.steps is large so the cosine stays at the peak.
# LAMB moves each leaf by lr * ||w||, which overflows float32 in the second update while that
# step's loss and gradient, computed from the old weights, are still finite.
CFG = tiny_config(lr=1e38, warmup=1, steps=1000, ckpt_every=1)


def _host(tree):
    """Copies on the host (the step donates its input state, so views of it would not last)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


@pytest.fixture(scope="module")
def fresh():
    """A fresh state of CFG on the host, also the `like` of every restore. Initialised under one
    jit, which the persistent compilation cache keeps (the eager init's many small programs are
    too quick for it, and take ~10 s on a small CPU every run)."""
    return _host(jax.jit(init_state, static_argnums=0)(CFG))


@pytest.fixture(scope="module")
def compiled(tmp_path_factory, fresh):
    """CFG's compiled step and device-resident demos."""
    demos = write_demos(tmp_path_factory.mktemp("demos") / "d")
    samples, index = data.load_samples(demos, CFG.train.task_list, CFG.net.text_len, CFG.net.text_vocab, vocabulary())
    mesh = make_mesh()
    return mesh, make_train_step(CFG, mesh, fresh.params), replicate(samples, mesh), replicate(index, mesh)


def _same_bits(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.asarray(x).shape == np.asarray(y).shape
        and np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(la, lb))


def _float_leaves_finite(tree) -> bool:
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact))


def _files(root: Path) -> dict:
    """Every file under `root` (a checkpoint's parent: hidden temporaries included), by path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _plant(state, key: str, values, at=0):
    """`state` (host copy) with `values` written into the leaf named `key` from flat index `at`."""
    keys, leaves, treedef = checkpoint._named_leaves(state)
    leaves = list(leaves)
    x = np.array(leaves[keys.index(key)], copy=True)
    x.reshape(-1)[at:at + len(values)] = values
    leaves[keys.index(key)] = x
    return jax.tree.unflatten(treedef, leaves)


def test_a_non_finite_update_returns_the_input_state_bit_for_bit(compiled, fresh, tmp_path):
    """Run the step (checkpointing after each, as the loop does with ckpt_every=1) until
    `finite` is False: the state returned is the one passed in, bit for bit (params, opt_state,
    step, key), all finite, so every later call repeats the same failing step; the loss and
    gradient norm of that step were finite, so only the check of the update caught it; and the
    checkpoint is the last good state."""
    mesh, step, samples, index = compiled
    cfg = CFG
    state = replicate(_host(fresh), mesh)  # a private copy: the step donates its input
    ck = tmp_path / "checkpoint"
    for _ in range(6):
        before = _host(state)
        state, m = step(state, samples, index)
        if not bool(m["finite"]):
            break
        checkpoint.save(ck, state, cfg)
    else:
        pytest.fail("lr=1e38 never made a step non-finite")
    after = _host(state)
    assert int(before.step) >= 1  # the warm-up step (lr 0) was good and checkpointed
    for field in ("params", "opt_state", "step", "key"):
        assert _same_bits(getattr(after, field), getattr(before, field)), field
    assert _float_leaves_finite(after)
    assert np.isfinite(float(m["total"])) and np.isfinite(float(m["grad_norm"]))
    # Every later call repeats the same failing step.
    again, m2 = step(state, samples, index)
    assert not bool(m2["finite"]) and _same_bits(_host(again), before)
    # What the loop would save at this checkpoint step is the good state, and restores as it.
    checkpoint.save(ck, after, cfg)
    assert _same_bits(checkpoint.restore(ck, fresh, cfg), before)


def test_save_refuses_a_non_finite_state_and_keeps_the_previous_checkpoint(fresh, tmp_path):
    """A planted inf (and nan) is refused before anything is written: the error names the first
    key and its count, the previous checkpoint's files are byte-identical and it restores; a
    first save leaves no directory and no temporary behind."""
    cfg, good = CFG, fresh
    ck = checkpoint.save(tmp_path / "checkpoint", good, cfg)
    files = _files(tmp_path)
    keys, _, _ = checkpoint._named_leaves(good)
    first, later = keys[2], keys[-3]  # a parameter and an optimizer moment
    assert first.startswith("params.") and later.startswith("opt_state.")
    bad = _plant(_plant(good, first, [np.inf, -np.inf, np.nan], at=1), later, [np.nan])
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.save(ck, bad, cfg)
    msg = str(e.value)
    assert "\n" not in msg and f"array {first} holds 3 non-finite values" in msg and "1 more arrays" in msg, msg
    assert _files(tmp_path) == files
    assert _same_bits(checkpoint.restore(ck, fresh, cfg), good)

    with pytest.raises(checkpoint.CheckpointError, match=f"array {later} holds 1 non-finite values.*nothing was written"):
        checkpoint.save(tmp_path / "fresh", _plant(good, later, [np.nan]), cfg)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint"] and _files(tmp_path) == files


def _sha256(x: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(x).reshape(-1).view(np.uint8)).hexdigest()


def test_restore_refuses_a_checkpoint_holding_a_nan_unless_asked(fresh, tmp_path):
    """A state file rewritten with a nan, its sha256 record in meta.json updated to match (so
    only the finiteness check can catch it), is refused in one line naming the key; with
    allow_nonfinite=True it loads, nan and all."""
    cfg, good = CFG, fresh
    ck = checkpoint.save(tmp_path / "checkpoint", good, cfg)
    meta = json.loads((ck / "meta.json").read_text())
    state_file = ck / meta["state"]
    with np.load(state_file) as z:
        arrays = {k: z[k] for k in z.files}
    key = next(k for k in arrays if k.startswith("params.") and arrays[k].size > 4)
    arrays[key].reshape(-1)[4] = np.nan
    np.savez(state_file, **arrays)
    meta["arrays"][key]["sha256"] = _sha256(arrays[key])
    (ck / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))

    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.restore(ck, fresh, cfg)
    msg = str(e.value)
    assert "\n" not in msg and f"array {key} holds 1 non-finite values" in msg and "allow_nonfinite=True" in msg, msg
    back = checkpoint.restore(ck, fresh, cfg, allow_nonfinite=True)
    got = dict(zip(*checkpoint._named_leaves(back)[:2]))
    assert np.isnan(got[key].reshape(-1)[4]) and int(np.sum(~np.isfinite(got[key]))) == 1


def test_a_schema1_checkpoint_holding_a_nan_is_refused(fresh, tmp_path):
    """Schema 1 (`leaf_i` in flatten order, no records) is checked too: refused naming the
    leaf and the key it is read as; allow_nonfinite=True loads it."""
    cfg = CFG
    keys, leaves, _ = checkpoint._named_leaves(fresh)
    i = next(i for i, k in enumerate(keys) if k.startswith("opt_state.mu."))  # a float moment
    leaves[i] = np.array(leaves[i], copy=True)
    leaves[i].reshape(-1)[0] = np.nan
    ck = tmp_path / "checkpoint"
    ck.mkdir()
    np.savez(ck / "state.npz", **{f"leaf_{j}": np.asarray(x) for j, x in enumerate(leaves)})
    meta = {"schema": 1, "step": 0, "config": cfgmod.flatten(cfg), "vocab": [],
            "leaves": [[list(np.shape(x)), str(np.asarray(x).dtype)] for x in leaves]}
    (ck / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))

    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.restore(ck, fresh, cfg)
    msg = str(e.value)
    assert "\n" not in msg and f"array leaf_{i} (read as {keys[i]}) holds 1 non-finite values" in msg, msg
    back = checkpoint.restore(ck, fresh, cfg, allow_nonfinite=True)
    assert np.isnan(np.asarray(jax.tree.leaves(back)[i]).reshape(-1)[0])
