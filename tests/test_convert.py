"""PyTorch state dicts <-> our params: exact round trip, the authors' key names, reports."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import traverse_util

from bevbert_jax import convert
from bevbert_jax.config import load as config_lib
from bevbert_jax.convert import torch_io
from bevbert_jax.errors import DataError
from bevbert_jax.models import bevbert as M

TASKS = ("mlm", "hsap", "msi")


@pytest.fixture(scope="module")
def tiny():
    """The tiny model with the fusion rule the official weights were trained with."""
    cfg = config_lib.load_config("tiny", ["model.hsap_fusion_rule=reference"])
    model = M.from_config(cfg, tasks=TASKS)
    params = jax.device_get(jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(1)))
    return cfg, params


def _flat(p):
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(p).items()}


def _assert_same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert set(fa) == set(fb)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg="/".join(k))


def test_round_trip_is_exact_in_both_layouts(tiny):
    cfg, params = tiny
    for layout in ("pretrain", "finetune", "canonical"):
        sd = convert.to_torch(params, layout)
        back, report = convert.from_torch(sd, cfg, source="bevbert")
        assert report.ok, str(report)
        _assert_same(params, back)


def test_official_weights_are_refused_under_the_paper_fusion_rule(tiny):
    """The authors' HSAP heads were trained with their code's fusion, not paper Eq. 4."""
    _, params = tiny
    paper = config_lib.load_config("tiny", ["model.hsap_fusion_rule=paper"])
    sd = convert.to_torch(params, "pretrain")
    for source in ("bevbert", "auto"):
        with pytest.raises(DataError, match=r"--config\.model\.hsap_fusion_rule=reference"):
            convert.from_torch(sd, paper, source=source)
    # weights trained here under the paper rule say so, and then need the paper rule
    back, report = convert.from_torch(sd, paper, checkpoint_fusion_rule="paper")
    assert report.ok
    _assert_same(params, back)
    with pytest.raises(DataError, match=r"--config\.model\.hsap_fusion_rule=paper"):
        convert.from_torch(sd, tiny[0], checkpoint_fusion_rule="paper")
    with pytest.raises(ValueError, match="checkpoint_fusion_rule"):
        convert.from_torch(sd, paper, checkpoint_fusion_rule="eq4")


def test_fusion_rule_only_matters_when_the_checkpoint_fills_the_hsap_heads(tiny):
    _, params = tiny
    paper = config_lib.load_config("tiny", ["model.hsap_fusion_rule=paper"])
    sd = convert.to_torch(params, "pretrain")
    no_heads = {
        k: v
        for k, v in sd.items()
        if not k.startswith(("global_sap_head.", "local_sap_head.", "sap_fuse_linear."))
    }
    _, report = convert.from_torch(no_heads, paper, init_params=params)  # heads kept at init
    assert any(m.startswith("sap_fuse/") for m in report.missing)
    assert not any(p.startswith(("global_sap/", "local_sap/")) for p in report.loaded)


def test_msi_head_rows_follow_each_sides_label_order(tiny):
    """Their row j is mpcat40 class j (misc = 40 stored as 0); our row l is class l + 1."""
    cfg, params = tiny
    sd = convert.to_torch(params, "pretrain")
    sd["local_sem_head.net.3.bias"] = np.arange(40, dtype=np.float32)  # row j holds j
    back, report = convert.from_torch(sd, cfg, source="bevbert")
    bias = np.asarray(back["msi_head"]["out"]["bias"])
    assert bias[0] == 1.0 and bias[38] == 39.0  # wall (class 1), class 39
    assert bias[39] == 0.0  # misc: their row 0
    assert any("local_sem_head" in n for n in report.notes)
    kernel = np.asarray(params["msi_head"]["out"]["kernel"])  # ours [D, 40]
    theirs = convert.to_torch(params, "pretrain")["local_sem_head.net.3.weight"]  # [40, D]
    np.testing.assert_array_equal(theirs[0], kernel[:, 39])  # misc
    np.testing.assert_array_equal(theirs[1], kernel[:, 0])  # wall


def test_export_uses_the_authors_names_and_layouts(tiny):
    cfg, params = tiny
    d = 32
    sd = convert.to_torch(params, "pretrain")
    want = {  # names and shapes as in the reference's GlocalTextPathCMTPreTraining
        "bert.embeddings.word_embeddings.weight": (30522, d),
        "bert.embeddings.LayerNorm.weight": (d,),
        "bert.lang_encoder.layer.0.attention.self.query.weight": (d, d),
        "bert.lang_encoder.layer.0.attention.output.LayerNorm.bias": (d,),
        "bert.lang_encoder.layer.0.intermediate.dense.weight": (64, d),
        "bert.img_embeddings.img_linear.weight": (d, 16),
        "bert.img_embeddings.loc_linear.weight": (d, 4 + 3),
        "bert.img_embeddings.nav_type_embedding.weight": (3, d),
        "bert.img_embeddings.pano_encoder.layers.0.self_attn.in_proj_weight": (3 * d, d),
        "bert.img_embeddings.pano_encoder.layers.0.self_attn.out_proj.weight": (d, d),
        "bert.img_embeddings.pano_encoder.layers.0.linear1.weight": (64, d),
        "bert.img_embeddings.pano_encoder.norm.weight": (d,),
        "bert.global_encoder.gmap_pos_embeddings.0.weight": (d, 7),
        "bert.global_encoder.gmap_step_embeddings.weight": (16, d),
        "bert.global_encoder.sprel_linear.weight": (1, 1),
        "bert.global_encoder.encoder.x_layers.0.visual_attention.att.key.weight": (d, d),
        "bert.global_encoder.encoder.x_layers.0.visn_self_att.self.value.bias": (d,),
        "bert.global_encoder.encoder.x_layers.0.lang_output.LayerNorm.weight": (d,),
        "bert.local_encoder.bev_fts_embeddings.0.weight": (d, 16),
        "bert.local_encoder.bev_pos_embeddings.0.weight": (d, 3 + 7),
        "bert.local_encoder.nav_type_embedding.weight": (2, d),
        "bert.local_encoder.encoder.x_layers.0.visn_inter.dense.weight": (64, d),
        "global_sap_head.net.3.weight": (1, d),
        "sap_fuse_linear.net.0.weight": (d, 2 * d),
        "local_sem_head.net.3.weight": (40, d),
        "mlm_head.predictions.transform.dense.weight": (d, d),
        "mlm_head.predictions.bias": (30522,),
        "mlm_head.predictions.decoder.weight": (30522, d),
    }
    for name, shape in want.items():
        assert name in sd, name
        assert sd[name].shape == shape, (name, sd[name].shape)
    # linear layers are stored [out, in]; the packed in_proj holds q, k, v row blocks
    p = params["pano"]["layer_0"]
    ip = sd["bert.img_embeddings.pano_encoder.layers.0.self_attn.in_proj_weight"]
    np.testing.assert_array_equal(ip[d : 2 * d], np.asarray(p["key"]["kernel"]).T)
    np.testing.assert_array_equal(
        sd["bert.img_embeddings.img_linear.weight"],
        np.asarray(params["pano"]["img_embed"]["dense"]["kernel"]).T,
    )
    ft = convert.to_torch(params, "finetune")
    assert "vln_bert.global_sap_head.net.0.weight" in ft
    assert "vln_bert.lang_encoder.layer.0.output.dense.bias" in ft


def test_official_finetune_checkpoint_layout(tiny):
    """{'vln_bert': {'state_dict': {'module.vln_bert.*'}}, 'critic': ...} as the agent saves."""
    cfg, params = tiny
    sd = {f"module.{k}": v for k, v in convert.to_torch(params, "finetune").items()}
    nested = {
        "vln_bert": {"epoch": 3, "state_dict": sd, "optimizer": {}},
        "critic": {"state_dict": {"state2value.0.weight": np.zeros((512, 768))}},
    }
    notes: list[str] = []
    inner = torch_io.tensor_dict(nested, "ckpt.pt", notes)
    back, report = convert.from_torch(inner, cfg)
    assert report.source == "bevbert" and report.ok
    assert any("critic" in n for n in notes)
    _assert_same(params, back)


def test_a_finetune_model_reports_the_pretraining_extras_as_unused(tiny):
    cfg, params = tiny
    sd = convert.to_torch(params, "pretrain")
    back, report = convert.from_torch(sd, cfg, tasks=("hsap",))
    unused = set(report.unused)
    assert "bert.global_encoder.encoder.x_layers.0.lang_self_att.self.query.weight" in unused
    assert "local_sem_head.net.0.weight" in unused and "mlm_head.predictions.bias" in unused
    assert not report.missing and not report.mismatched
    assert "mlm_head" not in back and "lang_attn" not in back["topo"]["layer_0"]


def test_mis_shaped_and_unknown_keys_are_reported_by_name(tiny):
    cfg, params = tiny
    sd = convert.to_torch(params, "pretrain")
    sd["bert.local_encoder.bev_pos_embeddings.0.weight"] = np.zeros((32, 9), np.float32)
    sd["bert.some_new_module.weight"] = np.zeros(3, np.float32)
    with pytest.raises(DataError) as e:
        convert.from_torch(sd, cfg)
    msg = str(e.value)
    assert (
        "bert.local_encoder.bev_pos_embeddings.0.weight: checkpoint (32, 9) vs expected "
        "(32, 10)" in msg
    )
    assert "bert.some_new_module.weight" in msg
    out, report = convert.from_torch(sd, cfg, init_params=params, strict=False)
    assert len(report.mismatched) == 1 and report.unused == ["bert.some_new_module.weight"]
    del sd["bert.global_encoder.sprel_linear.bias"]
    with pytest.raises(
        DataError,
        match=r"topo/gasa/bias \(PyTorch name "
        r"global_encoder.sprel_linear.bias\)",
    ):
        convert.from_torch(sd, cfg, init_params=None)


def test_xlmr_position_offset_is_noted(tiny):
    """XLM-R's positions start at 2; a config counting from 0 is told so (names and shapes of
    the real checkpoint: test_convert_real_keys.py)."""
    cfg, params = tiny
    word = params["text"]["embeddings"]["word_embeddings"]["embedding"]
    sd = {"roberta.embeddings.word_embeddings.weight": np.asarray(word)}
    out, report = convert.from_torch(sd, cfg, source="xlmr", init_params=params)
    assert report.loaded == ["text/embeddings/word_embeddings/embedding"]
    assert any("text_position_offset=0" in n for n in report.notes)  # tiny config uses 0


def test_unreadable_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="not found"):
        convert.load_torch_file(tmp_path / "nope.pth")


@pytest.mark.torch
def test_load_torch_file_reads_a_saved_state_dict(tiny, tmp_path):
    torch = pytest.importorskip("torch")
    cfg, params = tiny
    sd = {
        k: torch.from_numpy(np.array(v))  # a writable copy
        for k, v in convert.to_torch(params, "pretrain").items()
    }
    path = tmp_path / "model_step_1.pt"
    torch.save(sd, path)
    loaded, _ = convert.load_torch_file(path)
    back, report = convert.from_torch(loaded, cfg)
    assert report.ok
    _assert_same(params, back)
