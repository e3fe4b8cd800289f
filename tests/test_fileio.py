"""Atomic writes: complete or untouched, never half-written, no temporary left behind."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevbert_jax import fileio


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
