"""What the data side reads from the config: ``data.vocab`` (the tokenizer, in the builder and in
its stale-maps hash) and the static sizes (build-maps reports what the data needs and refuses
data that does not fit; the shipped configs fit the real R2R / REVERIE data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.maps import build
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import instructions, observations, scenes, tokenizers

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
TINY_VOCAB = [
    "[PAD]",
    "[UNK]",
    "[CLS]",
    "[SEP]",
    "[MASK]",
    "walk",
    "to",
    "the",
    "bedroom",
    "go",
    "north",
]
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """A toy data root: one scan (graph A..G), 16-d observations, two R2R instructions."""
    root = tmp_path_factory.mktemp("data")
    conn = root / "connectivity"
    conn.mkdir()
    (conn / "toy_connectivity.json").write_text(
        json.dumps(scenes.to_connectivity(IDS, np.array(POS, float), EDGES))
    )
    rng = np.random.default_rng(0)
    fields = dict(
        view_feats=((36, 16), np.float16),
        grid_feats=((12, 14, 14, 16), np.float16),
        depth=((12, 14, 14), np.float32),
        semantics=((12, 14, 14), np.uint8),
    )
    with observations.ArrayStoreWriter(root / "observations", fields, shard_size=4) as w:
        for vp in IDS:
            w.add(
                "toy",
                vp,
                view_feats=rng.standard_normal((36, 16)).astype(np.float16),
                grid_feats=rng.standard_normal((12, 14, 14, 16)).astype(np.float16),
                depth=rng.uniform(0.3, 4.0, (12, 14, 14)).astype(np.float32),
                semantics=rng.integers(0, 41, (12, 14, 14)).astype(np.uint8),
            )
    (root / "R2R").mkdir()
    ann = [
        dict(
            scan="toy",
            path_id=7,
            path=["A", "B", "C"],
            heading=0.0,
            instructions=["walk to the bedroom", "go north"],
        )
    ]
    (root / "R2R" / "R2R_train.json").write_text(json.dumps(ann))
    return root


def _cfg(root, *over):
    return config_lib.load_config("tiny", [f"data.root={root}", "data.dataset=r2r", *over])


def _vocab(path: Path, tokens) -> Path:
    path.write_text("\n".join(tokens) + "\n")
    return path


# ---- data.vocab ---------------------------------------------------------------------------------
def test_tokenizer_from_config_default_file_and_errors(tmp_path, data_root):
    default = tokenizers.tokenizer_from_config(_cfg(data_root))
    assert default.encode("walk to the bedroom")[0] == 101  # BERT-uncased [CLS]
    vocab = _vocab(tmp_path / "vocab.txt", TINY_VOCAB)
    tok = tokenizers.tokenizer_from_config(_cfg(data_root, f"data.vocab={vocab}"))
    assert tok.encode("walk to the bedroom") == [2, 5, 6, 7, 8, 3]
    with pytest.raises(DataError, match="data.vocab=.*no such file"):
        tokenizers.tokenizer_from_config(_cfg(data_root, f"data.vocab={tmp_path / 'x.txt'}"))
    with pytest.raises(DataError, match="unknown tokenizer file type '.json'"):
        tokenizers.tokenizer_from_config(_cfg(data_root, f"data.vocab={tmp_path / 'v.json'}"))
    with pytest.raises(DataError, match="x.model': no such file"):
        tokenizers.tokenizer_from_config(_cfg(data_root, f"data.vocab={tmp_path / 'x.model'}"))
    with pytest.raises(ConfigError, match="11 ids but model.vocab_size=8"):
        tokenizers.tokenizer_from_config(
            _cfg(data_root, f"data.vocab={vocab}", "model.vocab_size=8")
        )
    with pytest.raises(ConfigError, match="pad id 0 but model.pad_token_id=1"):
        tokenizers.tokenizer_from_config(_cfg(data_root, "model.pad_token_id=1"))


def test_builder_uses_the_configs_vocab_and_hashes_its_checksum(tmp_path, data_root):
    vocab = _vocab(tmp_path / "vocab.txt", TINY_VOCAB)
    plain, custom = _cfg(data_root), _cfg(data_root, f"data.vocab={vocab}")
    assert inputs_lib.load_inputs(plain, "train").items[0].instr_encoding[0] == 101
    assert list(inputs_lib.load_inputs(custom, "train").items[0].instr_encoding) == [
        2,
        5,
        6,
        7,
        8,
        3,
    ]
    h_plain, h_custom = build.config_hash(plain), build.config_hash(custom)
    assert h_plain != h_custom
    _vocab(vocab, TINY_VOCAB[:5] + TINY_VOCAB[:4:-1])  # same path, other ids
    assert build.config_hash(custom) not in (h_custom, h_plain)
    # a folder built with one vocab is refused for another (stale maps)
    out = tmp_path / "maps"
    m = build.build_maps(custom, out, split="train", progress=False)
    np.testing.assert_array_equal(np.load(out / "text.npy")[0, :6], [2, 10, 9, 8, 7, 3])
    assert m["data_sizes"]["longest_path"] == 3
    with pytest.raises(DataError, match="another config"):
        build.build_maps(plain, out, split="train", progress=False)


# ---- static sizes -------------------------------------------------------------------------------
def test_build_maps_reports_and_refuses_sizes(tmp_path, data_root, capsys):
    from bevbert_jax import main

    cfg = _cfg(data_root)
    m = build.build_maps(cfg, tmp_path / "ok", split="train", progress=False)
    d = m["data_sizes"]
    # path A, B, C: nodes A..G (all neighbours of the walked nodes) + stop; 3 candidates each
    assert (d["longest_path"], d["most_nodes"], d["most_cands"]) == (3, 8, 3)
    assert "scan toy" in d["most_nodes_at"]
    with pytest.raises(DataError) as e:
        build.build_maps(
            _cfg(data_root, "maps.max_steps=2", "maps.max_nodes=7"),
            tmp_path / "small",
            split="train",
            progress=False,
        )
    assert "raise maps.max_steps to at least 3" in str(e.value)
    assert "raise maps.max_nodes to at least 8" in str(e.value)
    assert not (tmp_path / "small").exists()  # refused before anything was written
    args = [
        "build-maps",
        "--config",
        "tiny",
        "--split",
        "train",
        "--no-progress",
        f"--maps={tmp_path / 'cli'}",
        f"--config.data.root={data_root}",
        "--config.data.dataset=r2r",
    ]
    assert main.main(args) == 0
    assert "longest path 3 viewpoints (maps.max_steps=4), most nodes 8" in capsys.readouterr().out


@pytest.mark.skipif(not REAL.is_dir(), reason="no ../shared/data (real R2R / REVERIE)")
@pytest.mark.parametrize(
    "name,dataset,folder",
    [("r2r_pretrain", "r2r", "R2R"), ("reverie_pretrain", "reverie", "REVERIE")],
)
def test_pretraining_configs_are_sized_by_the_real_data(name, dataset, folder):
    """T and N of the pre-training configs are the real maxima over train + val (prefixes of
    the expert paths), not a guess: every path fits and the longest needs all of T."""
    cfg = config_lib.load_config(name)
    sc = scenes.Scenes(REAL / "matterport" / "connectivity")
    seen = {"longest_path": 0, "most_nodes": 0, "most_cands": 0}
    for split in ("train", "val_seen", "val_unseen"):
        items = instructions.load_annotations(
            REAL / folder / f"{folder}_{split}.json", dataset, tokenizer=_NoText(), max_len=None
        )
        d = build.data_sizes(build.make_plan(items), sc)
        build.check_data_sizes(cfg, d, split)
        seen = {k: max(v, d[k]) for k, v in seen.items()}
    assert seen["longest_path"] == cfg.maps.max_steps
    assert seen["most_nodes"] == cfg.maps.max_nodes


class _NoText:
    """A tokenizer stand-in: only the paths matter here."""

    cls_id = sep_id = pad_id = mask_id = unk_id = 0
    vocab_size = 1

    def encode_batch(self, texts, max_len=None):
        return [[0] for _ in texts]

    def encode(self, text, max_len=None):
        return [0]
