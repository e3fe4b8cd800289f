"""Model switches that shipped configs can select, each checked against an independent answer:
fixed fusion, masking unobserved cells, REVERIE objects through the view projection, XLM-R
position ids, remat under dropout (tiny config)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.models import bevbert as M
from bevbert_jax.models import layers

TASKS = ("mlm", "hsap", "msi")
NEG = layers.NEG_INF / 2


@pytest.fixture(scope="module")
def tiny():
    cfg = config_lib.load_config("tiny")
    model = M.from_config(cfg, tasks=TASKS)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    batch = testing.dummy_batch(cfg, 3, 0, tasks=TASKS)
    return dict(cfg=cfg, model=model, params=params, batch=batch)


def _apply(model, task, **kw):
    return jax.jit(lambda p, b: model.apply({"params": p}, b, task, **kw))


# ---- model.fusion = "fixed" -----------------------------------------------------------------


@pytest.mark.parametrize("rule", ["paper", "reference"])
def test_fixed_fusion_is_the_half_half_mix_of_the_dynamic_models_scores(tiny, rule):
    cfg = config_lib.load_config("tiny", {"model.fusion": "fixed", "model.hsap_fusion_rule": rule})
    fixed = M.from_config(cfg, tasks=TASKS)
    assert "sap_fuse" not in M.param_shapes(fixed, cfg)  # no gate network to learn
    p = {k: v for k, v in tiny["params"].items() if k != "sap_fuse"}
    b = tiny["batch"]
    out = jax.device_get(_apply(fixed, "hsap")(p, b))
    np.testing.assert_array_equal(out["gate"], 0.5)
    # the raw scores s^G, s^M come from the dynamic (paper-rule) model: the gate does not
    # touch them, so they are an independent source for the hand-made fusion below
    dyn = jax.device_get(_apply(tiny["model"], "hsap")(tiny["params"], b))
    choosable = b["node_mask"] & ~b["node_visited"]
    local = b["node_cell"] >= 0
    sg = dyn["global_logits"]
    sm = dyn["local_logits"]
    assert choosable.sum() > 3 and (choosable & local).sum() >= 3 and (choosable & ~local).any()
    if rule == "paper":
        want = np.where(local, 0.5 * sg + 0.5 * sm, sg)
    else:  # delta s^G everywhere; local nodes add (1 - delta) s^M, others the visited back-off
        back = np.sum(
            np.where(local & b["node_visited"] & b["node_mask"], 0.5 * sm, 0.0), 1, keepdims=True
        )
        assert np.any(back != 0)  # the back-off term is exercised
        want = 0.5 * sg + np.where(local, 0.5 * sm, back)
    np.testing.assert_allclose(
        out["fused_logits"][choosable], want[choosable], rtol=1e-5, atol=1e-6
    )
    assert np.all(out["fused_logits"][~choosable] < NEG)


# ---- model.mask_unobserved_cells ---------------------------------------------------------------


def test_unobserved_cells_get_no_attention(tiny):
    b, p = tiny["batch"], tiny["params"]
    hidden = ~b["map_mask"] & ~b["map_nav"]  # unobserved, not a candidate or the centre
    assert hidden.sum(axis=(1, 2)).min() > 3
    pert = dict(b)
    noise = np.random.default_rng(0).normal(0, 5, b["map_feats"].shape).astype(np.float32)
    pert["map_feats"] = np.where(hidden[..., None], noise, b["map_feats"]).astype(np.float32)
    seen = ~hidden.reshape(len(hidden), -1)
    masked = tiny["model"].clone(mask_unobserved_cells=True)
    for task in TASKS:
        f = _apply(masked, task, all_cells=True) if task == "hsap" else _apply(masked, task)
        ref, out = jax.device_get(f(p, b)), jax.device_get(f(p, pert))
        if task == "hsap":
            for k in ("fused_logits", "global_logits", "local_logits", "gate"):
                np.testing.assert_allclose(out[k], ref[k], rtol=1e-5, atol=1e-5, err_msg=k)
            np.testing.assert_allclose(
                out["cell_embeds"][seen], ref["cell_embeds"][seen], rtol=1e-5, atol=1e-5
            )
            # the changed cells' own embeddings do change: their features were read
            assert not np.allclose(out["cell_embeds"][~seen], ref["cell_embeds"][~seen])
        elif task == "msi":
            keep = ~hidden
            np.testing.assert_allclose(
                out["msi_logits"][keep], ref["msi_logits"][keep], rtol=1e-5, atol=1e-5
            )
        else:
            np.testing.assert_allclose(out["mlm_logits"], ref["mlm_logits"], rtol=1e-5, atol=1e-5)
    # the default (the reference: every cell is a key) does see them
    f = _apply(tiny["model"], "hsap", all_cells=True)
    a, c = jax.device_get(f(p, b)), jax.device_get(f(p, pert))
    assert not np.allclose(a["cell_embeds"][seen], c["cell_embeds"][seen], atol=1e-4)
    # and the mask does change the visible cells' encoding of the unchanged batch
    m = jax.device_get(_apply(masked, "hsap", all_cells=True)(p, b))
    assert not np.allclose(m["cell_embeds"][seen], a["cell_embeds"][seen], atol=1e-4)


# ---- REVERIE: objects through the view projection (obj_feat_dim == view_feat_dim) -----------


@pytest.mark.slow  # about 25 s on 2 cores
def test_objects_of_view_dimension_share_the_view_projection():
    tasks = ("mrc", "hsap", "og")
    cfg = config_lib.load_config("tiny", {"model.obj_feat_dim": 16, "model.obj_prob_size": 5})
    assert cfg.model.obj_feat_dim == cfg.model.view_feat_dim  # as in configs/reverie_*.py
    model = M.from_config(cfg, tasks=tasks)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    assert "obj_embed" not in params["pano"]
    b = testing.dummy_batch(cfg, 2, 1, tasks=tasks)
    v = b["pano_feats"].shape[2]
    # object 0 of step 0 gets exactly view 0's inputs (feature, direction, box [1, 1, 1]),
    # and the object row of the type table is made equal to that view's row: with one shared
    # projection, the two tokens are identical inputs to a permutation-equivariant encoder
    b["obj_mask"][:, 0, 0] = True
    b["obj_feats"][:, 0, 0] = b["pano_feats"][:, 0, 0]
    b["obj_angles"][:, 0, 0] = b["pano_angles"][:, 0, 0]
    b["obj_boxes"][:, 0, 0] = 1.0
    p = jax.tree_util.tree_map(np.asarray, params)
    table = p["pano"]["nav_type_embeddings"]["embedding"].copy()
    for i in range(2):
        nav = b["pano_nav_types"][i, 0, 0]
        table[2] = table[nav]
        pi = {**p, "pano": {**p["pano"], "nav_type_embeddings": {"embedding": table}}}
        tokens, _ = jax.jit(
            lambda q, x: model.apply(
                {"params": q},
                x["pano_feats"],
                x["pano_angles"],
                x["pano_nav_types"],
                x["pano_mask"],
                x["obj_feats"],
                x["obj_angles"],
                x["obj_boxes"],
                x["obj_mask"],
                method=M.BEVBert.encode_pano,
            )
        )(pi, b)
        tokens = np.asarray(tokens)
        np.testing.assert_allclose(tokens[i, 0, v], tokens[i, 0, 0], rtol=1e-5, atol=1e-5)
        assert not np.allclose(tokens[i, 0, v + 1], tokens[i, 0, 0], atol=1e-3)
    # the task forwards run on this path; MRC hides the masked current objects' features
    out = {t: jax.device_get(_apply(model, t)(params, b)) for t in tasks}
    cur = b["node_step_ids"].max(1) - 1
    cur_mask = b["obj_mask"][np.arange(2), cur]
    assert np.all(out["og"]["og_logits"][~cur_mask] < NEG)
    assert np.all(out["og"]["og_logits"][cur_mask] > -1e3)
    # MRC: a masked current object's features are hidden (its logits come from context only)
    rng = np.random.default_rng(2)
    for i in range(2):
        b["obj_mask"][i, cur[i], :2] = True
        b["obj_feats"][i, cur[i], :2] = rng.standard_normal((2, 16))
    real = b["obj_mask"][np.arange(2), cur]
    b["mrc_mask"] = np.zeros_like(real)
    b["mrc_mask"][:, 0] = True
    pert = {k: v.copy() for k, v in b.items()}
    pert["obj_feats"][np.arange(2), cur, 0] += 3.0
    f = _apply(model, "mrc")
    np.testing.assert_allclose(
        np.asarray(f(params, pert)["mrc_logits"])[real],
        np.asarray(f(params, b)["mrc_logits"])[real],
        rtol=1e-5,
        atol=1e-5,
    )
    b["mrc_mask"][:] = False  # unmasked, the same change is seen
    pert["mrc_mask"][:] = False
    assert not np.allclose(
        np.asarray(f(params, pert)["mrc_logits"])[real],
        np.asarray(f(params, b)["mrc_logits"])[real],
        atol=1e-4,
    )


# ---- model.text_position_offset (XLM-R / RoBERTa position ids start at 2) -------------------


def test_text_position_offset_reads_the_table_from_row_offset(tiny):
    cfg = config_lib.load_config("tiny", {"model.text_position_offset": 2})
    shifted = M.from_config(cfg, tasks=TASKS)
    p, b = tiny["params"], tiny["batch"]
    # offset 2 with table P == offset 0 with the table moved up two rows (P'[i] = P[i + 2])
    table = np.asarray(p["text"]["embeddings"]["position_embeddings"]["embedding"])
    moved = jax.tree_util.tree_map(lambda a: a, p)
    moved["text"]["embeddings"]["position_embeddings"]["embedding"] = jnp.asarray(
        np.roll(table, -2, axis=0)
    )
    enc = lambda m, q: jax.jit(
        lambda q, x: m.apply(
            {"params": q}, x["txt_ids"], x["txt_mask"], method=M.BEVBert.encode_text
        )
    )(q, b)
    np.testing.assert_allclose(enc(shifted, p), enc(tiny["model"], moved), rtol=1e-5, atol=1e-5)
    assert not np.allclose(enc(shifted, p), enc(tiny["model"], p), atol=1e-3)
    got = _apply(shifted, "mlm")(p, b)["mlm_logits"]
    want = _apply(tiny["model"], "mlm")(moved, b)["mlm_logits"]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


# ---- remat under dropout ------------------------------------------------------------------------


@pytest.mark.slow
def test_full_model_remat_with_dropout_gives_the_same_outputs_and_gradients():
    """Every encoder rematerialised, dropout live: the same rng gives the same masks, outputs
    and gradients (HSAP and MLM in one loss, so the language sides are covered too). Slow only
    for its compiles (~40 s on two cores); test_model.py checks each remat'ed stack alone."""
    cfg = config_lib.load_config("tiny", {"model.vocab_size": 300})  # small MLM decoder
    drop = dict(dropout=0.3, attention_dropout=0.2, feat_dropout=0.2)
    plain = M.from_config(cfg, tasks=TASKS).clone(**drop)
    remat = plain.clone(remat=True)
    p = jax.jit(lambda k: M.init_params(plain, cfg, k))(jax.random.key(0))
    b = testing.dummy_batch(cfg, 2, 0, tasks=TASKS)

    def outputs(model, q, k, deterministic=False):
        k1, k2 = jax.random.split(k)
        rng = lambda key: None if deterministic else {"dropout": key}
        h = model.apply({"params": q}, b, "hsap", deterministic, rngs=rng(k1))["fused_logits"]
        m = model.apply({"params": q}, b, "mlm", deterministic, rngs=rng(k2))["mlm_logits"]
        return jnp.where(h > NEG, h, 0.0), m

    def value_and_grad(model):
        def loss(q, k):
            h, m = outputs(model, q, k)
            return jnp.sum(jnp.sin(3.0 * h)) + jnp.sum(jnp.sin(3.0 * m)), (h, m)

        return jax.jit(jax.value_and_grad(loss, has_aux=True))(p, jax.random.key(11))

    (l0, o0), g0 = value_and_grad(plain)
    (l1, o1), g1 = value_and_grad(remat)
    chex.assert_trees_all_close(o1, o0, rtol=1e-5, atol=1e-5)
    chex.assert_trees_all_close(g1, g0, rtol=1e-4, atol=1e-5)
    # dropout was live: eval mode gives other outputs; the gradients reach every encoder
    ev = jax.jit(lambda q: outputs(plain, q, jax.random.key(0), True))(p)
    assert not np.allclose(ev[0], o0[0], atol=1e-3) and not np.allclose(ev[1], o0[1], atol=1e-3)
    for part in ("text", "pano", "topo", "metric"):
        assert sum(float(jnp.abs(x).sum()) for x in jax.tree_util.tree_leaves(g0[part])) > 0
