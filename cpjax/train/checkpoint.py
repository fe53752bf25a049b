"""Crash-safe, verified checkpoints of a TrainState: every leaf bit for bit, the step, the key, the config.

A checkpoint is a directory (format in docs/checkpoints.md) holding
- `state-<step>-<random>.npz`: every leaf of the state stored under its tree path
  (`params.stage1.patch.w`, `opt_state.mu.text.embed`, `step`), so leaves are found by name,
  never by position;
- `meta.json`: schema, step, config, vocabulary, the name of the state file, and for every
  key its shape, dtype and sha256.

`save` writes a new state file in full, then atomically replaces meta.json to name it, then
removes files meta.json no longer names: at every instant meta.json names a complete state
file, so a crash leaves the previous checkpoint or the new one, never none. `save` refuses a
state holding a non-finite float (inf or nan) before writing anything, so a poisoned state never
replaces a good checkpoint. `restore` checks the config, the key set, every key's shape, dtype
and checksum, and that every float array is finite. Impure (file I/O).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import secrets
import zipfile
import zlib
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import config as cfgmod
from cpjax import io
from cpjax.errors import BadInput

SCHEMA = 2  # 2: arrays keyed by tree path, with checksums; 1: `state.npz` of `leaf_i` in flatten order
META = "meta.json"
# Fields that may differ between a checkpoint and the run that resumes it (net.remat,
# net.remat_blocks and net.remat_policy change only what the backward pass stores, net.attention and
# net.scan_blocks only how the same function is computed; none the parameters).
RESUMABLE_DIFFERENCES = ("train.log_every", "train.ckpt_every", "train.steps", "eval.", "net.remat", "net.attention", "net.scan_blocks")
# Config fields added after checkpoints were first written, each with the value that does what
# the code did before the field existed: `read_meta` gives a checkpoint that lacks one this
# value, so it restores, resumes and evaluates as what it is (a field missing from here reads
# as None, which matches no config).
ADDED_FIELDS = {"train.fold_yaw": False, "net.hand_pose": False,
                # L_cgc's, added with variant B: an older checkpoint is variant A, which reads none
                # of them, so the defaults of the time they were added stand in.
                "train.cgc_weight": 1.0, "train.cgc_tau": 0.01, "train.cgc_zeta": 0.1, "train.cgc_keypoints": 300,
                "train.cgc_nms_radius": 4, "train.cgc_stage2": False, "train.cgc_noisy": False,
                "sim.record_all": False, "sim.record_stride": 1,
                # The dynamic-view stream's section, added with variants C-F: an older policy
                # checkpoint is variant A or B, which reads none of it (ADDED_SECTIONS).
                "dynamic.gaze": "", "dynamic.gaze_set": "", "dynamic.top_k": 64}
# Sections added after checkpoints were first written, and the section a checkpoint that
# should have them does have: a policy's (with net.) gets dynamic., a gaze pretraining's not.
ADDED_SECTIONS = {"dynamic": "net"}

# Tests set this to a function called with each step's name ("state", "meta", "rename",
# "clean") once that step is on disk, e.g. to kill the writer there.
_after_step: Callable[[str], None] | None = None

_STATE_FILE = re.compile(r"state-[A-Za-z0-9_-]+\.npz")
_KEY_PART = re.compile(r"[A-Za-z0-9_-]+")
# What a damaged npz raises while being read: a truncated or zero-byte file, a bad zip
# directory or CRC, a bad .npy header, a member missing.
_READ_ERRORS = (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error)


# What a refusal to restore a non-finite array adds to its one line.
_NON_FINITE_HINT = "; not restored (restore(..., allow_nonfinite=True) loads it, for debugging)"


class CheckpointError(BadInput):
    """A checkpoint that is missing, corrupt, or was made with another config."""


def _json_value(v):
    # meta.json is strict JSON, which has no inf or nan: such a config value (train.clip_norm=inf
    # is a fair way to say "no clipping") is written as the string float() reads back, rather
    # than refused, which would lose a run at its first checkpoint.
    return str(v) if isinstance(v, float) and not math.isfinite(v) else v


def _json_config(cfg) -> dict:
    """The flat config as meta.json holds it (tuples as lists, non-finite floats as strings)."""
    return json.loads(json.dumps({k: _json_value(v) for k, v in cfgmod.flatten(cfg).items()}, allow_nan=False))


def _key(path) -> str:
    """A leaf's tree path as a dotted name: `params.stage1.patch.w`, `opt_state.mu.text.embed`."""
    parts = []
    for p in path:
        part = str(getattr(p, "name", getattr(p, "key", getattr(p, "idx", p))))
        if not _KEY_PART.fullmatch(part):
            # Names become zip member names and are joined with "."; one that holds a "." or a
            # "/" could make two leaves share a key, or escape into a folder.
            raise CheckpointError(f"cannot checkpoint the leaf at {jax.tree_util.keystr(path)}: "
                                  f"{part!r} is not a name of letters, digits, '_' and '-'")
        parts.append(part)
    return ".".join(parts) or "root"


def _named_leaves(tree) -> tuple[list[str], list, object]:
    """(keys, leaves, treedef) of a pytree, in its flatten order."""
    with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [_key(p) for p, _ in with_path], [x for _, x in with_path], treedef


def _sha256(x: np.ndarray) -> str:
    # sha256 of the C-order bytes; about 1.4 GB/s on a CPU with SHA instructions (0.2 s for a
    # 300 MB state, see docs/checkpoints.md), so no faster, weaker hash is needed.
    return hashlib.sha256(np.ascontiguousarray(x).reshape(-1).view(np.uint8)).hexdigest()


def _non_finite(x: np.ndarray) -> int:
    """How many elements of `x` are inf or nan (0 for integer and bool arrays). Floating by
    jnp's rule, which counts ml_dtypes' bfloat16 and kin (NumPy's does not)."""
    if not jnp.issubdtype(x.dtype, jnp.inexact) or x.size == 0:
        return 0
    # Fast path: min and max propagate a nan and show an inf, with no temporary array (0.06 s
    # for 300 MB of float32, against 0.3 s to count; the sha256 takes 0.2-0.3 s).
    if jnp.issubdtype(x.dtype, jnp.floating) and np.isfinite(x.min()) and np.isfinite(x.max()):
        return 0
    return int(x.size - np.count_nonzero(np.isfinite(x)))


def _non_finite_error(where, key: str, x: np.ndarray) -> str:
    return f"{where}: array {key} holds {_non_finite(x)} non-finite values (inf or nan) of {x.size}"


def _record(x: np.ndarray) -> dict:
    return {"shape": list(x.shape), "dtype": str(x.dtype), "sha256": _sha256(x)}


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _step(name: str) -> None:
    if _after_step is not None:
        _after_step(name)


def save(path: str | os.PathLike, state, cfg, *, vocab=()) -> Path:
    """Write `state` (a pytree of arrays with a `.step`) made with `cfg` and tokenized with
    `vocab` as the checkpoint directory `path`, replacing one there; returns the path.

    Crash-safe: at every instant `path` holds the previous checkpoint or the new one, complete.
    Files left by a writer killed earlier are removed. A state with a non-finite float anywhere
    is refused (CheckpointError naming the first such key and its count) before anything is
    written: `path` stays as it was.
    """
    path = Path(os.path.abspath(os.fspath(path)))
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"{path}: not a checkpoint directory (a file is there)")
    keys, leaves, _ = _named_leaves(jax.device_get(state))
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise CheckpointError(f"cannot checkpoint this state: two leaves are named {dup}")
    arrays = {k: np.asarray(x) for k, x in zip(keys, leaves)}
    step = int(np.asarray(state.step))
    bad = [k for k, x in arrays.items() if _non_finite(x)]
    if bad:
        more = f" (and {len(bad) - 1} more arrays)" if len(bad) > 1 else ""
        kept = "the checkpoint there is kept as it was" if path.exists() else "nothing was written"
        raise CheckpointError(f"refusing to checkpoint step {step}: "
                              f"{_non_finite_error(path, bad[0], arrays[bad[0]])}{more}; {kept}")
    fresh = not path.exists()
    # A first checkpoint is built in a hidden sibling and renamed into place, so `path` exists
    # only once it is complete (the training loop reads an existing path as a run to resume).
    where = io.temp_dir_beside(path) if fresh else path
    name, named = f"state-{step:08d}-{secrets.token_hex(4)}.npz", False
    try:
        with open(where / name, "xb") as f:
            _write_npz(f, arrays)
            f.flush()
            os.fsync(f.fileno())
        io.fsync_dir(where)
        _step("state")
        meta = {"schema": SCHEMA, "step": step, "config": _json_config(cfg), "vocab": [str(w) for w in vocab],
                "state": name, "arrays": {k: _record(x) for k, x in arrays.items()}}
        io.write_text(where / META, json.dumps(meta, indent=1, sort_keys=True, allow_nan=False))
        named = True
        _step("meta")
        if fresh:
            os.rename(where, path)
            io.fsync_dir(path.parent)
            _step("rename")
    except BaseException:  # e.g. a full disk: leave what was there as it was
        if fresh:
            io.remove(where)
        elif not named:
            io.remove(where / name)
        raise
    _clean(path, name)
    _step("clean")
    return path


def _write_npz(f, arrays: dict) -> None:
    # What np.savez does, but without its keyword arguments, which a leaf named `file` or
    # `allow_pickle` would collide with.
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for k, x in arrays.items():
            with zf.open(f"{k}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, x, allow_pickle=False)


def _clean(path: Path, keep: str) -> None:
    """Remove what this checkpoint no longer names: older state files (and schema 1's
    `state.npz`), meta.json temporaries, and hidden siblings of killed first saves or of the
    schema 1 writer's rename."""
    for f in path.iterdir():
        if (f.name.startswith("state") and f.suffix == ".npz" and f.name != keep) or f.name.startswith(".meta.tmp-"):
            io.remove(f)
    for f in path.parent.iterdir():
        if f.name.startswith((f".{path.name}.tmp-", f".{path.name}.old-")):
            io.remove(f)


def read_meta(path: str | os.PathLike) -> dict:
    """meta.json of a checkpoint (schema 1 or 2), config fields added since filled from
    ADDED_FIELDS; CheckpointError naming the file if absent, unreadable or malformed."""
    f = Path(path) / META
    try:
        meta = json.loads(f.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: not a checkpoint (no meta.json)") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{f}: unreadable checkpoint metadata ({_one_line(e)})") from None
    if not isinstance(meta, dict) or meta.get("schema") not in (1, SCHEMA):
        schema = meta.get("schema") if isinstance(meta, dict) else None
        raise CheckpointError(f"{f}: checkpoint schema {schema!r}, this code reads 1 and {SCHEMA}")
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{f}: checkpoint metadata without a config")
    if meta["schema"] == SCHEMA:
        arrays = meta.get("arrays")
        if not (isinstance(meta.get("state"), str) and _STATE_FILE.fullmatch(meta["state"]) and isinstance(arrays, dict)
                and all(isinstance(r, dict) and isinstance(r.get("shape"), list) and isinstance(r.get("dtype"), str)
                        and isinstance(r.get("sha256"), str) for r in arrays.values())):
            raise CheckpointError(f"{f}: malformed checkpoint metadata (state file name or array records)")
    # A schema 1 meta.json may hold Infinity or NaN; read them as save writes them today.
    # Fields of a section the saved config has (a policy's train., net., sim.), so a checkpoint
    # of another config (the gaze pretraining's) gets none of the policy's.
    config = {k: _json_value(v) for k, v in meta["config"].items()}
    sections = {k.split(".")[0] for k in config if "." in k}
    sections |= {new for new, has in ADDED_SECTIONS.items() if has in sections}
    meta["config"] = {**{k: v for k, v in ADDED_FIELDS.items() if k.split(".")[0] in sections}, **config}
    return meta


def read_vocab(path: str | os.PathLike) -> tuple[str, ...]:
    """The instruction vocabulary the checkpoint was trained with (empty if it stores none);
    tokenize with it, not with today's task list."""
    vocab = read_meta(path).get("vocab", [])
    if not (isinstance(vocab, list) and all(isinstance(w, str) for w in vocab)):
        raise CheckpointError(f"{Path(path) / META}: malformed checkpoint vocabulary")
    return tuple(vocab)


def config_of(path: str | os.PathLike):
    """The Config a checkpoint was trained with: its preset with every stored field as an
    override; CheckpointError naming the checkpoint if a field no longer parses."""
    try:
        return cfgmod.from_flat(read_meta(path)["config"])
    except cfgmod.ConfigError as e:
        raise CheckpointError(f"{path}: {e}") from None


def check_config(meta: dict, cfg, path, allowed: tuple[str, ...] = RESUMABLE_DIFFERENCES, only: str = "") -> None:
    """CheckpointError naming the first config field (under `only`, e.g. "net.") that differs
    between the checkpoint and `cfg`, other than the `allowed` prefixes."""
    have, want = meta["config"], _json_config(cfg)
    for k in sorted(set(have) | set(want)):
        if not k.startswith(only) or any(k.startswith(a) for a in allowed):
            continue
        if have.get(k) != want.get(k):
            raise CheckpointError(
                f"{path}: checkpoint made with {k}={have.get(k)!r}, this config has {k}={want.get(k)!r}")


def restore(path: str | os.PathLike, like, cfg, allowed: tuple[str, ...] = RESUMABLE_DIFFERENCES, only: str = "",
            *, allow_nonfinite: bool = False):
    """The checkpoint's state (NumPy leaves) with `like`'s tree structure (e.g. a freshly
    initialised state), each leaf found by its tree path, so a reordered tree restores right.

    Checks the config (see `check_config`), that the checkpoint holds exactly `like`'s keys,
    and every key's shape and dtype against `like` and its content against the sha256 in
    meta.json; a mismatch is a one-line CheckpointError naming the first bad key. A schema 1
    checkpoint is read in flatten order, shapes and dtypes checked.

    Every float array of either schema must be finite: a checkpoint holding an inf or nan (one
    written before `save` refused them, or by other code) is a one-line CheckpointError naming
    the first such key, unless `allow_nonfinite` (for debugging a diverged run: it then loads).
    The arrays themselves are checked, not a record in meta.json, which could only repeat what
    this `save` already guarantees and says nothing of checkpoints written before it.
    """
    keys, ref, treedef = _named_leaves(like)
    # A writer may replace the checkpoint between our reading meta.json and opening the state
    # file it names (and remove that file): read meta.json again and retry.
    for attempt in range(3):
        meta = read_meta(path)
        check_config(meta, cfg, path, allowed, only)
        if meta["schema"] == 1:
            return jax.tree.unflatten(treedef, _read_schema1(Path(path), ref, keys, allow_nonfinite))
        f = Path(path) / meta["state"]
        try:
            z = np.load(f, allow_pickle=False)
        except FileNotFoundError:
            if attempt < 2 and read_meta(path).get("state") != meta["state"]:
                continue
            raise CheckpointError(f"{f}: missing (meta.json names it as the checkpoint's state)") from None
        except _READ_ERRORS as e:
            raise CheckpointError(f"{f}: unreadable checkpoint state ({_one_line(e)})") from None
        with z:
            return jax.tree.unflatten(treedef, _read_arrays(f, z, meta["arrays"], keys, ref, allow_nonfinite))


def _read_arrays(f: Path, z, records: dict, keys: list[str], ref: list, allow_nonfinite: bool = False) -> list[np.ndarray]:
    """The arrays of `keys` from the open npz `z`, each checked against its record and `ref`,
    and to be finite unless `allow_nonfinite`."""
    for k in keys:
        if k not in records:
            raise CheckpointError(f"{f.parent}: checkpoint has no array {k}, which this model has")
    known = set(keys)
    for k in records:
        if k not in known:
            raise CheckpointError(f"{f.parent}: checkpoint has an array {k}, which this model lacks")
    out = []
    for k, r in zip(keys, ref):
        rec, want = records[k], (list(np.shape(r)), str(np.dtype(r.dtype)))
        if (rec["shape"], rec["dtype"]) != want:
            raise CheckpointError(f"{f.parent}: array {k} is {rec['dtype']}{rec['shape']}, this model wants {want[1]}{want[0]}")
        try:
            a = z[k]
        except _READ_ERRORS as e:
            raise CheckpointError(f"{f}: array {k} unreadable ({_one_line(e)})") from None
        if a.dtype.kind == "V" and a.dtype.itemsize == np.dtype(r.dtype).itemsize:
            a = a.view(r.dtype)  # NumPy stores ml_dtypes' bfloat16 and kin as raw bytes
        if [list(a.shape), str(a.dtype)] != list(want) or _sha256(a) != rec["sha256"]:
            raise CheckpointError(f"{f}: array {k} does not match its sha256 in meta.json (corrupt or swapped)")
        if not allow_nonfinite and _non_finite(a):
            raise CheckpointError(_non_finite_error(f.parent, k, a) + _NON_FINITE_HINT)
        out.append(a)
    return out


def _read_schema1(path: Path, ref: list, keys: list[str], allow_nonfinite: bool = False) -> list[np.ndarray]:
    """A schema 1 checkpoint's `leaf_i` arrays, in `like`'s flatten order (schema 1 stored no
    names, so a reordered tree cannot be detected: the shapes are all that is checked), each
    finite unless `allow_nonfinite` (named by its `leaf_i` and the key of `like` it is read as)."""
    f = path / "state.npz"
    try:
        with np.load(f, allow_pickle=False) as z:
            leaves = [z[f"leaf_{i}"] for i in range(len(z.files))]
    except _READ_ERRORS as e:
        raise CheckpointError(f"{f}: unreadable checkpoint state ({_one_line(e)})") from None
    if len(leaves) != len(ref):
        raise CheckpointError(f"{path}: checkpoint has {len(leaves)} arrays, this model has {len(ref)}")
    for i, (a, r) in enumerate(zip(leaves, ref)):
        if a.shape != tuple(r.shape) or a.dtype != r.dtype:
            raise CheckpointError(f"{path}: array {i} is {a.dtype}{list(a.shape)}, this model wants {r.dtype}{list(r.shape)}")
        if not allow_nonfinite and _non_finite(a):
            raise CheckpointError(_non_finite_error(path, f"leaf_{i} (read as {keys[i]})", a) + _NON_FINITE_HINT)
    return leaves
