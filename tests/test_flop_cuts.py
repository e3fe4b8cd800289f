"""The model's FLOP cuts change no output that a head, loss or metric reads.

Each cut is checked against the uncut computation composed here from the model's own stages
(every cell through the metric encoder's last layer and the MSI head, every word through the
last language layer, then the rows picked), in eval mode and, for the
gradients, through a whole pre-training loss. The uncut FLOPs are larger (XLA's cost
analysis), so the cuts are real.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.models import bevbert as M
from bevbert_jax.models.heads import gather_cells
from bevbert_jax.models.layers import key_bias
from bevbert_jax.models.pano import gather_nodes
from bevbert_jax.pretrain.losses import reduce_loss, task_losses

TASKS = ("mlm", "hsap", "msi")
TOL = dict(rtol=2e-5, atol=2e-5)


@pytest.fixture(scope="module")
def tiny():
    cfg = config_lib.load_config("tiny")
    model = M.from_config(cfg, tasks=TASKS)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    batch = {k: jnp.asarray(v) for k, v in testing.dummy_batch(cfg, 4, 1, tasks=TASKS).items()}
    return dict(cfg=cfg, model=model, params=params, batch=batch)


def _uncut(mdl: M.BEVBert, batch, task):
    """The forward without any cut, from the model's stages (eval mode)."""
    txt = mdl.encode_text(batch["txt_ids"], batch["txt_mask"], True)
    tokens, _ = mdl.encode_pano(
        batch["pano_feats"], batch["pano_angles"], batch["pano_nav_types"], batch["pano_mask"]
    )
    nodes = gather_nodes(tokens, batch["node_view_idx"], batch["node_view_w"])
    if task == "hsap":
        return mdl.navigate(
            txt,
            batch["txt_mask"],
            nodes,
            batch["node_step_ids"],
            batch["node_loc_fts"],
            batch["node_mask"],
            batch["node_visited"],
            batch["node_dists"],
            batch["map_feats"],
            batch["map_nav"],
            batch["map_mask"],
            batch["map_start_loc_fts"],
            batch["node_cell"],
            all_cells=True,
        )
    if task == "msi":  # masked cells zeroed, every cell through the encoder and the head
        feats = jnp.where(batch["msi_cells"][..., None], 0.0, batch["map_feats"])
        cells, cell_mask = mdl._cell_tokens(
            feats, batch["map_nav"], batch["map_mask"], batch["map_start_loc_fts"], None, None
        )
        enc = mdl.metric(txt, key_bias(batch["txt_mask"]), cells, cell_mask, True)
        return {"msi_logits": mdl.msi_head(enc).reshape(batch["map_feats"].shape[:3] + (-1,))}
    assert task == "mlm"
    bias = key_bias(batch["txt_mask"])
    x = mdl.topo.embed(nodes, batch["node_step_ids"], batch["node_loc_fts"])
    words = mdl.topo.lang(txt, bias, x, batch["node_mask"], True)
    cells, cell_mask = mdl._cell_tokens(
        batch["map_feats"], batch["map_nav"], batch["map_mask"], batch["map_start_loc_fts"],
        None, None,
    )  # fmt: skip
    words = words + mdl.metric.lang(txt, bias, cells, cell_mask, True)  # every word [B, L, D]
    h = jnp.take_along_axis(words, batch["mlm_positions"][..., None], axis=1)
    return {"mlm_logits": mdl.mlm_head(h, mdl.text.embeddings.attend)}


def _apply_uncut(model, params, batch, task):
    return nn.apply(lambda mdl, b: _uncut(mdl, b, task), model)({"params": params}, batch)


def test_hsap_reads_the_same_scores_from_the_read_cells_only(tiny):
    model, params, b = tiny["model"], tiny["params"], tiny["batch"]
    cut = jax.jit(lambda p: model.apply({"params": p}, b, "hsap"))(params)
    ref = jax.jit(lambda p: _apply_uncut(model, p, b, "hsap"))(params)
    assert "cell_embeds" not in cut and ref["cell_embeds"].shape[1] == 49
    for k in ("global_logits", "local_logits", "fused_logits", "gate", "node_embeds"):
        np.testing.assert_allclose(np.asarray(cut[k]), np.asarray(ref[k]), err_msg=k, **TOL)
    local = np.asarray(b["node_cell"]) >= 0
    want, _ = gather_cells(ref["cell_embeds"], b["node_cell"])
    np.testing.assert_allclose(
        np.asarray(cut["node_cell_embeds"])[local], np.asarray(want)[local], **TOL
    )
    every = jax.jit(lambda p: model.apply({"params": p}, b, "hsap", all_cells=True))(params)
    np.testing.assert_allclose(np.asarray(every["cell_embeds"]), np.asarray(ref["cell_embeds"]))


def test_mlm_last_language_layer_on_the_masked_words_only(tiny):
    model, params, b = tiny["model"], tiny["params"], tiny["batch"]
    cut = jax.jit(lambda p: model.apply({"params": p}, b, "mlm"))(params)["mlm_logits"]
    ref = jax.jit(lambda p: _apply_uncut(model, p, b, "mlm"))(params)["mlm_logits"]
    np.testing.assert_allclose(np.asarray(cut), np.asarray(ref), rtol=1e-4, atol=1e-4)


def test_msi_scores_the_masked_cells_only(tiny):
    model, params, b = tiny["model"], tiny["params"], tiny["batch"]
    assert model.msi_slots == 24  # tiny: 7 x 7 cells, mask prob 0.15
    cut = jax.jit(lambda p: model.apply({"params": p}, b, "msi"))(params)["msi_logits"]
    ref = jax.jit(lambda p: _apply_uncut(model, p, b, "msi"))(params)["msi_logits"]
    scored = np.asarray(b["msi_cells"] & b["map_mask"])
    assert scored.sum() > 4
    np.testing.assert_allclose(np.asarray(cut)[scored], np.asarray(ref)[scored], **TOL)
    assert not np.any(np.asarray(cut)[~scored])


def test_msi_slots_by_hand_and_the_builders_cap():
    from bevbert_jax.batch import msi_slots
    from bevbert_jax.pretrain.tasks import choose_masked

    # 441 cells at 0.15: mean 66.15, sd sqrt(441 * 0.15 * 0.85) = 7.50, + 6 sd = 111.1 -> 112
    assert msi_slots(21, 0.15) == 112
    assert msi_slots(7, 0.15) == 24  # 7.35 + 6 * 2.50 = 22.3 -> 24
    assert msi_slots(3, 1.0) == 9 and msi_slots(21, 0.0) == 1
    valid = np.ones((21, 21), bool)
    rng = np.random.default_rng(0)
    assert choose_masked(valid, rng, 0.9, most=112).sum() == 112  # ~397 drawn, 112 kept
    kept = choose_masked(valid, np.random.default_rng(1), 0.15, most=112)
    free = choose_masked(valid, np.random.default_rng(1), 0.15)
    assert 0 < free.sum() <= 112 and np.array_equal(kept, free)  # below the cap: the same draw


# hsap and mlm: 34 + 27 s on 2 cores, slow-marked for CI's 10 minutes; msi stays in the default
@pytest.mark.parametrize(
    "task",
    [
        pytest.param("hsap", marks=pytest.mark.slow),
        pytest.param("mlm", marks=pytest.mark.slow),
        "msi",
    ],
)
def test_the_cut_losses_have_the_uncut_gradients(tiny, task):
    model, params, b = tiny["model"], tiny["params"], tiny["batch"]

    def loss(p, uncut):
        out = _apply_uncut(model, p, b, task) if uncut else model.apply({"params": p}, b, task)
        return reduce_loss(*task_losses(task, out, b))

    g_cut = jax.jit(jax.grad(lambda p: loss(p, False)))(params)
    g_ref = jax.jit(jax.grad(lambda p: loss(p, True)))(params)
    flat_cut, flat_ref = jax.tree.leaves(g_cut), jax.tree.leaves(g_ref)
    scale = max(float(jnp.max(jnp.abs(g))) for g in flat_ref)
    assert scale > 0
    for a, r in zip(flat_cut, flat_ref, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(r), rtol=1e-4, atol=1e-5 * scale)


def test_the_cuts_are_fewer_flops(tiny):
    model, params, b = tiny["model"], tiny["params"], tiny["batch"]
    for task in ("hsap", "mlm", "msi"):
        cut = jax.jit(lambda p, x, t=task: model.apply({"params": p}, x, t))
        ref = jax.jit(lambda p, x, t=task: _apply_uncut(model, p, x, t))
        f_cut = cut.lower(params, b).cost_analysis()["flops"]
        f_ref = ref.lower(params, b).cost_analysis()["flops"]
        assert f_cut < 0.97 * f_ref, (task, f_cut, f_ref)
