"""REVERIE and RxR from the authors' layout with ``--config.data.root`` alone, as R2R
(tests/test_real_layout.py): check-data, pre-training (which converts the features and builds
the maps), fine-tuning, evaluation on val_unseen and the test split's submission.

The files are written in the authors' names and keys (their ``configs/rvr_pretrain.json`` and
``configs/rxr_pretrain.json``, ``map_nav_src/reverie/data_utils.py`` and
``map_nav_src/r2r/data_utils.py``) on real Matterport graphs from ``../shared/data``: REVERIE's
real records and boxes for three scans; RxR's guide records built on real R2R paths of the
same scans (no RxR annotations are under ``../shared/data``), with random encodings.
"""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import shared_path
from test_real_layout import SCANS, SMALL, TEST_SCAN, run_the_stages, write_features

from bevbert_jax.errors import DataError
from bevbert_jax.world import layout

REVERIE_SCANS = {"train": "JF19kD82Mey", "val_unseen": "8194nk5LbLH", "test": "WYY7iVyf5p8"}
REVERIE_SCANS["val_seen"] = REVERIE_SCANS["train"]
REVERIE_SMALL = [*SMALL, "model.obj_prob_size=10", "model.max_objects=6", "model.max_text_len=24"]
SPM_PIECES = 60  # the test's sentencepiece model; XLM-R ids add 4 specials less one, and <mask>
RXR_SMALL = [
    *SMALL,
    f"model.vocab_size={SPM_PIECES + 2}",
    "model.max_text_len=24",
    "maps.max_steps=8",
]
SPLITS = ("train", "val_seen", "val_unseen", "test")


def _graphs(root: Path, scans) -> Path:
    src = shared_path("matterport", "connectivity")
    conn = root / "datasets/R2R/connectivity"
    conn.mkdir(parents=True)
    for s in scans:
        shutil.copy(src / f"{s}_connectivity.json", conn)
    return conn


def _jsonl(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def write_reverie_root(root: Path) -> Path:
    """REVERIE in the authors' layout: ``REVERIE_{split}_enc.json`` (fine-tuning, evaluation),
    ``pretrain/REVERIE_{split}_enc.jsonl`` (instr_id ``{path_id}_{objId}_{k}``, ``pos_vps``),
    ``BBoxes.json``, the object features and the four feature files (ImageNet views)."""
    rev = shared_path("REVERIE")
    scans = sorted(set(REVERIE_SCANS.values()))
    conn = _graphs(root, scans)
    boxes = json.loads(gzip.open(rev / "BBoxes.json.gz").read())
    boxes = {k: v for k, v in boxes.items() if k.split("_")[0] in scans}
    ann = root / "datasets/REVERIE/annotations"
    ann.mkdir(parents=True)
    (ann / "BBoxes.json").write_text(json.dumps(boxes))
    rng = np.random.default_rng(0)
    for split in SPLITS:
        scan = REVERIE_SCANS[split]
        recs = [
            r for r in json.loads((rev / f"REVERIE_{split}.json").read_text()) if r["scan"] == scan
        ]
        assert recs, (split, scan)
        lines = []
        for r in recs:
            r["instr_encodings"] = [
                [101, *rng.integers(1000, 2000, 10).tolist(), 102] for _ in r["instructions"]
            ]
            if split == "test":
                continue
            pos = sorted(
                k.split("_", 1)[1]
                for k, v in boxes.items()
                if k.startswith(scan) and str(r["objId"]) in v
            )
            for k, enc in enumerate(r["instr_encodings"]):
                lines.append(
                    dict(
                        instr_id=f"{r['id']}_{k}",
                        scan=scan,
                        path=r["path"],
                        heading=r["heading"],
                        instr_encoding=enc,
                        pos_vps=pos,
                    )
                )
        (ann / f"REVERIE_{split}_enc.json").write_text(json.dumps(recs))
        if split != "test":
            _jsonl(ann / "pretrain" / f"REVERIE_{split}_enc.jsonl", lines)
    width = 768 + 10  # the object's ViT feature, then obj_prob_size class logits
    feats = root / "datasets/REVERIE/features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5"
    feats.parent.mkdir(parents=True)
    with h5py.File(feats, "w") as f:
        for key, objs in boxes.items():
            ids = sorted(objs)
            if not ids:
                continue
            d = f.create_dataset(key, data=rng.random((len(ids), width)).astype(np.float32))
            d.attrs["obj_ids"] = np.array(ids, dtype=h5py.string_dtype())
            d.attrs["directions"] = rng.uniform(-1, 1, (len(ids), 2)).astype(np.float32)
            d.attrs["sizes"] = rng.integers(20, 300, (len(ids), 2)).astype(np.float32)
            d.attrs["bboxes"] = rng.integers(0, 300, (len(ids), 4)).astype(np.float32)
    write_features(root, conn, scans, rng, views="imagenet", grids="imagenet")
    return root


def write_rxr_root(root: Path) -> Path:
    """RxR in the authors' layout: ``pretrain/rxr_{split}_guide_enc_xlmr.jsonl`` and
    ``rxr_{split}_guide_enc_xlmr.jsonl`` (one record an instruction, ``instruction_id``,
    ``language``, ``instr_encoding``), on real R2R paths, and a small sentencepiece model where
    the authors' repository keeps XLM-R's (``bert_config/xlm-roberta-base/``)."""
    spm = pytest.importorskip("sentencepiece")
    vocab = root / layout.XLMR_VOCAB
    vocab.parent.mkdir(parents=True)
    corpus = root / "corpus.txt"
    corpus.write_text("walk past the sofa, turn left at the kitchen and stop by the stairs\n" * 40)
    spm.SentencePieceTrainer.train(
        input=str(corpus),
        model_prefix=str(vocab.with_suffix("")),
        vocab_size=SPM_PIECES,
        model_type="char",
        minloglevel=2,
    )
    corpus.unlink()
    r2r = shared_path("R2R")
    scans = sorted(set(SCANS.values()) | {TEST_SCAN})
    conn = _graphs(root, scans)
    ann = root / "datasets/RxR/annotations"
    rng = np.random.default_rng(1)
    iid = 0
    for split in SPLITS:
        scan = TEST_SCAN if split == "test" else SCANS[split]
        recs = [r for r in json.loads((r2r / f"R2R_{split}.json").read_text()) if r["scan"] == scan]
        rows = []
        for r in recs:
            for lang in ("en-US", "hi-IN"):
                rows.append(
                    dict(
                        instruction_id=iid,
                        path_id=r["path_id"],
                        scan=scan,
                        path=r["path"],
                        heading=r["heading"],
                        language=lang,
                        instruction="walk ahead",
                        instr_encoding=[0, *rng.integers(4, SPM_PIECES, 12).tolist(), 2],
                    )
                )
                iid += 1
        _jsonl(ann / f"rxr_{split}_guide_enc_xlmr.jsonl", rows)
        if split != "test":
            _jsonl(ann / "pretrain" / f"rxr_{split}_guide_enc_xlmr.jsonl", rows)
    write_features(root, conn, scans, rng)
    return root


CASES = {
    "reverie": (
        write_reverie_root,
        "configs/reverie_pretrain.py",
        "configs/reverie_finetune.py",
        REVERIE_SMALL,
    ),
    "rxr": (write_rxr_root, "configs/rxr_pretrain.py", "configs/rxr_finetune.py", RXR_SMALL),
}


@pytest.mark.slow
@pytest.mark.parametrize("dataset", sorted(CASES))
def test_from_the_authors_downloads_to_a_test_submission(dataset, tmp_path, capsys):
    write, pre_cfg, ft_cfg, small = CASES[dataset]
    root = write(tmp_path / "D")
    got = run_the_stages(root, tmp_path, capsys, pre_cfg, ft_cfg, small)
    agg, sub = got["scores"], got["test"]
    made = json.loads((root / f"maps_{dataset}" / "train" / "manifest.json").read_text())
    train_file = Path(made["inputs"]["annotations"])
    ann = root / f"datasets/{'REVERIE' if dataset == 'reverie' else 'RxR'}/annotations"
    if dataset == "reverie":
        # pre-training read the authors' pre-training lines, not the fine-tuning file
        assert train_file == (ann / "pretrain/REVERIE_train_enc.jsonl").resolve()
        assert {"sr", "spl", "rgs", "rgspl"} <= set(agg) and 0 <= agg["rgs"] <= agg["sr"] <= 1
        recs = json.loads((ann / "REVERIE_test_enc.json").read_text())
        want = {f"{r['id']}_{k}" for r in recs for k in range(len(r["instructions"]))}
        assert {e["instr_id"] for e in sub} == want
        assert all(isinstance(e["predObjId"], int) for e in sub)  # the leaderboard's key
    else:
        assert train_file == (ann / "pretrain/rxr_train_guide_enc_xlmr.jsonl").resolve()
        assert {"ndtw", "sdtw", "sr"} <= set(agg) and 0 <= agg["sdtw"] <= agg["sr"] <= 1
        assert 0 < agg["ndtw"] <= 1
        lines = (ann / "rxr_test_guide_enc_xlmr.jsonl").read_text().splitlines()
        rows = [json.loads(x) for x in lines]
        assert {e["instr_id"] for e in sub} == {
            f"{r['path_id']}_{r['instruction_id']}" for r in rows
        }
    for e in sub:  # [viewpoint, heading, elevation] from the start viewpoint
        assert all(len(step) == 3 for step in e["trajectory"])


def test_the_layout_names_reverie_and_rxr_files(tmp_path):
    """Pre-training reads the authors' pre-training lines, fine-tuning their _enc files; RxR's
    vocabulary is XLM-R's sentencepiece model where their repository keeps it."""
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.world import tokenizers

    root = tmp_path / "D"
    for rel in (
        "datasets/REVERIE/annotations/pretrain/REVERIE_val_unseen_enc.jsonl",
        "datasets/REVERIE/annotations/REVERIE_val_unseen_enc.json",
        "datasets/RxR/annotations/pretrain/rxr_val_unseen_guide_enc_xlmr.jsonl",
        "datasets/RxR/annotations/rxr_val_unseen_guide_enc_xlmr.jsonl",
    ):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("")
    cfg = {
        c: config_lib.load_config(f"configs/{c}.py", [f"data.root={root}"])
        for c in ("reverie_pretrain", "reverie_finetune", "rxr_pretrain", "rxr_finetune")
    }
    a = layout.annotations(cfg["reverie_pretrain"], "val_unseen")
    assert a.get().relative_to(root).parts[-2:] == ("pretrain", "REVERIE_val_unseen_enc.jsonl")
    assert a.reader == "reverie_jsonl"
    b = layout.annotations(cfg["reverie_finetune"], "val_unseen")
    assert b.get().name == "REVERIE_val_unseen_enc.json" and b.reader == "reverie"
    c = layout.annotations(cfg["rxr_pretrain"], "val_unseen")
    assert c.get().parent.name == "pretrain" and c.reader == "rxr"
    assert layout.annotations(cfg["rxr_finetune"], "val_unseen").get().parent.name == "annotations"
    assert layout.vocabulary(cfg["reverie_pretrain"]) is None  # BERT's, packaged
    with pytest.raises(DataError, match="RxR's encodings are XLM-R ids: set --config.data.vocab"):
        tokenizers.tokenizer_file(cfg["rxr_pretrain"])
    spm = root / layout.XLMR_VOCAB
    spm.parent.mkdir(parents=True)
    spm.write_bytes(b"")
    assert tokenizers.tokenizer_file(cfg["rxr_finetune"]) == spm
