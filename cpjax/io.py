"""Atomic file and directory writes: a reader sees the old content or the new, never half.

Every writer builds its output in a hidden temporary sibling (`.NAME.tmp-PID-XXXX`, on the same
file system) and renames it into place. The writer's process id in the name lets the next
writer of the same path remove what a killed one left (`remove_stale`). What is written gets
the user's umask, like any other file. Impure (file I/O).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

_STALE = re.compile(r"\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)-")


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory's entries to disk (best effort: some file systems refuse)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove(path: str | os.PathLike) -> None:
    """Remove a file, symlink or directory tree; a missing one is fine."""
    path = Path(path)
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    elif path.exists():
        shutil.rmtree(path, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def remove_stale(path: str | os.PathLike) -> list[Path]:
    """Remove the hidden temporaries (`.NAME.tmp-PID-*`, `.NAME.old-PID-*`) that writers of
    `path` left when they were killed: those whose process is gone. Returns what it removed."""
    path = Path(os.path.abspath(os.fspath(path)))
    gone = []
    if path.parent.is_dir():
        for f in path.parent.iterdir():
            m = _STALE.match(f.name)
            if m and m["name"] in (path.name, path.stem) and not _alive(int(m["pid"])):
                remove(f)
                gone.append(f)
    return gone


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def temp_dir_beside(path: str | os.PathLike) -> Path:
    """A new empty hidden directory `.NAME.tmp-PID-XXXX` beside `path` (its parent is created;
    what killed writers left there is removed first), with the user's umask."""
    path = Path(os.path.abspath(os.fspath(path)))
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
    return tmp


def replace_dir(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move the finished directory `tmp` to `path`, replacing what is there.

    An existing `path` is first moved into a hidden `.NAME.old-XXXX` folder beside it and
    removed once `tmp` is in place; if the second rename fails it is moved back.
    """
    tmp, path = Path(tmp), Path(os.path.abspath(os.fspath(path)))
    fsync_dir(tmp)
    if os.path.lexists(path):
        old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-{os.getpid()}-", dir=path.parent))
        aside = old / path.name
        os.rename(path, aside)
        try:
            os.rename(tmp, path)
        except BaseException:
            os.rename(aside, path)
            remove(old)
            raise
        fsync_dir(path.parent)
        remove(old)
    else:
        os.rename(tmp, path)
        fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """`with atomic_dir(out) as tmp:` write into `tmp`; on a clean exit it replaces `out`
    (`replace_dir`), on an exception it is removed and `out` is left as it was."""
    tmp = temp_dir_beside(path)
    try:
        yield tmp
        replace_dir(tmp, path)
    finally:
        remove(tmp)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """`with atomic_file(out) as tmp:` write the file `tmp` (same suffix as `out`, so writers
    that pick a format by suffix still do); on a clean exit it is flushed and renamed over
    `out`, on an exception it is removed."""
    path = Path(os.path.abspath(os.fspath(path)))
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.tmp-{os.getpid()}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically (`atomic_file`); returns its path."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def _finite(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)  # "nan", "inf", "-inf": strict JSON has no such numbers
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def dumps(obj, **kw) -> str:
    """Strict JSON (`json.dumps` with allow_nan=False) of `obj`, non-finite floats written as
    the strings "nan", "inf", "-inf" so that every JSON parser reads the file."""
    return json.dumps(_finite(obj), allow_nan=False, **kw)
