"""Atomic checkpoints of a TrainState: every leaf bit for bit, the step, the key, the config.

A checkpoint is a directory holding `state.npz` (leaf i of the flattened state as `leaf_i`)
and `meta.json` (schema, step, config, leaf shapes and dtypes). It is written into a temporary
sibling and renamed into place, so a crash mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np

from cpjax.nets import text

SCHEMA = 1
# Fields that may differ between a checkpoint and the run that resumes it (net.remat,
# net.remat_blocks and net.remat_policy change only what the backward pass stores, net.attention and
# net.scan_blocks only how the same function is computed; none the parameters).
RESUMABLE_DIFFERENCES = ("train.log_every", "train.ckpt_every", "train.steps", "eval.", "net.remat", "net.attention", "net.scan_blocks")
# Config fields added after checkpoints were first written, each with the value that does what
# the code did before the field existed: `read_meta` gives a checkpoint that lacks one this
# value, so it restores, resumes and evaluates as what it is (a field missing from here reads
# as None, which matches no config).
ADDED_FIELDS = {"train.fold_yaw": False, "net.hand_pose": False}


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, or was made with another config."""


def _flat_config(cfg) -> dict:
    out = {}

    def walk(prefix, obj):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(f"{prefix}{f.name}.", v)
            else:
                out[f"{prefix}{f.name}"] = v

    walk("", cfg)
    return out


def save(path: str | os.PathLike, state, cfg) -> Path:
    """Write `state` (any pytree of arrays) with `cfg`; replaces an older checkpoint at path."""
    path = Path(os.path.abspath(os.fspath(path)))
    path.parent.mkdir(parents=True, exist_ok=True)
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        with open(tmp / "state.npz", "wb") as f:
            np.savez(f, **{f"leaf_{i}": x for i, x in enumerate(leaves)})
        meta = {"schema": SCHEMA, "step": int(np.asarray(state.step)), "config": _flat_config(cfg),
                "vocab": list(text.task_vocabulary()), "leaves": [[list(x.shape), str(x.dtype)] for x in leaves]}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.rename(path, old)
        os.rename(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_meta(path: str | os.PathLike) -> dict:
    """meta.json of a checkpoint; CheckpointError naming the file if absent or unreadable."""
    f = Path(path) / "meta.json"
    try:
        meta = json.loads(f.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: not a checkpoint (no meta.json)") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{f}: unreadable checkpoint metadata ({e})") from None
    if meta.get("schema") != SCHEMA:
        raise CheckpointError(f"{f}: checkpoint schema {meta.get('schema')!r}, this code reads {SCHEMA}")
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{f}: checkpoint metadata without a config")
    meta["config"] = {**ADDED_FIELDS, **meta["config"]}
    return meta


def check_config(meta: dict, cfg, path, allowed: tuple[str, ...] = RESUMABLE_DIFFERENCES, only: str = "") -> None:
    """CheckpointError naming the first config field (under `only`, e.g. "net.") that differs
    between the checkpoint and `cfg`, other than the `allowed` prefixes."""
    have, want = meta["config"], json.loads(json.dumps(_flat_config(cfg)))
    for k in sorted(set(have) | set(want)):
        if not k.startswith(only) or any(k.startswith(a) for a in allowed):
            continue
        if have.get(k) != want.get(k):
            raise CheckpointError(
                f"{path}: checkpoint made with {k}={have.get(k)!r}, this config has {k}={want.get(k)!r}")


def restore(path: str | os.PathLike, like, cfg, allowed: tuple[str, ...] = RESUMABLE_DIFFERENCES, only: str = ""):
    """The checkpoint's state, with `like`'s tree structure (a freshly initialised state).

    Checks the config (see `check_config`) and every leaf's shape and dtype against `like`.
    """
    meta = read_meta(path)
    check_config(meta, cfg, path, allowed, only)
    vocab, now = meta.get("vocab", []), list(text.task_vocabulary())
    if now[: len(vocab)] != vocab:
        raise CheckpointError(f"{path}: its instruction vocabulary is not a prefix of this code's task vocabulary "
                              "(tasks were removed or reordered since it was trained)")
    ref, treedef = jax.tree.flatten(like)
    try:
        with np.load(Path(path) / "state.npz") as z:
            leaves = [z[f"leaf_{i}"] for i in range(len(z.files))]
    except (OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"{Path(path) / 'state.npz'}: unreadable checkpoint state ({e})") from None
    if len(leaves) != len(ref):
        raise CheckpointError(f"{path}: checkpoint has {len(leaves)} arrays, this model has {len(ref)}")
    for i, (a, r) in enumerate(zip(leaves, ref)):
        if a.shape != tuple(r.shape) or a.dtype != r.dtype:
            raise CheckpointError(f"{path}: array {i} is {a.dtype}{list(a.shape)}, this model wants {r.dtype}{list(r.shape)}")
    return jax.tree.unflatten(treedef, leaves)
