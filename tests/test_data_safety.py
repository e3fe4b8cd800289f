"""Issue 10: no command loses a user's files, every shard is verified, a failure is one line.

A one-house synthetic world (~0.6 s) and its maps in 4-record shards (~0.3 s) are built per
test where a test damages them.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bevbert_jax import synthetic
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.main import main
from bevbert_jax.maps import build, dataset
from bevbert_jax.synthetic import generate
from bevbert_jax.world import observations
from bevbert_jax.world.observations import array_store

ONE = [
    "world.train_houses=1",
    "world.val_seen_houses=0",
    "world.val_unseen_houses=0",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=3",
    "world.val_paths_per_house=1",
    "world.reverie_paths_per_house=1",
    "world.reverie_val_paths_per_house=0",
    "world.instructions_per_path=1",
    "world.val_instructions_per_path=1",
    "model.grid_feat_dim=16",
    "model.view_feat_dim=8",
    "maps.max_cands=16",
]


def cfg_for(root, *extra):
    return config_lib.load_config("synthetic", [*ONE, f"data.root={root}", *extra])


def make(root, *extra, **kw):
    return synthetic.make_world(cfg_for(root, *extra), root, progress=False, log=None, **kw)


def build_train(root, maps, *extra, **kw):
    return build.build_maps(
        cfg_for(root, *extra), maps / "train", split="train", progress=False, shard_size=4, **kw
    )


def build_maps_args(world, maps) -> list[str]:
    """``bevbert-jax build-maps`` of the train split in 4-record shards (``build_train``'s)."""
    return [
        "build-maps",
        "--config",
        "configs/synthetic.py",
        "--maps",
        str(maps),
        "--split",
        "train",
        "--shard-size",
        "4",
        "--no-progress",
        *(f"--config.{o}" for o in ONE),
        f"--config.data.root={world}",
    ]


def one_line_error(capsys, *args) -> str:
    assert main(list(args)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.fixture
def world(tmp_path):
    root = tmp_path / "world"
    make(root)
    return root


@pytest.fixture
def maps(world, tmp_path):
    out = tmp_path / "maps"
    build_train(world, out)
    return out


def snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# ---- 2. nothing is lost: --overwrite replaces only what the tool wrote ------------------------
def _user_folder(path: Path) -> Path:
    (path / "sub").mkdir(parents=True)
    (path / "notes.txt").write_text("my notes")
    (path / "sub" / "thesis.tex").write_text("\\chapter{one}")
    return path


def test_make_world_overwrite_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    user = _user_folder(tmp_path / "mine")
    before = snapshot(user)
    err = one_line_error(
        capsys,
        "make-world",
        "--world",
        str(user),
        "--overwrite",
        "--no-progress",
        *(f"--config.{o}" for o in ONE),
    )
    assert "not a world made by make-world" in err and "notes.txt" in err
    assert snapshot(user) == before
    # a world.json of something else is not ours either
    (user / "world.json").write_text(json.dumps({"format": "someone else's"}))
    with pytest.raises(DataError, match="not a bevbert-jax world manifest"):
        make(user, overwrite=True)
    assert (user / "sub" / "thesis.tex").is_file()


def test_make_world_overwrite_refuses_a_world_with_user_files(world):
    (world / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match=r"holds files make-world did not write \(notes.txt\)"):
        make(world, overwrite=True)
    assert (world / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("where", ["cwd", "parent_of_cwd", "home"])
def test_make_world_refuses_special_folders(tmp_path, monkeypatch, where):
    work = tmp_path / "work"
    (work / "deeper").mkdir(parents=True)
    (work / "keep.txt").write_text("x")
    monkeypatch.setenv("HOME", str(work))
    monkeypatch.chdir(work / "deeper" if where == "parent_of_cwd" else work)
    out = {"cwd": ".", "parent_of_cwd": "..", "home": str(work)}[where]
    if where == "home":
        monkeypatch.chdir(tmp_path)
    with pytest.raises(DataError, match="make-world writes a world folder of its own"):
        synthetic.make_world(cfg_for("w"), out, overwrite=True, progress=False, log=None)
    assert (work / "keep.txt").read_text() == "x"


def test_the_file_system_root_is_refused():
    # only the check: never let a broken make-world near the real root
    with pytest.raises(DataError, match="is the file system root"):
        generate.check_world_out(Path("/"), overwrite=True)


def test_make_world_accepts_an_empty_folder_and_replaces_its_own_world(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    m = make(empty)  # no --overwrite needed
    assert m["counts"]["houses"] == 1 and (empty / "world.json").is_file()
    # its own world, with maps built inside it, is replaced (the maps of the old world go too)
    build.build_maps(cfg_for(empty), empty / "maps" / "train", split="train", progress=False)
    make(empty, "world.seed=5", overwrite=True)
    assert json.loads((empty / "world.json").read_text())["seed"] == 5
    assert not (empty / "maps").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_build_maps_refuses_a_foreign_folder_and_deletes_only_its_files(world, tmp_path):
    user = _user_folder(tmp_path / "maps" / "train")
    (user / "data.npy").write_bytes(b"not ours")
    before = snapshot(user)
    for overwrite in (False, True):
        with pytest.raises(DataError, match="is not a maps folder .* holds other files"):
            build_train(world, tmp_path / "maps", overwrite=overwrite)
    assert snapshot(user) == before
    # a maps folder with a user's file in it: --overwrite replaces the maps, keeps the file
    out = tmp_path / "m2"
    build_train(world, out)
    (out / "train" / "mine.npy").write_bytes(b"keep")
    build_train(world, out, "maps.kappa=0", overwrite=True)
    assert (out / "train" / "mine.npy").read_bytes() == b"keep"
    assert dataset.open_maps(out / "train").manifest["maps"]["kappa"] == 0


# ---- 3. a full disk is a one-line error; stale partial folders are cleaned --------------------
def test_disk_estimate_follows_the_config():
    small = generate.estimate_bytes(cfg_for("w").world)
    per_vp = 36 * 8 * 2 + 12 * 14 * 14 * (16 * 2 + 4 + 1)
    assert 2 * per_vp < small < 80 * per_vp * 1.1  # 1 house of 2..80 viewpoints
    default = generate.estimate_bytes(config_lib.load_config("synthetic", []).world)
    big = generate.estimate_bytes(config_lib.load_config("r2r_pretrain", []).world)
    # the default world (60 houses) measured 677 MB on disk without its maps
    assert 500e6 < default < 1e9 and 5e9 < big < 1e10  # 768-d features: about 11.5x


def test_too_small_disk_is_refused_before_starting(tmp_path, monkeypatch, capsys):
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(generate.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    err = one_line_error(
        capsys,
        "make-world",
        "--world",
        str(tmp_path / "w"),
        "--no-progress",
        *(f"--config.{o}" for o in ONE),
    )
    assert "not enough disk space" in err and "needs about" in err and "1.0 KB is free" in err
    assert list(tmp_path.iterdir()) == []


def test_large_world_says_its_size_first(tmp_path, monkeypatch):
    monkeypatch.setattr(generate, "LARGE_WORLD", 0)
    lines = []
    synthetic.make_world(cfg_for(tmp_path / "w"), tmp_path / "w", progress=False, log=lines.append)
    assert lines[0].startswith("note: this world needs about") and " MB of disk" in lines[0]


def test_disk_full_while_writing_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    # ENOSPC from the shard writes (a full disk used to be a SIGBUS through a memory map)
    calls = []

    def full(fd, data, offset):
        calls.append(offset)
        if len(calls) > 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.pwrite(fd, data, offset)

    monkeypatch.setattr(array_store, "os", _OsWith(pwrite=full))
    err = one_line_error(
        capsys,
        "make-world",
        "--world",
        str(tmp_path / "w"),
        "--no-progress",
        "--workers",
        "1",
        *(f"--config.{o}" for o in ONE),
    )
    assert "No space left on device while writing the world" in err and "needs about" in err
    assert "partial world was removed" in err
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_in_build_maps_is_one_line_and_a_rerun_finishes(world, tmp_path, capsys):
    good = tmp_path / "good"
    build_train(world, good)
    real = build.ArrayRecordWriter
    opened = []

    class FillsUp:  # the third shard meets a full disk, as array_record reports it
        def __init__(self, path, options):
            self.w, self.path = real(path, options), path
            opened.append(path)

        def write(self, data):
            self.w.write(data)

        def close(self):
            self.w.close()
            if len(opened) == 3:
                raise RuntimeError(f"write() failed: File too large; writing {self.path}")

    build.ArrayRecordWriter = FillsUp
    try:
        err = one_line_error(capsys, *build_maps_args(world, tmp_path / "maps"))
    finally:
        build.ArrayRecordWriter = real
    train = tmp_path / "maps" / "train"
    assert f"File too large while writing the train maps to {train}" in err
    per = (
        sum(
            s["bytes"]
            for s in json.loads((good / "train" / "manifest.json").read_text())["shards"][:2]
        )
        / 8
    )  # the two finished shards' bytes a record, for the 6 records left
    need = err.split("it needs about ")[1].split(" KB")[0]
    assert float(need) == pytest.approx(per * 6 / 1000, abs=0.051)
    assert not list(train.glob("*.tmp"))  # the shard being written is gone, not left to fill
    assert not json.loads((train / "manifest.json").read_text())["complete"]
    assert main(["verify", str(tmp_path / "maps")]) != 0
    capsys.readouterr()
    build_train(world, tmp_path / "maps")  # the rerun writes the missing shards only
    now, want = snapshot(train), snapshot(good / "train")
    assert all(now[k] == want[k] for k in want if k != "manifest.json")


class _OsWith:
    """The os module with some functions replaced (for array_store only)."""

    def __init__(self, **fns):
        self._fns = fns

    def __getattr__(self, name):
        return self._fns.get(name) or getattr(os, name)


def test_store_shards_are_not_written_through_a_memory_map(tmp_path, monkeypatch):
    def no_memmap(*a, **k):
        raise AssertionError("a memory-mapped write turns a full disk into SIGBUS")

    monkeypatch.setattr(np.lib.format, "open_memmap", no_memmap)
    monkeypatch.setattr(np, "memmap", no_memmap)
    with observations.ArrayStoreWriter(tmp_path / "s", {"depth": (12, 14, 14)}, shard_size=3) as w:
        for i in range(4):
            w.add("s", f"v{i}", depth=np.full((12, 14, 14), i, np.float32))
    monkeypatch.undo()
    got = np.load(tmp_path / "s" / "shard-00001.depth.npy")
    assert got.shape == (1, 12, 14, 14) and got[0, 0, 0, 0] == 3


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_partial_folders_are_cleaned_busy_ones_named(tmp_path):
    dead = _dead_pid()
    stale = tmp_path / f".w.partial-{dead}"
    (stale / "observations").mkdir(parents=True)
    (stale / "observations" / "shard-00000.depth.npy.partial").write_bytes(b"\0" * 4096)
    old = tmp_path / f".w.old-{dead}"
    old.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        busy = tmp_path / f".w.partial-{sleeper.pid}"
        busy.mkdir()
        other = tmp_path / f".other.partial-{dead}"  # another world's: not ours to touch
        other.mkdir()
        lines = []
        synthetic.make_world(
            cfg_for(tmp_path / "w"), tmp_path / "w", progress=False, log=lines.append
        )
    finally:
        sleeper.kill()
        sleeper.wait()
    assert not stale.exists() and not old.exists()
    assert busy.is_dir() and other.is_dir()
    text = "\n".join(lines)
    assert "removed 2 folder(s) left by an interrupted make-world" in text
    assert str(busy) in text and "still running" in text
    assert (tmp_path / "w" / "world.json").is_file()


def test_kill_9_leaves_a_partial_folder_the_next_run_removes(tmp_path):
    import signal
    import time

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "w"
    many = [o for o in ONE if not o.startswith("world.train_houses")] + ["world.train_houses=40"]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bevbert_jax.main",
            "make-world",
            "--world",
            str(out),
            "--workers",
            "1",
            "--no-progress",
            *(f"--config.{o}" for o in many),
        ],
        cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not list(tmp_path.glob(".w.partial-*/observations")):
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    partial = list(tmp_path.glob(".w.partial-*"))
    assert len(partial) == 1 and not out.exists()
    lines = []
    synthetic.make_world(cfg_for(out), out, progress=False, log=lines.append)
    assert not partial[0].exists() and any(str(partial[0]) in ln for ln in lines)
    # the killed make-world's lock is taken over with a notice naming it
    assert any(
        f"took over the lock of bevbert-jax make-world (pid {proc.pid}" in ln for ln in lines
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


# ---- 4. rebuild repairs exactly the missing / truncated / corrupt shards ----------------------
def _built_shards(world, maps, capsys=None):
    seen = []
    build_train(
        world, maps, hook=lambda e, s, r: seen.append(s) if e == "shard" else None, log=print
    )
    return seen


@pytest.mark.parametrize("damage", ["delete", "truncate", "corrupt", "side"])
def test_rebuild_repairs_exactly_the_bad_shards(world, maps, damage, capsys):
    train = maps / "train"
    good = snapshot(train)
    m = json.loads((train / "manifest.json").read_text())
    assert m["num_shards"] == 4 and all(len(s["sha256"]) == 64 for s in m["shards"])
    assert set(m["files"]) == {"samples.npy", "text.npy", "text_len.npy", "instr_ids.json"}
    assert _built_shards(world, maps) == []  # intact: a no-op
    shard = train / "records-00002.array_record"
    if damage == "delete":
        shard.unlink()
    elif damage == "truncate":
        shard.write_bytes(shard.read_bytes()[:-1000])
    elif damage == "corrupt":  # same size, a few bytes flipped in the padding: only the
        data = bytearray(shard.read_bytes())  # checksum can tell
        data[-10:] = bytes(b ^ 0xFF for b in data[-10:])
        shard.write_bytes(bytes(data))
    else:
        (train / "samples.npy").write_bytes((train / "samples.npy").read_bytes()[:-8])
    capsys.readouterr()
    rebuilt = _built_shards(world, maps)
    out = capsys.readouterr().out
    assert rebuilt == ([] if damage == "side" else [2])
    assert "repairing 1 damaged or missing file(s)" in out
    assert ("samples.npy" if damage == "side" else "records-00002.array_record") in out
    assert {
        "delete": "missing",
        "truncate": "truncated",
        "corrupt": "corrupt",
        "side": "truncated",
    }[damage] in out
    now = snapshot(train)
    assert now.keys() == good.keys()
    assert all(now[k] == good[k] for k in now if k != "manifest.json")  # byte-identical
    assert main(["verify", str(maps)]) == 0


def test_build_maps_cli_says_what_it_repaired(world, maps, capsys):
    (maps / "train" / "records-00001.array_record").unlink()
    assert main(build_maps_args(world, maps)) == 0
    out = capsys.readouterr().out
    assert "records-00001.array_record missing" in out and "train: " in out
    assert (maps / "train" / "records-00001.array_record").is_file()


def test_resume_rebuilds_a_damaged_finished_shard(world, tmp_path):
    class Stop(Exception):
        pass

    def stop(event, shard, record):
        if event == "shard" and shard == 1:
            raise Stop

    out = tmp_path / "maps"
    with pytest.raises(Stop):
        build_train(world, out, hook=stop)
    shard0 = out / "train" / "records-00000.array_record"
    data = bytearray(shard0.read_bytes())  # same size: the old size check let it through
    data[-10:] = bytes(b ^ 0xFF for b in data[-10:])
    shard0.write_bytes(bytes(data))
    seen = []
    build_train(world, out, hook=lambda e, s, r: seen.append(s) if e == "shard" else None)
    assert seen == [0, 2, 3]


# ---- 5. readers name the damaged file and the fix ---------------------------------------------
def test_reader_errors_name_the_file_and_the_fix(world, maps):
    train = maps / "train"
    shard = train / "records-00001.array_record"
    data = bytearray(shard.read_bytes())
    data[200:216] = bytes(b ^ 0xFF for b in data[200:216])  # inside the chunk: Riegeli sees it
    shard.write_bytes(bytes(data))
    ds = dataset.open_maps(train)
    ds.record(0)  # shard 0 is fine
    with pytest.raises(
        DataError,
        match=r"records-00001.array_record is corrupt \(its checksum differs.*"
        r"run bevbert-jax build-maps .* again",
    ):
        ds.record(4)  # shard 1 (4 records a shard): checked once, on its first read
    # a byte flipped where Riegeli's own hash does not look (the padding): the checksum sees it
    pad = bytearray(shard.read_bytes())
    pad[200:216] = bytes(b ^ 0xFF for b in pad[200:216])
    pad[-10:] = bytes(b ^ 0xFF for b in pad[-10:])
    shard.write_bytes(bytes(pad))
    with pytest.raises(DataError, match=r"records-00001.array_record is corrupt \(its checksum"):
        dataset.open_maps(train).record(4)
    shard.write_bytes(bytes(data))
    # a manifest without checksums (older builds): Riegeli's own error, as one line
    m = json.loads((train / "manifest.json").read_text())
    for sh in m["shards"]:
        sh.pop("sha256")
    (train / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"records-00001.array_record is corrupt .*Riegeli"):
        dataset.open_maps(train).record(4)
    shard.write_bytes(bytes(data[:-1000]))
    with pytest.raises(DataError, match=r"records-00001.array_record is truncated"):
        dataset.open_maps(train).record(4)
    samples = train / "samples.npy"
    samples.write_bytes(samples.read_bytes()[:-8])
    with pytest.raises(DataError, match=r"samples.npy is truncated .*build-maps"):
        dataset.open_maps(train)
    # without a recorded size, numpy's mmap ValueError is turned into the same kind of message
    m = json.loads((train / "manifest.json").read_text())
    del m["files"]
    (train / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"samples.npy is unreadable .*build-maps"):
        dataset.open_maps(train)
    (train / "manifest.json").write_text('{"format": "bevbert-jax-maps", "vers')
    with pytest.raises(DataError, match=r"manifest.json is corrupt .*--overwrite"):
        dataset.open_maps(train)


def test_corrupt_manifest_from_every_command_and_the_way_out(world, maps, capsys):
    (maps / "train" / "manifest.json").write_text("{ not json")
    png = maps.parent / "m.png"
    err = one_line_error(
        capsys, "show-map", "--maps", str(maps), "--split", "train", "--out", str(png)
    )
    assert "manifest.json is corrupt" in err and "--overwrite" in err
    args = build_maps_args(world, maps)
    err = one_line_error(capsys, *args)
    assert "manifest.json is corrupt" in err and "--overwrite" in err
    assert main([*args, "--overwrite"]) == 0
    assert len(dataset.open_maps(maps / "train")) > 0


def test_store_reader_names_a_damaged_shard(world):
    shard = world / "observations" / "shard-00000.grid_feats.npy"
    m = json.loads((world / "observations" / "manifest.json").read_text())
    rec = m["shards"][0]
    assert rec["bytes"]["grid_feats"] == shard.stat().st_size
    assert len(rec["sha256"]["grid_feats"]) == 64
    key = tuple(rec["keys"][0])
    good = shard.read_bytes()
    flipped = bytearray(good)
    flipped[-3:] = bytes(b ^ 0xFF for b in flipped[-3:])  # same size, values changed
    shard.write_bytes(bytes(flipped))
    with pytest.raises(DataError, match=r"shard-00000.grid_feats.npy is corrupt \(its checksum"):
        observations.open_store(world / "observations").get(*key)
    shard.write_bytes(good[:-1000])
    store = observations.open_store(world / "observations")
    with pytest.raises(
        DataError,
        match=r"shard-00000.grid_feats.npy is truncated .*make-world "
        r"--world .* --overwrite",
    ):
        store.get(*key)
    del rec["bytes"], rec["sha256"]  # an older manifest: numpy's mmap error, as a DataError
    (world / "observations" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"shard-00000.grid_feats.npy cannot be read"):
        observations.open_store(world / "observations").get(*key)
    (world / "observations" / "manifest.json").write_text("[")
    with pytest.raises(DataError, match=r"manifest.json is corrupt .*make-world"):
        observations.open_store(world / "observations")


# ---- 6. maps are checked against the store they are read with ---------------------------------
def test_show_map_refuses_maps_of_a_regenerated_world(world, maps, capsys):
    png = maps.parent / "m.png"
    assert main(["show-map", "--maps", str(maps), "--split", "train", "--out", str(png)]) == 0
    make(world, "world.seed=7", overwrite=True)
    capsys.readouterr()
    err = one_line_error(
        capsys, "show-map", "--maps", str(maps), "--split", "train", "--out", str(png)
    )
    assert "built from another observation store" in err and "--overwrite" in err
    with pytest.raises(DataError, match="another observation store"):
        dataset.open_maps(maps / "train")[0]


def test_build_maps_refuses_an_annotation_file_without_instructions(world, tmp_path):
    from bevbert_jax.world import inputs as inputs_lib

    ann, _ = inputs_lib.annotation_file(cfg_for(world), "train")
    ann.write_text("[]")  # was: a 0-sample split that verify accepted
    out = tmp_path / "empty_maps"
    with pytest.raises(DataError, match=r"split train: .*R2R_train.* has no instructions"):
        build_train(world, out)
    assert not out.exists()  # refused before anything is written


def test_build_maps_notices_new_observations_under_the_same_annotations(world, maps):
    make(world, "world.feature_noise=0.3", overwrite=True)  # same paths, other features
    with pytest.raises(DataError, match=r"from another observation store .*regenerated"):
        build_train(world, maps)
    build_train(world, maps, overwrite=True)
    assert len(dataset.open_maps(maps / "train")[0]["map_feats"]) > 0


# ---- verify ------------------------------------------------------------------------------------
def test_verify_names_every_bad_file(world, maps, capsys):
    assert main(["verify", str(maps), str(world)]) == 0
    out = capsys.readouterr().out
    assert out.count("ok ") == 2 and "sizes and checksums match" in out
    (maps / "train" / "records-00003.array_record").unlink()
    t = maps / "train" / "text.npy"
    t.write_bytes(t.read_bytes()[:-4] + b"\1\1\1\1")
    s = world / "observations" / "shard-00000.depth.npy"
    data = bytearray(s.read_bytes())
    data[-4:] = b"\x7f\x7f\x7f\x7f"
    s.write_bytes(bytes(data))
    assert main(["verify", str(maps), str(world)]) == 1
    out = capsys.readouterr().out
    assert "records-00003.array_record: missing" in out
    assert "text.npy: corrupt" in out
    assert "shard-00000.depth.npy: corrupt" in out
    assert "fix: run bevbert-jax build-maps" in out and "fix: regenerate the world" in out
    assert "3 damaged or missing file(s)" in out
    assert main(["verify", "--quick", str(maps)]) == 1  # sizes only: the missing shard
    assert "records-00003" in capsys.readouterr().out
    err = one_line_error(capsys, "verify", str(world / "R2R"))
    assert "is not a maps folder, an array store or a world" in err


def test_verify_reports_a_split_without_its_manifest_and_a_split_that_is_gone(world, maps, capsys):
    shutil.copytree(maps / "train", maps / "val_seen")
    (maps / "train" / "manifest.json").unlink()  # was passed over: verify said ok, exit 0
    assert main(["verify", str(maps)]) == 1
    out = capsys.readouterr().out
    assert "train/manifest.json: missing: the folder holds maps files but no manifest" in out
    assert "--split train --overwrite" in out
    assert f"ok   maps {maps / 'val_seen'}" in out and "1 damaged or missing file(s)" in out
    # a world whose world.json names a split that has no maps folder under maps/
    shutil.copytree(maps, world / "maps")
    meta = json.loads((world / "world.json").read_text())
    meta["splits"]["val_unseen"] = meta["splits"]["train"]
    (world / "world.json").write_text(json.dumps(meta))
    assert main(["verify", "--quick", str(world)]) == 1
    out = capsys.readouterr().out
    assert "val_unseen/manifest.json: missing: this split's maps folder is not there" in out
    assert "2 damaged or missing file(s)" in out


def test_verify_flags_maps_of_a_regenerated_world(world, maps, capsys):
    make(world, "world.seed=3", overwrite=True)
    assert main(["verify", str(maps / "train")]) == 1
    out = capsys.readouterr().out
    assert "built from another observation store" in out and "--overwrite" in out
