"""What every command line shares: running a command with one-line errors, and checking an
output path before any work starts."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Callable

from cpjax._cache import enable_compile_cache
from cpjax.errors import EXIT_BAD_INPUT, BadInput


def run(cmd: Callable[[object], int], args) -> int:
    """Run `cmd(args)` with the compilation cache on. BadInput becomes `error: ...` on stderr
    and exit code 2; so does a failed read or write (a full disk, a folder made read-only, a
    file removed under the run), named with its file: every writer here replaces its output
    atomically, so what was complete before (the last checkpoint, a dataset) still is."""
    enable_compile_cache()
    try:
        return cmd(args)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"error: {where}{e.strerror or e} (nothing complete was overwritten; free space or fix "
              "permissions and run again, with --resume for a training run)", file=sys.stderr)
        return EXIT_BAD_INPUT


def _probe(start: Path, what: str, path: Path) -> None:
    """BadInput unless a file can be created in `start` or its nearest existing parent (a real
    write, not os.access: root passes access checks on read-only file systems)."""
    probe = start
    while not probe.exists():
        probe = probe.parent
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError:
        raise BadInput(f"{what} {str(path)!r} cannot be written: {str(probe)!r} is not a writable directory") from None


def check_dir(path: str | os.PathLike, what: str = "output directory") -> Path:
    """BadInput unless `path` is a directory, or absent, under which files can be written.
    Returns the path."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BadInput(f"{what} {str(path)!r} is a file, not a directory")
    _probe(path.resolve(), what, path)
    return path


def check_out(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """BadInput unless `path` may be written: absent (or `overwrite`) and inside a writable
    directory. Returns the path."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise BadInput(f"output {str(path)!r} exists; pass --overwrite to replace it")
    _probe(path.resolve().parent, "output", path)
    return path
