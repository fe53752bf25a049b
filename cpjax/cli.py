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
    """Run `cmd(args)` with the compilation cache on; BadInput becomes `error: ...` on stderr
    and exit code 2."""
    enable_compile_cache()
    try:
        return cmd(args)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


def check_out(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """BadInput unless `path` may be written: absent (or `overwrite`) and inside a writable
    directory (a real probe file, not os.access: root passes access checks on read-only
    file systems). Returns the path."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise BadInput(f"output {str(path)!r} exists; pass --overwrite to replace it")
    probe = path.resolve().parent
    while not probe.exists():
        probe = probe.parent
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError:
        raise BadInput(f"output {str(path)!r} cannot be written: {str(probe)!r} is not a writable directory") from None
    return path
