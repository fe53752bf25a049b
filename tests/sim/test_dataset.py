"""Dataset files: bit-exact round trips, deterministic bytes, atomic writes, and loud failures."""

import hashlib
import json
import os
import re
import time
import zipfile

import numpy as np
import pytest

from cpjax.sim import dataset as ds
from cpjax.sim.dataset import DatasetError, DatasetWriter


def _shard(e: int, seed: int = 0, width: int = 0) -> dict:
    """One batch of E episodes with every allowed dtype, odd float bits and 0-size tails."""
    rng = np.random.default_rng(seed)
    action = rng.standard_normal((e, 2, 9)).astype(np.float32)
    if e:
        # NaN payload, -0.0 and inf must survive: the test compares bytes, not values.
        action.reshape(-1)[:3] = np.array([0x7FC00123, 0x80000000, 0x7F800000], np.uint32).view(np.float32)
    words = ["open the drawer", "pick up the red block ünïcödé", "", "stack ✓"]
    return {
        "rgb": rng.integers(0, 256, (e, 2, 4, 3, 5, 3), dtype=np.uint8),
        "depth": rng.random((e, 2, 4, 3, 5), dtype=np.float32),
        "action": action,
        "n_keyframes": rng.integers(0, 10, e, dtype=np.int32),
        "ids": rng.integers(-(2**62), 2**62, (e, 1), dtype=np.int64),
        "ee_pos": rng.standard_normal((e, 7, 3)),  # float64
        "success": rng.random(e) < 0.5,
        "instruction": np.array([words[(seed + i) % 4] + "x" * width for i in range(e)]),
        "empty_tail": np.zeros((e, 0, 3), np.float32),
    }


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _write(out, shards, **kw):
    with DatasetWriter(out, **kw) as w:
        for task, arrays in shards:
            w.add_shard(task, arrays)
    return out


def _siblings(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir())


def test_round_trip_bit_exact(tmp_path):
    shards = [("open_drawer", _shard(3, 0)), ("open_drawer", _shard(2, 1)), ("stack", _shard(4, 2))]
    out = _write(tmp_path / "d", shards, meta={"seed": 7, "note": "x"})

    m = ds.load_manifest(out)
    assert m["schema_version"] == ds.SCHEMA_VERSION and m["meta"] == {"seed": 7, "note": "x"}
    assert m["created"].endswith("Z")
    assert sorted(m["tasks"]) == ["open_drawer", "stack"]
    t = m["tasks"]["open_drawer"]
    assert t["episodes"] == 5 and [s["episodes"] for s in t["shards"]] == [3, 2]
    assert t["fields"]["rgb"] == {"dtype": "uint8", "shape_tail": [2, 4, 3, 5, 3]}
    assert t["fields"]["empty_tail"] == {"dtype": "float32", "shape_tail": [0, 3]}
    assert t["fields"]["success"]["dtype"] == "bool"
    for s in t["shards"]:  # the manifest's checksums and sizes describe the files on disk
        data = (out / s["file"]).read_bytes()
        assert s["bytes"] == len(data) and s["sha256"] == hashlib.sha256(data).hexdigest()

    for i, (task, arrays) in enumerate(shards[:2]):
        got = ds.load_shard(out, task, i)
        assert sorted(got) == sorted(arrays)
        for k in arrays:
            assert _same_bits(got[k], arrays[k]), k
    got = [(task, i, sorted(a)) for task, i, a in ds.iter_shards(out)]
    assert [(task, i) for task, i, _ in got] == [("open_drawer", 0), ("open_drawer", 1), ("stack", 0)]
    assert [i for _, i, _ in ds.iter_shards(out, "stack")] == [0]

    whole = ds.load_task(out, "open_drawer")
    for k in shards[0][1]:
        assert _same_bits(whole[k], np.concatenate([shards[0][1][k], shards[1][1][k]])), k
    assert whole["instruction"][3] == "pick up the red block ünïcödé"  # seed 1, episode 0

    # Some fields only: the same bits as the whole load's; a field no shard has is named.
    part = ds.load_task(out, "open_drawer", fields=("success", "instruction"))
    assert sorted(part) == ["instruction", "success"]
    assert all(_same_bits(part[k], whole[k]) for k in part)
    with pytest.raises(DatasetError, match="no field 'sucess'"):
        ds.load_task(out, "open_drawer", fields=("sucess",))

    # The shard is an ordinary npz: plain NumPy reads it without pickle.
    with np.load(out / "stack" / "shard_00000.npz", allow_pickle=False) as z:
        assert _same_bits(z["ids"], shards[2][1]["ids"])


def test_zero_episode_shard_and_non_native_input(tmp_path):
    big_endian = np.arange(6, dtype=">f4").reshape(3, 2)
    fortran = np.asfortranarray(np.arange(12, dtype=np.int32).reshape(3, 4))
    out = _write(tmp_path / "d", [("a", {"x": big_endian, "y": fortran}), ("b", {"z": np.zeros((0, 2), bool)})])
    got = ds.load_shard(out, "a", 0)
    # Stored canonically (little-endian, C order) with the same values.
    assert got["x"].dtype == np.dtype("<f4") and np.array_equal(got["x"], big_endian)
    assert got["y"].flags.c_contiguous and np.array_equal(got["y"], fortran)
    z = ds.load_task(out, "b")["z"]
    assert z.shape == (0, 2) and z.dtype == bool


def test_unicode_width_may_differ_between_shards(tmp_path):
    a, b = _shard(2, 0, width=0), _shard(2, 1, width=40)
    out = _write(tmp_path / "d", [("t", a), ("t", b)])
    assert ds.load_manifest(out)["tasks"]["t"]["fields"]["instruction"]["dtype"] == b["instruction"].dtype.str
    assert _same_bits(ds.load_shard(out, "t", 0)["instruction"], a["instruction"])  # the shard stays as written
    whole = ds.load_task(out, "t")["instruction"]
    assert whole.dtype == b["instruction"].dtype
    assert whole.tolist() == a["instruction"].tolist() + b["instruction"].tolist()


def test_identical_input_gives_identical_bytes(tmp_path, monkeypatch):
    arrays = _shard(3, 0)
    one = _write(tmp_path / "one", [("t", arrays)])
    # A different clock and a different key order must not change a byte of the shard.
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 400 * 86400.0)
    two = _write(tmp_path / "two", [("t", dict(reversed(list(arrays.items()))))])
    b1, b2 = (p / "t" / "shard_00000.npz" for p in (one, two))
    assert b1.read_bytes() == b2.read_bytes()
    with zipfile.ZipFile(b1) as zf:
        assert [i.date_time for i in zf.infolist()] == [(1980, 1, 1, 0, 0, 0)] * len(arrays)
        assert [i.filename for i in zf.infolist()] == sorted(f"{k}.npy" for k in arrays)


def test_source_date_epoch_makes_the_whole_directory_reproducible(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    dirs = [_write(tmp_path / n, [("t", _shard(2, 0)), ("u", _shard(1, 3))], meta={"seed": 1}) for n in "ab"]

    def tree(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    assert tree(dirs[0]) == tree(dirs[1])
    assert ds.load_manifest(dirs[0])["created"] == "2023-11-14T22:13:20Z"  # 1.7e9 s after the epoch


def test_existing_dir_refused_without_overwrite(tmp_path):
    out = _write(tmp_path / "d", [("t", _shard(2, 0))])
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(DatasetError, match=re.escape(str(out))):
        DatasetWriter(out)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert _siblings(tmp_path) == ["d"]  # no temporary directory was created
    (tmp_path / "f").write_text("x")
    with pytest.raises(DatasetError, match="already exists"):
        DatasetWriter(tmp_path / "f")


def test_overwrite_replaces(tmp_path):
    out = _write(tmp_path / "d", [("old_task", _shard(2, 0))])
    _write(out, [("new_task", _shard(1, 1))], overwrite=True)
    assert sorted(ds.load_manifest(out)["tasks"]) == ["new_task"]
    assert not (out / "old_task").exists()
    assert _siblings(tmp_path) == ["d"]  # neither the old copy nor the temp dir is left behind


def test_overwrite_refuses_a_directory_that_is_not_a_dataset(tmp_path):
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "thesis.tex").write_text("...")
    with pytest.raises(DatasetError, match="not a dataset"):
        DatasetWriter(precious, overwrite=True)
    assert (precious / "thesis.tex").read_text() == "..."
    (tmp_path / "empty").mkdir()
    _write(tmp_path / "empty", [("t", _shard(1))], overwrite=True)  # an empty directory is fine


def test_exception_mid_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with DatasetWriter(tmp_path / "d") as w:
            w.add_shard("t", _shard(2, 0))
            raise RuntimeError("generator crashed")
    assert _siblings(tmp_path) == []

    out = _write(tmp_path / "d", [("t", _shard(2, 0))])
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(KeyboardInterrupt):
        with DatasetWriter(out, overwrite=True) as w:
            w.add_shard("other", _shard(1, 1))
            raise KeyboardInterrupt
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert _siblings(tmp_path) == ["d"]


def test_target_appearing_during_write_is_not_clobbered(tmp_path):
    w = DatasetWriter(tmp_path / "d")
    w.add_shard("t", _shard(1))
    (tmp_path / "d").mkdir()  # rename(2) would silently replace this empty directory
    with pytest.raises(DatasetError, match="already exists"):
        w.close()
    assert _siblings(tmp_path) == ["d"] and not any((tmp_path / "d").iterdir())
    with pytest.raises(DatasetError, match="aborted"):
        w.add_shard("t", _shard(1))


def test_unwritable_parent_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="file"):
        DatasetWriter(tmp_path / "file" / "d")
    if os.geteuid() != 0:  # root ignores directory permissions
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(DatasetError, match=re.escape(str(ro))):
            DatasetWriter(ro / "d")


def test_invalid_shards_refused(tmp_path):
    with DatasetWriter(tmp_path / "d") as w:
        with pytest.raises(DatasetError, match="'b' has leading axis 2"):
            w.add_shard("t", {"a": np.zeros(3), "b": np.zeros((2, 4))})
        with pytest.raises(DatasetError, match="'a' is 0-d"):
            w.add_shard("t", {"a": np.float32(1.0)})
        for bad in (np.zeros(2, np.float16), np.array([b"x", b"y"]), np.array([None, 1], object)):
            with pytest.raises(DatasetError, match="'a' has dtype"):
                w.add_shard("t", {"a": bad})
        with pytest.raises(DatasetError, match="field name"):
            w.add_shard("t", {"../evil": np.zeros(1)})
        with pytest.raises(DatasetError, match="task name"):
            w.add_shard("../t", {"a": np.zeros(1)})
        with pytest.raises(DatasetError, match="task name"):
            w.add_shard("manifest.json", {"a": np.zeros(1)})
        with pytest.raises(DatasetError, match="at least one field"):
            w.add_shard("t", {})
        w.add_shard("t", {"a": np.zeros((2, 3), np.float32)})
        # A task's shards must concatenate: same keys, dtypes and trailing shape.
        with pytest.raises(DatasetError, match=r"missing \['a'\], extra \['b'\]"):
            w.add_shard("t", {"b": np.zeros((2, 3), np.float32)})
        with pytest.raises(DatasetError, match="'a' has dtype float64"):
            w.add_shard("t", {"a": np.zeros((2, 3))})
        with pytest.raises(DatasetError, match=r"'a' has shape tail \(4,\)"):
            w.add_shard("t", {"a": np.zeros((2, 4), np.float32)})
    # Refused shards wrote nothing: the one good shard is index 0 and the only file.
    assert [s["file"] for s in ds.load_manifest(tmp_path / "d")["tasks"]["t"]["shards"]] == ["t/shard_00000.npz"]
    assert sorted(p.name for p in (tmp_path / "d" / "t").iterdir()) == ["shard_00000.npz"]
    with pytest.raises(DatasetError, match="meta"):
        DatasetWriter(tmp_path / "e", meta={"x": np.float32(1)})


@pytest.fixture
def small(tmp_path):
    return _write(tmp_path / "d", [("t", _shard(2, 0)), ("t", _shard(2, 1))])


def test_corrupted_shard_named(small):
    file = small / "t" / "shard_00001.npz"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0x01
    file.write_bytes(bytes(data))
    ds.load_shard(small, "t", 0)  # the other shard is still fine
    for load in (lambda: ds.load_shard(small, "t", 1), lambda: ds.load_task(small, "t")):
        with pytest.raises(DatasetError, match=re.escape(f"{file}: sha256 mismatch")):
            load()
    file.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatasetError, match=re.escape(f"{file}: size")):
        ds.load_shard(small, "t", 1)
    with pytest.raises(DatasetError, match=re.escape(str(file))):  # without the checksum, the zip reader fails
        ds.load_shard(small, "t", 1, verify=False)


def test_missing_pieces_named(small, tmp_path):
    (small / "t" / "shard_00001.npz").unlink()
    with pytest.raises(DatasetError, match="shard_00001.npz: shard missing"):
        ds.load_shard(small, "t", 1)
    with pytest.raises(DatasetError, match="shard_00001.npz: shard missing"):
        list(ds.iter_shards(small))
    with pytest.raises(DatasetError, match="no task 'nope' \\(tasks: t\\)"):
        ds.load_task(small, "nope")
    with pytest.raises(DatasetError, match="no shard index 2"):
        ds.load_shard(small, "t", 2)
    with pytest.raises(DatasetError, match="dataset directory not found"):
        ds.load_manifest(tmp_path / "absent")
    (small / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="manifest.json: manifest not found"):
        ds.load_task(small, "t")


def _edit_manifest(root, edit):
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_bad_manifest_named(small):
    good = (small / "manifest.json").read_text()
    cases = [
        (lambda m: m.update(schema_version=2), "schema_version is 2; this reader supports 1"),
        (lambda m: m.pop("schema_version"), "schema_version is missing"),
        (lambda m: m["tasks"]["t"].update(episodes=5), r"tasks.t.episodes is 5 but its shards hold 4"),
        (lambda m: m["tasks"]["t"]["shards"][1].pop("sha256"), r"tasks.t.shards\[1\].sha256 is missing"),
        (lambda m: m["tasks"]["t"]["shards"][0].update(file="../x.npz"), r"tasks.t.shards\[0\].file"),
        (lambda m: m["tasks"]["t"]["fields"]["rgb"].update(dtype="object"), "tasks.t.fields.rgb.dtype"),
    ]
    for edit, message in cases:
        (small / "manifest.json").write_text(good)
        _edit_manifest(small, edit)
        with pytest.raises(DatasetError, match=f"manifest.json: {message}"):
            ds.load_manifest(small)
    (small / "manifest.json").write_text(good[:-20])
    with pytest.raises(DatasetError, match="manifest.json: invalid JSON"):
        ds.load_manifest(small)


def test_shard_disagreeing_with_manifest_named(small):
    # A manifest that describes other fields than the file holds is caught even when the
    # checksum is right (e.g. a hand-edited manifest).
    _edit_manifest(small, lambda m: m["tasks"]["t"]["fields"]["depth"].update(shape_tail=[2, 4, 3, 6]))
    with pytest.raises(DatasetError, match="shard_00000.npz: field 'depth' has shape"):
        ds.load_shard(small, "t", 0)
