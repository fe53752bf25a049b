"""Atomic writes and what a crash leaves: a killed writer's temporaries are removed by the next
writer of the same path (only a dead process's), outputs get the user's umask, JSON is strict,
and a failed write is one line on the command line with the previous output intact."""

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from cpjax import cli, io
from cpjax.errors import EXIT_BAD_INPUT
from cpjax.sim.dataset import DatasetWriter, load_task

KILLED_WRITER = r"""
import os, signal, sys
import numpy as np
from cpjax.sim.dataset import DatasetWriter
w = DatasetWriter(sys.argv[1])
w.add_shard("push_buttons", {"x": np.zeros((2, 3), np.float32)})
os.kill(os.getpid(), signal.SIGKILL)  # mid-write: the shard is in the temporary folder
"""


def _hidden(parent):
    return sorted(f.name for f in parent.iterdir() if f.name.startswith("."))


def test_a_killed_writers_temporary_folder_is_removed_by_the_next_writer(tmp_path):
    out = tmp_path / "demos"
    r = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(out)], capture_output=True)
    assert r.returncode == -9
    left = _hidden(tmp_path)
    assert len(left) == 1 and left[0].startswith(".demos.tmp-") and not out.exists()  # what the kill left
    # A live process's temporary (this one's) must survive: it may still be writing.
    mine = io.temp_dir_beside(out)
    with DatasetWriter(out) as w:
        w.add_shard("push_buttons", {"x": np.ones((1, 3), np.float32)})
    assert _hidden(tmp_path) == [mine.name]
    np.testing.assert_array_equal(load_task(out, "push_buttons")["x"], np.ones((1, 3), np.float32))


def test_outputs_get_the_users_umask(tmp_path):
    """mkdtemp and mkstemp make 0700 folders and 0600 files; what lands in place must be what
    any other file of the user's is (0755 and 0644 under umask 022)."""
    old = os.umask(0o022)
    try:
        with DatasetWriter(tmp_path / "d") as w:
            w.add_shard("push_buttons", {"x": np.zeros((1,), np.float32)})
        io.write_text(tmp_path / "r.json", "{}")
        with io.atomic_dir(tmp_path / "sheet") as tmp:
            (tmp / "a.txt").write_text("a")
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
    assert mode(tmp_path / "d") == 0o755 and mode(tmp_path / "sheet") == 0o755
    assert mode(tmp_path / "r.json") == 0o644 and mode(tmp_path / "sheet" / "a.txt") == 0o644


def test_json_is_strict():
    text = io.dumps({"loss": float("nan"), "lr": [1e-3, float("inf")], "steps": 3})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict constant {c}")) == \
        {"loss": "nan", "lr": [1e-3, "inf"], "steps": 3}


def test_a_failed_write_is_one_line_and_exit_2(tmp_path, capsys):
    """A full disk (or a folder made read-only) mid-command: one line naming the file, exit 2,
    and the file that was complete before is still complete."""
    out = io.write_text(tmp_path / "results.json", '{"ok": 1}')

    def cmd(_args):
        with io.atomic_file(out) as tmp:
            tmp.write_text('{"half')
            raise OSError(28, "No space left on device", str(tmp))

    assert cli.run(cmd, None) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "No space left on device" in err and "results" in err
    assert out.read_text() == '{"ok": 1}' and _hidden(tmp_path) == []


def test_check_dir_refuses_a_file_and_an_unwritable_place(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(cli.BadInput, match="is a file"):
        cli.check_dir(tmp_path / "f")
    # /proc takes no new files, not even root's (file modes stop nobody running as root here,
    # as CI does), and the probe is a real write, so it is refused.
    with pytest.raises(cli.BadInput, match="cannot be written"):
        cli.check_dir("/proc/cpjax_run")
    assert cli.check_dir(tmp_path / "new" / "run") == tmp_path / "new" / "run"
