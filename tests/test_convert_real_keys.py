"""Importing state dicts with the REAL checkpoints' key names and shapes (frozen in tests/data).

The lists were written from the model definitions of LXMERT (``model_LXRT.pth``), Hugging
Face's XLMRobertaForMaskedLM (xlm-roberta-base) and the authors' GlocalTextPathCMTPreTraining,
not from our exporter, so a naming slip made the same way in both directions of the converter
shows up here as an unused key and a missing parameter. The tensors are cheap strided views of
small random buffers whose entries vary along every axis (a transposed or swapped tensor does
not compare equal).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from flax import traverse_util

from bevbert_jax import convert, trees
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.models import bevbert as M

DATA = Path(__file__).parent / "data"


def _frozen(fname: str) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in (DATA / fname).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, shape = line.split()
        out[name] = tuple(int(x) for x in shape.split(","))
    return out


def _fake(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only [shape] view of a small random buffer: x[i, j, ...] = buf[... + 7 i + j]."""
    mult = [7 ** (len(shape) - 1 - i) for i in range(len(shape))]
    n = 1 + sum((s - 1) * m for s, m in zip(shape, mult))
    buf = rng.standard_normal(n).astype(np.float32)
    return np.lib.stride_tricks.as_strided(
        buf, shape, [m * buf.itemsize for m in mult], writeable=False
    )


def _state(fname: str, seed: int, tied: dict[str, str]) -> dict[str, np.ndarray]:
    """Random tensors with the frozen names and shapes; ``tied[a] = b`` shares b's tensor."""
    rng = np.random.default_rng(seed)
    shapes = _frozen(fname)
    sd = {k: _fake(rng, s) for k, s in shapes.items() if k not in tied}
    for a, b in tied.items():
        assert shapes[a] == shapes[b], (a, b)
        sd[a] = sd[b]
    assert {k: v.shape for k, v in sd.items()} == shapes
    return sd


def _same(ours, theirs, what) -> None:
    """Exact equality (np.testing's comparison is ~10x slower on these sizes)."""
    assert ours.shape == theirs.shape and np.array_equal(ours, theirs), what


def _flat(p):
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(p).items()}


def _zeros_like_shapes(config, tasks):
    """init_params for the parameters a checkpoint lacks, without allocating them."""
    shapes = M.param_shapes(M.from_config(config, tasks=tasks), config)
    return {
        k: np.broadcast_to(np.float32(0), v.shape)
        for k, v in traverse_util.flatten_dict(shapes).items()
    }, shapes


def _unflatten(flat):
    return traverse_util.unflatten_dict(flat)


# The reference's BERT naming, written from the real key lists: our module -> theirs.
_ATTN = {
    "query": "{p}.query",
    "key": "{p}.key",
    "value": "{p}.value",
    "out": "{o}.dense",
    "ln": "{o}.LayerNorm",
}
_LEAF = {"kernel": "weight", "scale": "weight", "bias": "bias", "embedding": "weight"}
_CROSS = {
    "cross": ("visual_attention.att", "visual_attention.output"),
    "lang_attn": ("lang_self_att.self", "lang_self_att.output"),
    "visn_attn": ("visn_self_att.self", "visn_self_att.output"),
}
_CROSS_FFN = {"lang_ffn": ("lang_inter", "lang_output"), "visn_ffn": ("visn_inter", "visn_output")}


def _bert_name(path: str, text: str, cross: str | None, emb: str, mlm: dict[str, str]):
    """The reference key a leaf of ours must come from (None: not in that checkpoint).

    Args:
      text: prefix of the language layers (``...encoder.layer``); cross: of the cross-modal
        layers (both map encoders take it); emb: of the embeddings; mlm: our MLM module -> key
        prefix (``bias`` -> the output bias name).
    """
    parts = path.split("/")
    leaf = _LEAF[parts[-1]]
    if parts[0] == "text" and parts[1] == "embeddings":
        mod = "LayerNorm" if parts[2] == "ln" else parts[2]
        return f"{emb}.{mod}.{leaf}"
    if parts[0] == "text":
        i = int(parts[1].split("_")[1])
        blk, mod = parts[2], parts[3]
        if blk == "attn":
            name = _ATTN[mod].format(p="attention.self", o="attention.output")
        else:
            name = {"inter": "intermediate.dense", "out": "output.dense", "ln": "output.LayerNorm"}[
                mod
            ]
        return f"{text}.{i}.{name}.{leaf}"
    if parts[0] in ("topo", "metric") and parts[1].startswith("layer_") and cross:
        i = int(parts[1].split("_")[1])
        blk, mod = parts[2], parts[3]
        if blk in _CROSS:
            p, o = _CROSS[blk]
            name = _ATTN[mod].format(p=p, o=o)
        else:
            inter, out = _CROSS_FFN[blk]
            name = {"inter": f"{inter}.dense", "out": f"{out}.dense", "ln": f"{out}.LayerNorm"}[mod]
        return f"{cross}.{i}.{name}.{leaf}"
    if parts[0] == "mlm_head":
        return mlm[parts[1]] if len(parts) == 2 else f"{mlm[parts[1]]}.{leaf}"
    return None


def _check_filled(out, sd, name_of, report, text_rows=None):
    """Every leaf ``name_of`` names holds that tensor (transposed for kernels) and was loaded;
    every other leaf was reported missing."""
    flat = _flat(out)
    expected_loaded = set()
    for path, leaf in flat.items():
        name = name_of(path)
        if name is None:
            continue
        expected_loaded.add(path)
        want = sd[name]
        if path.endswith("token_type_embeddings/embedding") and text_rows:
            want = np.repeat(want, text_rows, axis=0)
        _same(leaf, want.T if path.endswith("/kernel") else want, f"{path} <- {name}")
    assert set(report.loaded) == expected_loaded
    assert {m.split(" ")[0] for m in report.missing} == set(flat) - expected_loaded


# ---------------------------------------------------------------------------------------------
# LXMERT


@pytest.fixture(scope="module")
def lxmert_cfg():
    """Real sizes (BERT-base, 30522 tokens), fewer layers than LXMERT's 9 + 5 to stay small."""
    return config_lib.load_config(
        "configs/r2r_pretrain.py",
        [
            "model.text_layers=2",
            "model.topo_layers=2",
            "model.metric_layers=2",
            "model.pano_layers=1",
        ],
    )


@pytest.mark.slow  # 13 s on 2 cores: out of the default suite for CI's 10 minutes
def test_lxmert_real_keys(lxmert_cfg):
    cfg = lxmert_cfg
    sd = _state(
        "lxmert_keys.txt",
        0,
        {"module.cls.predictions.decoder.weight": "module.bert.embeddings.word_embeddings.weight"},
    )
    assert len(sd) == 473 and sum(math.prod(v.shape) for v in sd.values()) == 251_492_648
    with pytest.raises(DataError, match="missing"):  # no panorama encoder etc. in LXMERT
        convert.from_torch(sd, cfg, source="lxmert")
    init, _ = _zeros_like_shapes(cfg, None)
    out, report = convert.from_torch(sd, cfg, source="auto", init_params=_unflatten(init))
    assert report.source == "lxmert" and not report.mismatched
    n_text, n_x = 2, 2
    unused = {
        k
        for k in sd
        if re.match(
            r"module\.(bert\.encoder\.(r_layers|visn_fc)\.|bert\.pooler\.|cls\.seq_relationship\.|"
            r"obj_predict_head\.|answer_head\.)",
            k,
        )
    }
    unused |= {
        k
        for k in sd
        if (m := re.match(r"module\.bert\.encoder\.layer\.(\d+)\.", k)) and int(m[1]) >= n_text
    }
    unused |= {
        k
        for k in sd
        if (m := re.match(r"module\.bert\.encoder\.x_layers\.(\d+)\.", k)) and int(m[1]) >= n_x
    }
    assert len(unused) == 473 - 5 - 2 * 16 - 2 * 42 - 6  # embeddings, layers, MLM head (+ tied)
    # a cross-modal key feeds both map encoders, so an unused one is named once per copy
    assert {u.split(" (as ")[0] for u in report.unused} == unused
    x_unused = [k for k in unused if ".x_layers." in k]
    assert len(report.unused) == len(unused) + len(x_unused)
    for k in x_unused:
        for enc in ("global", "local"):
            assert (
                f"{k} (as {enc}_encoder.encoder.x_layers.{k.split('x_layers.')[1]})"
                in report.unused
            )
    mlm = {
        "transform": "module.cls.predictions.transform.dense",
        "ln": "module.cls.predictions.transform.LayerNorm",
        "bias": "module.cls.predictions.bias",
    }
    _check_filled(
        out,
        sd,
        lambda p: _bert_name(
            p,
            "module.bert.encoder.layer",
            "module.bert.encoder.x_layers",
            "module.bert.embeddings",
            mlm,
        ),
        report,
    )
    assert any("tied to the word embeddings" in n for n in report.notes)


# ---------------------------------------------------------------------------------------------
# XLM-R


@pytest.mark.slow  # 13 s on 2 cores: out of the default suite for CI's 10 minutes
def test_xlmr_base_real_keys():
    cfg = config_lib.load_config(
        "configs/rxr_pretrain.py",
        ["model.topo_layers=1", "model.metric_layers=1", "model.pano_layers=1"],
    )
    n_text = int(cfg.model.text_layers)
    assert n_text < 12
    sd = _state(
        "xlmr_base_keys.txt",
        1,
        {
            "lm_head.decoder.weight": "roberta.embeddings.word_embeddings.weight",
            "lm_head.decoder.bias": "lm_head.bias",
        },
    )
    assert len(sd) == 204
    # XLMRobertaModel's well-known size: 278,043,648 with its pooler (768 x 768 + 768)
    body = sum(math.prod(v.shape) for k, v in sd.items() if k.startswith("roberta."))
    assert body + 768 * 768 + 768 == 278_043_648
    init, _ = _zeros_like_shapes(cfg, None)
    out, report = convert.from_torch(sd, cfg, source="auto", init_params=_unflatten(init))
    assert report.source == "xlmr" and not report.mismatched
    unused = {
        k
        for k in sd
        if (m := re.match(r"roberta\.encoder\.layer\.(\d+)\.", k)) and int(m[1]) >= n_text
    }
    assert set(report.unused) == unused and len(unused) == (12 - n_text) * 16
    mlm = {"transform": "lm_head.dense", "ln": "lm_head.layer_norm", "bias": "lm_head.bias"}
    _check_filled(
        out,
        sd,
        lambda p: _bert_name(p, "roberta.encoder.layer", None, "roberta.embeddings", mlm),
        report,
        text_rows=int(cfg.model.type_vocab_size),
    )
    notes = " ".join(report.notes)
    assert "lm_head.decoder.bias" in notes and "tiled to 2 rows" in notes
    assert "text_position_offset" not in notes  # the rxr config already starts at 2


# ---------------------------------------------------------------------------------------------
# the official BEVBert R2R pre-training checkpoint


def test_official_bevbert_r2r_pretrain_real_keys():
    """Every key of the authors' checkpoint fills one of ours and nothing is left over."""
    cfg = config_lib.load_config("configs/r2r_pretrain.py", ["model.hsap_fusion_rule=reference"])
    sd = _state(
        "bevbert_r2r_pretrain_keys.txt",
        2,
        {"mlm_head.predictions.decoder.weight": "bert.embeddings.word_embeddings.weight"},
    )
    _, shapes = _zeros_like_shapes(cfg, None)
    # the same size our model-info reports, counted from the frozen list (decoder tied)
    n = sum(math.prod(v.shape) for k, v in sd.items() if k != "mlm_head.predictions.decoder.weight")
    assert n == trees.count_params(shapes)
    out, report = convert.from_torch(sd, cfg, source="auto")
    assert report.source == "bevbert" and report.ok, str(report)
    flat = _flat(out)
    mlm = {
        "transform": "mlm_head.predictions.transform.dense",
        "ln": "mlm_head.predictions.transform.LayerNorm",
        "bias": "mlm_head.predictions.bias",
    }
    for path, leaf in flat.items():  # text side and both cross-modal stacks, by the BERT names
        enc = {"topo": "global", "metric": "local"}.get(path.split("/")[0])
        name = _bert_name(
            path,
            "bert.lang_encoder.layer",
            enc and f"bert.{enc}_encoder.encoder.x_layers",
            "bert.embeddings",
            mlm,
        )
        if name is not None:
            _same(leaf, sd[name].T if path.endswith("/kernel") else sd[name], path)
    d = 768
    ip = sd["bert.img_embeddings.pano_encoder.layers.1.self_attn.in_proj_weight"]
    for k, part in enumerate(("query", "key", "value")):
        np.testing.assert_array_equal(
            flat[f"pano/layer_1/{part}/kernel"], ip[k * d : (k + 1) * d].T
        )
    np.testing.assert_array_equal(
        flat["pano/img_embed/dense/kernel"], sd["bert.img_embeddings.img_linear.weight"].T
    )
    np.testing.assert_array_equal(
        flat["topo/gasa/kernel"], sd["bert.global_encoder.sprel_linear.weight"].T
    )
    np.testing.assert_array_equal(
        flat["sap_fuse/dense/kernel"], sd["sap_fuse_linear.net.0.weight"].T
    )
    np.testing.assert_array_equal(
        flat["metric/pos_embed/dense/kernel"],
        sd["bert.local_encoder.bev_pos_embeddings.0.weight"].T,
    )
    theirs = sd["local_sem_head.net.3.bias"]  # their row 0 is misc, our last row
    np.testing.assert_array_equal(flat["msi_head/out/bias"], np.roll(theirs, -1))
