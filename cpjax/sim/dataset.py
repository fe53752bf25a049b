"""Demonstration datasets on disk: sharded `.npz` files under a JSON manifest, written atomically.

Layout of a dataset directory:

    manifest.json               schema_version, created, meta, and per task its shards and fields
    <task>/shard_00000.npz      one batch of episodes produced together
    <task>/shard_00001.npz      ...

A shard is a dict of NumPy arrays that share the leading axis E (episodes), e.g.
`rgb` uint8 (E, K, 4, H, W, 3), `action` float32 (E, K, 9), `instruction` <U.. (E,). Allowed
dtypes: bool, uint8, int32, int64, float32, float64 and fixed-width unicode; nothing is pickled.
Within a task every shard has the same keys, dtypes and trailing shape (`shape_tail`); only a
unicode field's width may differ between shards (the manifest records the widest).

Shards are plain uncompressed zip archives of `.npy` members (`np.load(..., allow_pickle=False)`
reads them), but written here rather than by `np.savez` so the bytes depend on the arrays alone:
members in sorted key order, fixed zip timestamps and attributes, little-endian C-order data.
Identical input therefore gives identical shard bytes, which "same seed, same bytes" tests need.
The manifest is deterministic too apart from `created`; set SOURCE_DATE_EPOCH (the reproducible
builds convention) to pin that as well.

Atomicity: `DatasetWriter` builds the whole dataset in a hidden sibling `.{name}.tmp-XXXX` and
renames it into place on `close()`, so `out_dir` is either absent, the old dataset, or complete.

Everything here is host-side file I/O (impure); nothing is meant to be traced or jitted.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from cpjax import io
from cpjax.errors import BadInput

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"

# Numeric dtypes a shard may hold, as (kind, itemsize) so either byte order is accepted; plus
# unicode (kind "U"). Everything is stored little-endian.
_NUMERIC_KINDS = frozenset({("b", 1), ("u", 1), ("i", 4), ("i", 8), ("f", 4), ("f", 8)})
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
# No dots: a task can never collide with manifest.json or the hidden temp/old siblings.
_TASK_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
# Fixed zip metadata so shard bytes do not depend on the clock or the platform.
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)
_ZIP_UNIX = 3
_ZIP_FILE_MODE = 0o100644 << 16


class DatasetError(BadInput):
    """A dataset on disk (or being written) is missing, malformed or inconsistent.

    The message is one line that names the file or field at fault.
    """


# ----------------------------------------------------------------------------------------------
# dtype and shard helpers


def _dtype_name(dt: np.dtype) -> str:
    """Manifest spelling of a dtype: 'float32', 'bool', ... or '<U12' for unicode."""
    return dt.str if dt.kind == "U" else dt.name


def _allowed(dt: np.dtype) -> bool:
    return dt.kind == "U" or (dt.kind, dt.itemsize) in _NUMERIC_KINDS


def _canonical(name: str, value: Any, where: str) -> np.ndarray:
    """`value` as a C-contiguous little-endian array of an allowed dtype, or DatasetError."""
    try:
        arr = np.asarray(value)
    except Exception as e:  # e.g. ragged lists
        raise DatasetError(f"{where}: field '{name}' is not convertible to an array ({e})") from None
    dt = arr.dtype
    if not _allowed(dt):
        raise DatasetError(
            f"{where}: field '{name}' has dtype {dt}; allowed: bool, uint8, int32, int64, float32, float64, unicode"
        )
    if arr.ndim == 0:
        raise DatasetError(f"{where}: field '{name}' is 0-d; every field needs a leading episode axis")
    return np.ascontiguousarray(arr, dtype=dt.newbyteorder("<") if dt.itemsize > 1 or dt.kind == "U" else dt)


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write `arrays` (already canonical) as a deterministic, uncompressed npz at `path`."""
    with open(path, "xb") as f:
        with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key in sorted(arrays):
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE_TIME)
                info.compress_type = zipfile.ZIP_STORED
                info.create_system = _ZIP_UNIX
                info.external_attr = _ZIP_FILE_MODE
                # force_zip64 as np.savez does (gh-10776): sizes > 2 GiB stay readable.
                with zf.open(info, mode="w", force_zip64=True) as member:
                    np.lib.format.write_array(member, arrays[key], allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _created_stamp() -> str:
    """UTC ISO-8601 time of writing, or SOURCE_DATE_EPOCH's when set (reproducible output)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch:
        try:
            when = _dt.datetime.fromtimestamp(int(epoch), tz=_dt.timezone.utc)
        except (ValueError, OverflowError, OSError):
            raise DatasetError(f"SOURCE_DATE_EPOCH={epoch!r} is not a Unix time in seconds") from None
    else:
        when = _dt.datetime.now(tz=_dt.timezone.utc)
    return when.isoformat(timespec="seconds").replace("+00:00", "Z")


# ----------------------------------------------------------------------------------------------
# writer


class DatasetWriter:
    """Write a dataset directory shard by shard; it appears at `out_dir` only on `close()`.

    Usage:

        with DatasetWriter("data/train", meta={"seed": 0}) as w:
            w.add_shard("open_drawer", {"rgb": rgb, "action": action, ...})

    Impure (file I/O). Construction refuses an existing `out_dir` unless `overwrite`, and
    an unwritable parent, before anything is written. Missing parent directories are created.
    Leaving the `with` block by an exception (or calling `abort()`) deletes the temporary
    directory and leaves `out_dir` as it was. With `overwrite`, an existing `out_dir` must be
    a dataset (hold manifest.json) or empty, so a mistyped path cannot delete unrelated files.
    """

    def __init__(self, out_dir: str | os.PathLike, *, overwrite: bool = False, meta: Mapping[str, Any] | None = None):
        self.path = Path(os.path.abspath(os.fspath(out_dir)))
        self.overwrite = bool(overwrite)
        if not self.path.name:
            raise DatasetError(f"{self.path}: not a usable dataset directory name")
        try:
            # A JSON round trip both checks serialisability now and copies the caller's dict.
            self.meta = json.loads(json.dumps(dict(meta or {}), sort_keys=True, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"meta: not JSON-serialisable ({e})") from None
        self._check_target()
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            if not parent.is_dir():
                raise NotADirectoryError(parent)
            self._tmp = io.temp_dir_beside(self.path)
        except OSError as e:
            raise DatasetError(f"{parent}: cannot create the dataset's temporary directory here ({e.strerror or e})") from None
        self._tasks: dict[str, dict[str, Any]] = {}
        self._state = "open"

    # -- public ------------------------------------------------------------------------------

    def add_shard(self, task: str, arrays: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and write one shard of `task`; returns its manifest entry (file, episodes, sha256, bytes).

        `arrays`: {field: array (E, ...)}, all with the same leading axis E. Nothing is written
        when validation fails, so the writer stays usable after a DatasetError.
        """
        self._require_open()
        where = f"add_shard(task={task!r})"
        if not isinstance(task, str) or not _TASK_RE.fullmatch(task):
            raise DatasetError(f"{where}: task name must match {_TASK_RE.pattern}")
        if not arrays:
            raise DatasetError(f"{where}: a shard needs at least one field")
        canon: dict[str, np.ndarray] = {}
        for key, value in arrays.items():
            if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
                raise DatasetError(f"{where}: field name {key!r} must match {_KEY_RE.pattern}")
            canon[key] = _canonical(key, value, where)
        first = min(canon)
        episodes = canon[first].shape[0]
        for key in sorted(canon):
            if canon[key].shape[0] != episodes:
                raise DatasetError(
                    f"{where}: field '{key}' has leading axis {canon[key].shape[0]}, "
                    f"field '{first}' has {episodes}; all fields must share the episode axis"
                )
        fields = {k: {"dtype": _dtype_name(a.dtype), "shape_tail": list(a.shape[1:])} for k, a in sorted(canon.items())}
        entry = self._tasks.get(task)
        if entry is not None:
            fields = _merge_fields(entry["fields"], fields, where)

        index = len(entry["shards"]) if entry else 0
        rel = f"{task}/shard_{index:05d}.npz"
        file = self._tmp / rel
        try:
            file.parent.mkdir(exist_ok=True)
            _write_npz(file, canon)
            record = {"file": rel, "episodes": int(episodes), "sha256": _sha256(file), "bytes": file.stat().st_size}
        except OSError as e:
            file.unlink(missing_ok=True)
            raise DatasetError(f"{file}: cannot write shard ({e.strerror or e})") from None
        if entry is None:
            entry = self._tasks[task] = {"episodes": 0, "shards": [], "fields": fields}
        entry["fields"] = fields
        entry["episodes"] += record["episodes"]
        entry["shards"].append(record)
        return dict(record)

    def close(self) -> Path:
        """Write manifest.json and move the dataset into place atomically; returns `out_dir`.

        Idempotent once it has succeeded. On failure the temporary directory is removed and
        `out_dir` keeps its previous state.
        """
        if self._state == "closed":
            return self.path
        self._require_open()
        try:
            self._write_manifest()
            self._move_into_place()
        except BaseException:
            self.abort()
            raise
        self._state = "closed"
        return self.path

    def abort(self) -> None:
        """Discard everything written so far; `out_dir` is left untouched."""
        if self._state == "open":
            io.remove(self._tmp)
            self._state = "aborted"

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- internals ---------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._state != "open":
            raise DatasetError(f"{self.path}: writer is {self._state}; no further writes")

    def _check_target(self) -> None:
        p = self.path
        if not os.path.lexists(p):
            return
        if not self.overwrite:
            what = "a dataset" if (p / MANIFEST_NAME).is_file() else f"not a complete dataset (no {MANIFEST_NAME})"
            raise DatasetError(f"{p}: already exists and is {what}: remove it or write elsewhere "
                               "(the generate command's --overwrite, DatasetWriter's overwrite=True, replaces it)")
        if p.is_dir() and not p.is_symlink() and not (p / MANIFEST_NAME).is_file() and any(p.iterdir()):
            raise DatasetError(f"{p}: refusing to overwrite a non-empty directory that is not a dataset (no {MANIFEST_NAME})")
        if not p.is_dir() or p.is_symlink():
            raise DatasetError(f"{p}: refusing to overwrite something that is not a dataset directory")

    def _write_manifest(self) -> None:
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "created": _created_stamp(),
            "meta": self.meta,
            "tasks": self._tasks,
        }
        text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
        with open(self._tmp / MANIFEST_NAME, "x", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        for task in self._tasks:
            io.fsync_dir(self._tmp / task)
        io.fsync_dir(self._tmp)

    def _move_into_place(self) -> None:
        if os.path.lexists(self.path):
            # Checked again: the target may have appeared since construction, and rename(2)
            # would silently replace an empty directory.
            self._check_target()
        io.replace_dir(self._tmp, self.path)


def _merge_fields(have: dict, new: dict, where: str) -> dict:
    """Fields of a task after one more shard: same keys, dtypes, shape tails; widest unicode."""
    if set(have) != set(new):
        missing, extra = sorted(set(have) - set(new)), sorted(set(new) - set(have))
        raise DatasetError(f"{where}: fields differ from the task's earlier shards (missing {missing}, extra {extra})")
    merged = {}
    for key in sorted(have):
        a, b = np.dtype(have[key]["dtype"]), np.dtype(new[key]["dtype"])
        if a.kind == "U" and b.kind == "U":
            dt = _dtype_name(a if a.itemsize >= b.itemsize else b)
        elif a == b:
            dt = have[key]["dtype"]
        else:
            raise DatasetError(f"{where}: field '{key}' has dtype {new[key]['dtype']}, earlier shards {have[key]['dtype']}")
        if have[key]["shape_tail"] != new[key]["shape_tail"]:
            raise DatasetError(
                f"{where}: field '{key}' has shape tail {tuple(new[key]['shape_tail'])}, "
                f"earlier shards {tuple(have[key]['shape_tail'])}"
            )
        merged[key] = {"dtype": dt, "shape_tail": list(have[key]["shape_tail"])}
    return merged


# ----------------------------------------------------------------------------------------------
# reader


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed, validated manifest of the dataset directory `path`.

    Returns {'schema_version', 'created', 'meta', 'tasks': {task: {'episodes', 'shards', 'fields'}}}.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    mpath = root / MANIFEST_NAME
    try:
        text = mpath.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{mpath}: manifest not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{mpath}: cannot read manifest ({e})") from None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{mpath}: invalid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    _validate_manifest(m, mpath)
    return m


def _validate_manifest(m: Any, mpath: Path) -> None:
    def bad(field: str, why: str) -> DatasetError:
        return DatasetError(f"{mpath}: {field} {why}")

    if not isinstance(m, dict):
        raise bad("top level", "is not a JSON object")
    if "schema_version" not in m:
        raise bad("schema_version", "is missing")
    if m["schema_version"] != SCHEMA_VERSION:
        raise bad("schema_version", f"is {m['schema_version']!r}; this reader supports {SCHEMA_VERSION}")
    if not isinstance(m.get("meta", {}), dict):
        raise bad("meta", "is not an object")
    tasks = m.get("tasks")
    if not isinstance(tasks, dict):
        raise bad("tasks", "is missing or not an object")
    for task, t in tasks.items():
        tf = f"tasks.{task}"
        if not _TASK_RE.fullmatch(task):
            raise bad(tf, "is not a valid task name")
        if not isinstance(t, dict):
            raise bad(tf, "is not an object")
        fields, shards = t.get("fields"), t.get("shards")
        if not isinstance(fields, dict) or not fields:
            raise bad(f"{tf}.fields", "is missing or empty")
        for key, f in fields.items():
            ff = f"{tf}.fields.{key}"
            if not _KEY_RE.fullmatch(key) or not isinstance(f, dict):
                raise bad(ff, "is not a valid field entry")
            try:
                if not isinstance(f.get("dtype"), str):
                    raise TypeError
                dt = np.dtype(f["dtype"])
            except TypeError:
                raise bad(f"{ff}.dtype", f"{f.get('dtype')!r} is not a dtype") from None
            if not _allowed(dt):
                raise bad(f"{ff}.dtype", f"{f.get('dtype')!r} is not an allowed dtype")
            tail = f.get("shape_tail")
            if not isinstance(tail, list) or not all(isinstance(n, int) and n >= 0 for n in tail):
                raise bad(f"{ff}.shape_tail", "is not a list of non-negative ints")
        if not isinstance(shards, list) or not shards:
            raise bad(f"{tf}.shards", "is missing or empty")
        total = 0
        for i, s in enumerate(shards):
            sf = f"{tf}.shards[{i}]"
            if not isinstance(s, dict):
                raise bad(sf, "is not an object")
            for name, typ in (("file", str), ("episodes", int), ("sha256", str), ("bytes", int)):
                if not isinstance(s.get(name), typ) or isinstance(s.get(name), bool):
                    raise bad(f"{sf}.{name}", f"is missing or not a {typ.__name__}")
            parts = Path(s["file"]).parts
            if Path(s["file"]).is_absolute() or ".." in parts or not parts:
                raise bad(f"{sf}.file", f"{s['file']!r} is not a path inside the dataset")
            total += s["episodes"]
        if t.get("episodes") != total:
            raise bad(f"{tf}.episodes", f"is {t.get('episodes')!r} but its shards hold {total}")


def _task_entry(m: dict, task: str, root: Path) -> dict:
    if task not in m["tasks"]:
        known = ", ".join(sorted(m["tasks"])) or "none"
        raise DatasetError(f"{root / MANIFEST_NAME}: no task {task!r} (tasks: {known})")
    return m["tasks"][task]


def _read_shard(root: Path, m: dict, task: str, index: int, verify: bool,
                names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    entry = _task_entry(m, task, root)
    n = len(entry["shards"])
    if not isinstance(index, (int, np.integer)) or not 0 <= index < n:
        raise DatasetError(f"{root / MANIFEST_NAME}: tasks.{task} has {n} shards; no shard index {index!r}")
    rec = entry["shards"][index]
    file = root / rec["file"]
    if not file.is_file():
        raise DatasetError(f"{file}: shard missing")
    if verify:
        size = file.stat().st_size
        if size != rec["bytes"]:
            raise DatasetError(f"{file}: size {size} bytes, manifest says {rec['bytes']}")
        digest = _sha256(file)
        if digest != rec["sha256"]:
            raise DatasetError(f"{file}: sha256 mismatch (file {digest[:12]}..., manifest {rec['sha256'][:12]}...)")
    try:
        # Opened here, not by np.load, so the handle is closed even when the zip is unreadable.
        with open(file, "rb") as fh:
            z = np.load(fh, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an npz archive")
            with z:
                present = set(z.files)
                arrays = {k: z[k] for k in sorted(present if names is None else set(names) & present)}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise DatasetError(f"{file}: unreadable shard ({type(e).__name__}: {e})") from None
    fields = entry["fields"]
    if present != set(fields):
        missing, extra = sorted(set(fields) - present), sorted(present - set(fields))
        raise DatasetError(f"{file}: fields differ from the manifest (missing {missing}, extra {extra})")
    for key, arr in arrays.items():
        want = np.dtype(fields[key]["dtype"])
        ok = arr.dtype.kind == want.kind and (
            arr.dtype.itemsize <= want.itemsize if want.kind == "U" else arr.dtype.itemsize == want.itemsize
        )
        if not ok:
            raise DatasetError(f"{file}: field '{key}' has dtype {arr.dtype}, manifest says {fields[key]['dtype']}")
        shape = (rec["episodes"], *fields[key]["shape_tail"])
        if arr.shape != shape:
            raise DatasetError(f"{file}: field '{key}' has shape {arr.shape}, manifest says {shape}")
    return arrays


def load_shard(path: str | os.PathLike, task: str, index: int, *, verify: bool = True) -> dict[str, np.ndarray]:
    """Shard `index` of `task` as {field: array (E, ...)}, exactly as written.

    `verify` checks the file's size and sha256 against the manifest before reading it.
    """
    root = Path(path)
    return _read_shard(root, load_manifest(root), task, index, verify)


def iter_shards(
    path: str | os.PathLike, task: str | None = None, *, verify: bool = True
) -> Iterator[tuple[str, int, dict[str, np.ndarray]]]:
    """Yield (task, index, arrays) for every shard of `task`, or of every task in sorted order.

    Reads one shard at a time, so memory stays at one shard.
    """
    root = Path(path)
    m = load_manifest(root)
    tasks = [task] if task is not None else sorted(m["tasks"])
    for t in tasks:
        for i in range(len(_task_entry(m, t, root)["shards"])):
            yield t, i, _read_shard(root, m, t, i, verify)


def load_task(path: str | os.PathLike, task: str, *, verify: bool = True,
              fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """All episodes of `task`: {field: array (N, ...)}, shards concatenated in order.

    N is the task's total episode count. Unicode fields take the widest width of any shard.
    `fields` reads only those (each shard's other members stay unread, unless `verify` reads
    the whole file for its checksum); a field the manifest does not list is a DatasetError.
    """
    root = Path(path)
    m = load_manifest(root)
    entry = _task_entry(m, task, root)
    total = entry["episodes"]
    names = tuple(sorted(entry["fields"])) if fields is None else tuple(fields)
    unknown = [k for k in names if k not in entry["fields"]]
    if unknown:
        raise DatasetError(f"{root / MANIFEST_NAME}: tasks.{task} has no field {unknown[0]!r}")
    # Preallocated rather than np.concatenate: peak memory is the result plus one shard.
    out = {k: np.empty((total, *entry["fields"][k]["shape_tail"]), dtype=np.dtype(entry["fields"][k]["dtype"]))
           for k in names}
    start = 0
    for i, rec in enumerate(entry["shards"]):
        arrays = _read_shard(root, m, task, i, verify, names)
        stop = start + rec["episodes"]
        for k, a in arrays.items():
            out[k][start:stop] = a
        start = stop
    return out
