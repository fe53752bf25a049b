"""Atomic file and directory writes: a reader sees the old content or the new, never half.

Every writer builds its output in a hidden temporary sibling (`.NAME.tmp-XXXX`, on the same
file system) and renames it into place. Impure (file I/O).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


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


def temp_dir_beside(path: str | os.PathLike) -> Path:
    """A new empty hidden directory `.NAME.tmp-XXXX` beside `path` (its parent is created)."""
    path = Path(os.path.abspath(os.fspath(path)))
    path.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))


def replace_dir(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move the finished directory `tmp` to `path`, replacing what is there.

    An existing `path` is first moved into a hidden `.NAME.old-XXXX` folder beside it and
    removed once `tmp` is in place; if the second rename fails it is moved back.
    """
    tmp, path = Path(tmp), Path(os.path.abspath(os.fspath(path)))
    fsync_dir(tmp)
    if os.path.lexists(path):
        old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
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
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=path.suffix, dir=path.parent)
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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
