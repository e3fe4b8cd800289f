"""The authors' data layout on real Matterport graphs: check-data, import-features, build-maps,
and (slow) pre-training, fine-tuning and evaluation from ``--config.data.root`` alone.

The files are written in the authors' names, keys, shapes, dtypes and compression (random
values) for three small real scans: one with training paths, one with val_unseen paths, one with
test paths (``../shared/data``; skipped where it is absent).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_same_shards, mid_shard, run_cli, shared_path

from bevbert_jax.main import main
from bevbert_jax.world import layout

SCANS = {"train": "Pm6F8kyY3z2", "val_seen": "Pm6F8kyY3z2", "val_unseen": "8194nk5LbLH"}
TEST_SCAN = "gYvKGZ5eRqb"
GRID = 16  # grid feature width of the test files (the authors': 768); model.grid_feat_dim too
SMALL = [
    "model.hidden_size=32",
    "model.num_heads=2",
    "model.intermediate_size=64",
    "model.text_layers=1",
    "model.pano_layers=1",
    "model.topo_layers=1",
    "model.metric_layers=1",
    f"model.grid_feat_dim={GRID}",
    "model.max_text_len=24",
    "maps.map_scale=7",
    "batch_size=8",  # a multiple of the test processes' 8 host devices
]


def _vps(conn: Path, scan: str) -> list[str]:
    return [d["image_id"] for d in json.loads((conn / f"{scan}_connectivity.json").read_text())]


def write_authors_root(root: Path, drop: tuple[str, str] | None = None) -> Path:
    """The authors' layout under ``root`` for :data:`SCANS` and :data:`TEST_SCAN`; ``drop``, a
    (file key, scan_vp) pair, leaves that viewpoint out of one feature file."""
    src = shared_path("matterport", "connectivity")
    r2r = shared_path("R2R")
    ann = root / "datasets/R2R/annotations"
    (ann / "pretrain_map").mkdir(parents=True)
    conn = root / "datasets/R2R/connectivity"
    conn.mkdir(parents=True)
    scans = sorted(set(SCANS.values()) | {TEST_SCAN})
    for s in scans:
        shutil.copy(src / f"{s}_connectivity.json", conn)
    rng = np.random.default_rng(0)
    for split in ("train", "val_seen", "val_unseen", "test"):
        scan = TEST_SCAN if split == "test" else SCANS[split]
        recs = [r for r in json.loads((r2r / f"R2R_{split}.json").read_text()) if r["scan"] == scan]
        lines = []
        for r in recs:
            r["instr_encodings"] = [
                [101, *rng.integers(1000, 2000, 10).tolist(), 102] for _ in r["instructions"]
            ]
            for k, enc in enumerate(r["instr_encodings"]):
                lines.append(
                    dict(
                        instr_id=f"{r['path_id']}_{k}",
                        scan=scan,
                        path=r["path"],
                        heading=r["heading"],
                        instr_encoding=enc,
                    )
                )
        (ann / f"R2R_{split}_enc.json").write_text(json.dumps(recs))
        if split != "test":
            (ann / "pretrain_map" / f"R2R_{split}_enc.jsonl").write_text(
                "".join(json.dumps(x) + "\n" for x in lines)
            )
    write_features(root, conn, scans, rng, drop)
    return root


def write_features(
    root: Path,
    conn: Path,
    scans,
    rng,
    drop: tuple[str, str] | None = None,
    views: str = "clip",
    grids: str = "clip",
) -> None:
    """The authors' four feature files (random values, their keys, dtypes and compression) for
    every viewpoint of ``scans``; ``views`` / ``grids`` the encoder in the names (REVERIE's
    configs read the 768-wide ``imagenet`` views); ``drop`` leaves one (file, scan_vp) out."""
    feats = {
        f"datasets/R2R/features/pth_vit_base_patch16_224_{views}.hdf5": (
            (36, 512 if views == "clip" else 768),
            np.float32,
            None,
        ),
        f"img_features/vit_b16_224_{grids}_patch.hdf5": ((12, 196, GRID), np.float16, "gzip"),
        "img_features/depth_14x14.hdf5": ((12, 14, 14), np.float32, None),
        "img_features/semantic_14x14.hdf5": ((12, 14, 14), np.uint8, "gzip"),
    }
    for rel, (shape, dtype, comp) in feats.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(root / rel, "w") as f:
            for s in scans:
                for vp in _vps(conn, s):
                    if drop == (rel, f"{s}_{vp}"):
                        continue
                    if dtype == np.uint8:
                        x = rng.integers(0, 40, shape).astype(dtype)
                    else:
                        x = rng.random(shape).astype(dtype)
                    f.create_dataset(f"{s}_{vp}", data=x, compression=comp)


@pytest.fixture(scope="module")
def authors_root(tmp_path_factory):
    return write_authors_root(tmp_path_factory.mktemp("authors"))


def args(root: Path, config: str = "configs/r2r_pretrain.py", *extra: str) -> list[str]:
    return [
        "--config",
        config,
        f"--config.data.root={root}",
        *(f"--config.{o}" for o in SMALL),
        *extra,
    ]


def test_the_layout_names_the_authors_files(authors_root):
    from bevbert_jax.config import load as config_lib

    pre = config_lib.load_config("configs/r2r_pretrain.py", [f"data.root={authors_root}"])
    ft = config_lib.load_config("configs/r2r_finetune.py", [f"data.root={authors_root}"])
    assert layout.is_authors(authors_root)
    a = layout.annotations(pre, "val_unseen")
    assert (
        a.get() == authors_root / "datasets/R2R/annotations/pretrain_map/R2R_val_unseen_enc.jsonl"
    )
    assert a.reader == "pretrain_jsonl"
    b = layout.annotations(ft, "val_unseen")
    assert b.get() == authors_root / "datasets/R2R/annotations/R2R_val_unseen_enc.json"
    assert b.reader == "r2r_enc"
    assert layout.annotations(ft, "test").get().name == "R2R_test_enc.json"
    assert layout.connectivity(ft).get() == authors_root / "datasets/R2R/connectivity"
    files = {f: i.get().name for f, i in layout.feature_files(ft).items()}
    assert files == {
        "view_feats": "pth_vit_base_patch16_224_clip.hdf5",
        "grid_feats": "vit_b16_224_clip_patch.hdf5",
        "depth": "depth_14x14.hdf5",
        "semantics": "semantic_14x14.hdf5",
    }
    assert layout.observations(ft).candidates[0] == authors_root / "observations"


def test_check_data_lists_every_input_and_what_makes_the_store(authors_root, capsys):
    assert main(["check-data", *args(authors_root)]) == 0
    out = capsys.readouterr().out
    assert "pretrain_map/R2R_train_enc.jsonl" in out
    assert "R2R_test_enc.json" in out  # the test split, optional, found
    # val_unseen: 15 paths x 3 instructions on one scan
    assert "45 instructions, 1 scans (pretrain_jsonl)" in out
    row = next(ln for ln in out.splitlines() if ln.startswith("observations "))
    assert row.split()[1] == "made" and row.endswith(str(authors_root / "observations"))
    assert "made by: bevbert-jax import-features" in out
    assert "[36, 512] float32" in out and f"[12, 14, 14, {GRID}]" in out


def test_a_viewpoint_missing_from_a_feature_file(tmp_path, capsys):
    scan = SCANS["val_unseen"]
    vps = _vps(shared_path("matterport", "connectivity"), scan)
    rel = "img_features/depth_14x14.hdf5"
    root = write_authors_root(tmp_path / "d", drop=(rel, f"{scan}_{vps[3]}"))
    assert main(["check-data", *args(root)]) == 1
    out = capsys.readouterr().out
    assert f"lacks 1 viewpoints of the annotations, e.g. {scan}_{vps[3]}" in out
    assert "1 required input(s) missing or unusable: depth" in out
    # import-features refuses it the same way, naming the file, and writes nothing
    assert main(["import-features", *args(root), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"error: {root / rel}: lacks 1 viewpoints of the annotations" in err
    assert not (root / "observations" / "manifest.json").exists()


def test_missing_annotations_are_one_line_naming_the_file_and_check_data(tmp_path, capsys):
    root = write_authors_root(tmp_path / "d")
    (root / "datasets/R2R/annotations/pretrain_map/R2R_val_unseen_enc.jsonl").unlink()
    (root / "datasets/R2R/annotations/R2R_val_unseen_enc.json").unlink()
    assert main(["build-maps", *args(root), "--split", "val_unseen", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "val_unseen annotations: not found" in err
    assert "pretrain_map/R2R_val_unseen_enc.jsonl" in err and "check-data" in err
    assert not (root / "maps").exists()  # nothing written


def test_wrong_feature_width_is_named(tmp_path, capsys):
    root = write_authors_root(tmp_path / "d")
    over = [f"--config.model.grid_feat_dim={2 * GRID}"]
    assert main(["check-data", *args(root), *over]) == 1
    out = capsys.readouterr().out
    assert f"bad: grid_feats are {GRID} wide, model.grid_feat_dim is {2 * GRID}" in out
    assert main(["import-features", *args(root), *over, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"vit_b16_224_clip_patch.hdf5: grid_feats are {GRID} wide" in err
    assert not (root / "observations" / "manifest.json").exists()
    # 768-d views are the ImageNet file, which this root does not hold: missing, named
    assert main(["check-data", *args(root), "--config.model.view_feat_dim=768"]) == 1
    out = capsys.readouterr().out
    assert "view features" in out and "pth_vit_base_patch16_224_imagenet.hdf5" in out


def test_view_features_stored_as_byte_strings_are_refused(tmp_path, capsys):
    root = write_authors_root(tmp_path / "d")
    rel = root / "datasets/R2R/features/pth_vit_base_patch16_224_clip.hdf5"
    with h5py.File(rel, "a") as f:  # every dataset rewritten as the text of its numbers
        for k in list(f.keys()):
            text = np.char.mod("%.4f", f[k][...]).astype("S8")
            del f[k]
            f.create_dataset(k, data=text)
    assert main(["check-data", *args(root)]) == 1
    out = capsys.readouterr().out
    assert "holds |S8 values, not numbers" in out
    assert main(["import-features", *args(root), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "pth_vit_base_patch16_224_clip.hdf5" in err and "not numbers" in err
    assert not (root / "observations" / "manifest.json").exists()


def test_import_features_then_build_maps(authors_root, capsys):
    assert main(["import-features", *args(authors_root), "--no-progress"]) == 0
    store = authors_root / "observations"
    manifest = json.loads((store / "manifest.json").read_text())
    assert set(manifest["fields"]) == {"view_feats", "grid_feats", "depth", "semantics"}
    # the converted values are the file's (float16 in our store)
    from bevbert_jax.world import observations

    conv = observations.open_store(store)
    scan = SCANS["val_unseen"]
    vp = _vps(authors_root / "datasets/R2R/connectivity", scan)[0]
    with h5py.File(authors_root / "img_features/vit_b16_224_clip_patch.hdf5") as f:
        raw = f[f"{scan}_{vp}"][...]
    got = conv.get(scan, vp, ["grid_feats"])["grid_feats"]
    np.testing.assert_array_equal(got.reshape(12, 196, GRID), raw)
    with h5py.File(authors_root / "img_features/depth_14x14.hdf5") as f:
        depth = f[f"{scan}_{vp}"][...]
    np.testing.assert_allclose(conv.get(scan, vp, ["depth"])["depth"], depth * 10, rtol=1e-6)
    # a second run finds the store complete and converts nothing again
    before = {p.name: p.stat().st_mtime_ns for p in store.iterdir()}
    assert main(["import-features", *args(authors_root), "--no-progress"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in store.iterdir()} == before
    capsys.readouterr()
    assert main(["build-maps", *args(authors_root), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "val_unseen: " in out and "-> " in out
    assert (authors_root / "maps" / "val_unseen" / "manifest.json").is_file()


def run_the_stages(root: Path, tmp_path: Path, capsys, pre: str, ft: str, small) -> dict:
    """check-data -> pretrain (builds the maps, converting the features first) -> finetune ->
    evaluate on val_unseen (scored) and on test (a submission, no scores), each from
    ``--config.data.root`` alone; returns val_unseen's aggregate scores and both submissions."""

    def cli(*argv) -> None:
        assert main(list(argv)) == 0, capsys.readouterr()

    def cfg(config: str) -> list[str]:
        return ["--config", config, f"--config.data.root={root}", *(f"--config.{o}" for o in small)]

    cli("check-data", *cfg(pre))
    short = ["schedule.total_steps=2", "schedule.warmup_steps=1", "eval.every=2", "log.every=1"]
    flags = [f"--config.{o}" for o in [*short, "ckpt.every=2"]]
    cli("pretrain", *cfg(pre), "--workdir", str(tmp_path / "pt"), "--no-progress", *flags)
    assert (root / "observations" / "manifest.json").is_file()  # converted once, by pretrain
    one = ["schedule.total_steps=1", "eval.every=1", "log.every=1", "ckpt.every=1"]
    flags = [f"--config.{o}" for o in [*one, "agent.eval_episodes=6"]]
    init = f"--config.ckpt.init={tmp_path / 'pt' / 'best'}"
    cli("finetune", *cfg(ft), "--workdir", str(tmp_path / "ft"), "--no-progress", init, *flags)
    capsys.readouterr()
    out = tmp_path / "eval"
    ev = ["evaluate", "--export", str(tmp_path / "ft" / "best"), "--no-progress"]
    cli(*ev, "--split", "val_unseen", "--out", str(out / "scores.json"))
    cli(*ev, "--split", "test", "--out", str(out / "test_scores.json"))
    said = capsys.readouterr().out
    assert "has no expert paths" in said and not (out / "test_scores.json").exists()
    return dict(
        scores=json.loads((out / "scores.json").read_text())["aggregate"],
        val=json.loads((out / "submission_val_unseen.json").read_text()),
        test=json.loads((out / "submission_test.json").read_text()),
    )


@pytest.mark.slow
def test_from_the_authors_downloads_to_a_test_submission(tmp_path, capsys):
    """The stages on R2R (:func:`run_the_stages`), on real graphs."""
    root = write_authors_root(tmp_path / "D")
    got = run_the_stages(
        root, tmp_path, capsys, "configs/r2r_pretrain.py", "configs/r2r_finetune.py", SMALL
    )
    assert 0.0 <= got["scores"]["sr"] <= 1.0
    assert len(got["val"]) == 45  # every val_unseen instruction of the scan
    recs = json.loads((root / "datasets/R2R/annotations/R2R_test_enc.json").read_text())
    assert {e["instr_id"] for e in got["test"]} == {
        f"{r['path_id']}_{k}" for r in recs for k in range(len(r["instructions"]))
    }
    for e in got[
        "test"
    ]:  # the leaderboard's format: [viewpoint, heading, elevation] from the start
        assert all(len(step) == 3 for step in e["trajectory"])


def test_prevalent_augmentation_is_appended_to_the_training_split(tmp_path):
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import DataError
    from bevbert_jax.world import inputs

    root = write_authors_root(tmp_path / "d")
    pm = root / "datasets/R2R/annotations/pretrain_map"
    lines = (pm / "R2R_train_enc.jsonl").read_text().splitlines()
    aug = [json.loads(x) | {"instr_id": f"aug{k}_0"} for k, x in enumerate(lines[:5])]
    (pm / "R2R_prevalent_aug_train_enc.jsonl").write_text(
        "".join(json.dumps(a) + "\n" for a in aug)
    )
    over = [f"data.root={root}", "data.augmentation=prevalent"]
    cfg = config_lib.load_config("configs/r2r_pretrain.py", over)
    train = inputs.load_items(cfg, "train")
    assert len(train) == len(lines) + 5 and [it.instr_id for it in train[-5:]] == [
        f"aug{k}_0" for k in range(5)
    ]
    assert len(inputs.load_items(cfg, "val_seen")) == 12  # validation splits get none
    (tmp_path / "ours" / "R2R").mkdir(parents=True)  # our layout holds no Prevalent file
    shutil.copy(
        root / "datasets/R2R/annotations/R2R_train_enc.json", tmp_path / "ours/R2R/R2R_train.json"
    )
    ours = config_lib.load_config(
        "configs/r2r_pretrain.py", [f"data.root={tmp_path / 'ours'}", over[1]]
    )
    with pytest.raises(DataError, match="prevalent names the authors' R2R Prevalent file"):
        inputs.load_items(ours, "train")


@pytest.mark.slow
def test_import_features_killed_mid_shard_resumes_to_the_same_store(tmp_path):
    """kill -9 while a shard is being written (its ``.partial`` files there, one shard
    finished): the rerun completes a store whose shard files equal an uninterrupted run's."""
    root = write_authors_root(tmp_path / "d")
    whole, killed = tmp_path / "whole", tmp_path / "killed"

    def cmd(out):
        return ["import-features", *args(root), "--no-progress", "--shard-size", "16",
                "--observations", str(out)]  # fmt: skip

    run_cli(cmd(whole))
    assert run_cli(cmd(killed), kill_when=lambda: mid_shard(killed)), "it ended unkilled"
    assert not json.loads((killed / "manifest.json").read_text()).get("complete")
    run_cli(cmd(killed))
    assert_same_shards(killed, whole)
