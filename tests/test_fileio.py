"""Atomic writes: complete or untouched, never half-written, no temporary left behind."""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from bevbert_jax import fileio
from bevbert_jax.errors import DataError


def test_writes_replace_whole_files(tmp_path):
    p = tmp_path / "sub" / "a.json"
    fileio.write_json(p, {"a": 1}, indent=1)
    assert json.loads(p.read_text()) == {"a": 1} and p.read_text().endswith("}\n")
    fileio.write_text(p, "short")
    assert p.read_text() == "short"
    fileio.write_jsonl(tmp_path / "r.jsonl", [{"x": 1}, {"x": 2}])
    assert (tmp_path / "r.jsonl").read_text() == '{"x": 1}\n{"x": 2}\n'
    fileio.write_npy(tmp_path / "a.npy", np.arange(5, dtype=np.int16))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.arange(5))
    assert sorted(f.name for f in tmp_path.rglob("*.tmp*")) == []


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "keep.txt"
    p.write_text("old contents")

    def boom(f):
        f.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write(p, boom)
    assert p.read_text() == "old contents"
    assert list(tmp_path.iterdir()) == [p]


# ---- a full disk: recognised in the errors of every writer the project uses ----------------
@pytest.mark.parametrize(
    "error",
    [
        OSError(errno.ENOSPC, "No space left on device"),
        OSError(errno.EFBIG, "File too large"),
        # array_record's shard writer (measured under ulimit -f)
        RuntimeError("write() failed: File too large; writing /m/records-00000.tmp; at byte 20000"),
        # tensorstore through orbax
        ValueError(
            'OUT_OF_RANGE: Error writing local file "/w/_sharding": Failed to write 108361 '
            "bytes to file 19: File too large [os_error_code='27']"
        ),
    ],
)
def test_a_full_disk_is_one_line_naming_the_folder_and_the_bytes(error, tmp_path):
    full = fileio.out_of_space(error, tmp_path / "out", "the export e", 3_500_000)
    assert isinstance(full, DataError)
    line = str(full)
    assert "\n" not in line and f"writing the export e to {tmp_path / 'out'}" in line
    assert "it needs about 3.5 MB" in line and " is free" in line
    assert line.split(" while writing")[0] in ("No space left on device", "File too large")


def test_a_full_disk_is_found_behind_the_error_it_caused(tmp_path):
    try:
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError as e:
            raise RuntimeError("commit failed") from e
    except RuntimeError as wrapped:
        assert fileio.no_space(wrapped) == os.strerror(errno.ENOSPC)
    assert fileio.no_space(ValueError("shape mismatch")) is None
    assert fileio.out_of_space(KeyError("x"), tmp_path, "a checkpoint", 10) is None


def test_check_room_refuses_what_the_disk_or_the_file_size_limit_cannot_hold(tmp_path, monkeypatch):
    import resource
    import shutil

    fileio.check_room(tmp_path, "a checkpoint", 1000)  # room: nothing raised
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(fileio.shutil, "disk_usage", lambda p: usage._replace(free=2000))
    with pytest.raises(DataError, match=r"needs about 3.0 KB, more than the 2.0 KB free"):
        fileio.check_room(tmp_path / "new" / "sub", "a checkpoint", 3000)
    monkeypatch.undo()
    monkeypatch.setattr(resource, "getrlimit", lambda which: (4096, resource.RLIM_INFINITY))
    with pytest.raises(DataError, match=r"more than the file-size limit \(ulimit -f\) of 4.1 KB"):
        fileio.check_room(tmp_path, "the export e", 5000)
    fileio.check_room(tmp_path, "the export e", 4000)
