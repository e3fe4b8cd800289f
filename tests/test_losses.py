"""Pre-training losses against numpy by hand, and on the real tiny model's outputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.models import bevbert as M
from bevbert_jax.models.layers import NEG_INF
from bevbert_jax.pretrain.losses import reduce_loss, task_losses

RNG = np.random.default_rng(0)


def np_ce(logits, t):
    """-log softmax(logits)[t] for one row, written out."""
    logits = np.asarray(logits, np.float64)
    m = logits.max()
    return float(m + np.log(np.sum(np.exp(logits - m))) - logits[t])


def np_bce(x, z):
    s = 1.0 / (1.0 + np.exp(-np.float64(x)))
    return float(-(z * np.log(s) + (1.0 - z) * np.log(1.0 - s)))


def np_kl(p, logits):
    q = np.exp(logits - logits.max())
    q = q / q.sum()
    return float(sum(pi * np.log(pi / qi) for pi, qi in zip(p, q) if pi > 0))


def run(task, out, batch):
    out = {k: jnp.asarray(v) for k, v in out.items()}
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    values, weights = jax.jit(task_losses, static_argnums=0)(task, out, batch)
    assert values.shape == weights.shape
    assert values.dtype == weights.dtype == jnp.float32
    return np.asarray(values), np.asarray(weights)


# ---- each task by hand ------------------------------------------------------------------------


def test_mlm_by_hand():
    b, p, v = 2, 3, 5
    logits = RNG.standard_normal((b, p, v)).astype(np.float32) * 2
    labels = np.array([[1, 4, 0], [3, 0, 0]], np.int32)
    w = np.array([[1, 1, 0], [1, 0, 0]], np.float32)  # padding has weight 0
    values, weights = run("mlm", {"mlm_logits": logits}, {"mlm_labels": labels, "mlm_weights": w})
    assert values.shape == (b, p)
    np.testing.assert_array_equal(weights, w)
    for i in range(b):
        for j in range(p):
            np.testing.assert_allclose(values[i, j], np_ce(logits[i, j], labels[i, j]), rtol=1e-5)
    want = (np_ce(logits[0, 0], 1) + np_ce(logits[0, 1], 4) + np_ce(logits[1, 0], 3)) / 3
    np.testing.assert_allclose(float(reduce_loss(values, weights)), want, rtol=1e-5)


def _hsap_case():
    n = 5
    g = RNG.standard_normal((4, n)).astype(np.float32)
    loc = RNG.standard_normal((4, n)).astype(np.float32)
    f = RNG.standard_normal((4, n)).astype(np.float32)
    g[:, 1] = NEG_INF  # a visited node
    loc[:, 3:] = NEG_INF  # nodes outside the local action space
    f[:, 1] = NEG_INF
    out = {
        "global_logits": g,
        "local_logits": loc,
        "fused_logits": f,
        "node_embeds": np.zeros((4, n, 2), np.float32),
        "node_cell_embeds": np.zeros((4, 9, 2), np.float32),
    }
    batch = {
        "hsap_target": np.array([4, -1, 0, -1], np.int32),
        "hsap_local_target": np.array([2, 2, 0, -1], np.int32),
    }
    return out, batch


def test_hsap_sums_global_local_fused_per_sample():
    out, batch = _hsap_case()
    g, loc, f = out["global_logits"], out["local_logits"], out["fused_logits"]
    values, weights = run("hsap", out, batch)
    assert values.shape == (4,)
    want = [
        np_ce(g[0], 4) + np_ce(loc[0], 2) + np_ce(f[0], 4),
        np_ce(loc[1], 2),  # no global target: only the local term (reference ignore_index)
        np_ce(g[2], 0) + np_ce(loc[2], 0) + np_ce(f[2], 0),
        0.0,
    ]  # no target at all
    np.testing.assert_allclose(values, want, rtol=1e-5)
    np.testing.assert_array_equal(weights, [1, 1, 1, 0])
    np.testing.assert_allclose(float(reduce_loss(values, weights)), sum(want) / 3, rtol=1e-5)
    # the aliases of the model's registry give the same
    for alias in ("sap", "nav"):
        v2, w2 = run(alias, out, batch)
        np.testing.assert_array_equal(v2, values)
        np.testing.assert_array_equal(w2, weights)


def test_hsap_map_variants_drop_the_missing_branch():
    out, batch = _hsap_case()
    g, loc, f = out["global_logits"], out["local_logits"], out["fused_logits"]
    topo = {k: v for k, v in out.items() if k != "node_cell_embeds"}
    values, weights = run("hsap", topo, batch)
    np.testing.assert_allclose(values[0], np_ce(g[0], 4) + np_ce(f[0], 4), rtol=1e-5)
    np.testing.assert_array_equal(weights, [1, 0, 1, 0])  # sample 1 had only a local target
    metric = {k: v for k, v in out.items() if k != "node_embeds"}
    values, weights = run("hsap", metric, batch)
    np.testing.assert_allclose(
        values[:3], [np_ce(loc[i], t) + np_ce(f[i], t) for i, t in enumerate([2, 2, 0])], rtol=1e-5
    )
    np.testing.assert_array_equal(weights, [1, 1, 1, 0])


def test_msi_by_hand():
    b, s, c = 2, 3, 4
    x = RNG.standard_normal((b, s, s, c)).astype(np.float32) * 3
    z = (RNG.random((b, s, s, c)) < 0.4).astype(np.float32)
    cells = np.zeros((b, s, s), bool)
    cells[0, 0, 0] = cells[0, 1, 2] = cells[1, 2, 2] = cells[1, 0, 1] = True
    seen = np.ones((b, s, s), bool)
    seen[1, 0, 1] = False  # masked but unobserved: no loss
    values, weights = run(
        "msi", {"msi_logits": x}, {"msi_labels": z, "msi_cells": cells, "map_mask": seen}
    )
    assert values.shape == (b, s, s, c)
    for idx in np.ndindex(b, s, s, c):
        np.testing.assert_allclose(values[idx], np_bce(x[idx], z[idx]), rtol=1e-5, atol=1e-6)
    want_w = np.broadcast_to((cells & seen)[..., None], (b, s, s, c)).astype(np.float32)
    np.testing.assert_array_equal(weights, want_w)
    picked = [
        np_bce(x[i + (k,)], z[i + (k,)])
        for i in [(0, 0, 0), (0, 1, 2), (1, 2, 2)]
        for k in range(c)
    ]
    np.testing.assert_allclose(float(reduce_loss(values, weights)), np.mean(picked), rtol=1e-5)


def test_msi_large_logits_stay_finite():
    x = np.array([[[[80.0, -80.0]]]], np.float32)
    z = np.array([[[[0.0, 1.0]]]], np.float32)
    values, _ = run(
        "masksem",
        {"msi_logits": x},
        {
            "msi_labels": z,
            "msi_cells": np.ones((1, 1, 1), bool),
            "map_mask": np.ones((1, 1, 1), bool),
        },
    )
    np.testing.assert_allclose(values, [[[[80.0, 80.0]]]], rtol=1e-5)


def test_mrc_kl_by_hand():
    b, o, c = 2, 3, 4
    logits = RNG.standard_normal((b, o, c)).astype(np.float32)
    p = RNG.random((b, o, c)).astype(np.float32)
    p[0, 1, 2] = 0.0  # a zero target probability contributes 0 (0 log 0)
    p = p / p.sum(-1, keepdims=True)
    p[1, 2] = 0.0  # a padded object: no target distribution
    mask = np.array([[True, True, False], [False, True, False]])
    values, weights = run("mrc", {"mrc_logits": logits}, {"mrc_probs": p, "mrc_mask": mask})
    assert values.shape == (b, o)
    for i, j in np.ndindex(b, o):
        np.testing.assert_allclose(values[i, j], np_kl(p[i, j], logits[i, j]), rtol=1e-5, atol=1e-6)
    assert values[1, 2] == 0.0
    np.testing.assert_array_equal(weights, mask.astype(np.float32))
    want = (
        np_kl(p[0, 0], logits[0, 0]) + np_kl(p[0, 1], logits[0, 1]) + np_kl(p[1, 1], logits[1, 1])
    ) / 3
    np.testing.assert_allclose(float(reduce_loss(values, weights)), want, rtol=1e-5)


def test_og_by_hand():
    logits = RNG.standard_normal((3, 4)).astype(np.float32)
    logits[0, 3] = logits[1, 2:] = NEG_INF  # padded objects
    tgt = np.array([2, 1, -1], np.int32)
    values, weights = run("og", {"og_logits": logits}, {"og_target": tgt})
    np.testing.assert_allclose(values, [np_ce(logits[0], 2), np_ce(logits[1], 1), 0.0], rtol=1e-5)
    np.testing.assert_array_equal(weights, [1, 1, 0])


def test_all_weights_zero_gives_zero_not_nan():
    out, batch = _hsap_case()
    batch = {k: np.full_like(v, -1) for k, v in batch.items()}
    values, weights = run("hsap", out, batch)
    assert weights.sum() == 0
    assert float(reduce_loss(values, weights)) == 0.0
    # a weight-0 element is excluded even when its value is not finite
    v = jnp.array([np.nan, np.inf, 2.0])
    assert float(reduce_loss(v, jnp.zeros(3))) == 0.0
    np.testing.assert_allclose(float(reduce_loss(v, jnp.array([0.0, 0.0, 1.0]))), 2.0)
    g = jax.grad(lambda x: reduce_loss(x, jnp.zeros(3)))(jnp.ones(3))
    assert np.all(np.asarray(g) == 0)


def test_bf16_logits_are_computed_in_float32():
    logits = RNG.standard_normal((2, 3, 50)).astype(np.float32) * 4
    labels = np.array([[1, 2, 3], [4, 5, 6]], np.int32)
    batch = {"mlm_labels": labels, "mlm_weights": np.ones((2, 3), np.float32)}
    v32, _ = run("mlm", {"mlm_logits": logits}, batch)
    v16, _ = run("mlm", {"mlm_logits": jnp.asarray(logits).astype(jnp.bfloat16)}, batch)
    assert v16.dtype == np.float32
    np.testing.assert_allclose(v16, v32, rtol=0.02, atol=0.05)


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="unknown task"):
        task_losses("nope", {}, {})


# ---- on the real tiny model ---------------------------------------------------------------------

HEADS = {
    "mlm": "mlm_head",
    "hsap": "local_sap",
    "msi": "msi_head",
    "mrc": "mrc_head",
    "og": "og_head",
}


def _model_case(tasks, overrides=None, batch_size=3):
    cfg = config_lib.load_config("tiny", overrides or {})
    model = M.from_config(cfg, tasks=tasks)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    batch = testing.dummy_batch(cfg, batch_size, 1, tasks=tasks)
    return cfg, model, params, batch


# ~60 s on 2 cores. By default the tiny model's task losses are checked elsewhere:
# test_pretrain_step (MLM, HSAP and MSI train, their losses fall), test_kernels (their
# gradients, two ways), test_pretrain_tasks (the MRC and OG losses on object examples; their
# gradients only here)
@pytest.mark.slow
@pytest.mark.parametrize("case", ["r2r", "reverie"])
def test_task_losses_on_the_tiny_model_forward_and_gradients(case):
    if case == "r2r":
        tasks = ("mlm", "hsap", "msi")
        cfg, model, params, batch = _model_case(tasks)
    else:
        tasks = ("mrc", "og")
        cfg, model, params, batch = _model_case(
            ("mrc", "hsap", "og"), {"model.obj_feat_dim": 8, "model.obj_prob_size": 5}, 4
        )
        cur = batch["node_step_ids"].max(1) - 1
        batch["mrc_mask"] = batch["obj_mask"][np.arange(4), cur]  # every current object
    b, s, c = batch["txt_ids"].shape[0], cfg.maps.map_scale, cfg.model.num_sem_classes
    shapes = {
        "mlm": (b, cfg.model.max_mlm_predictions),
        "hsap": (b,),
        "msi": (b, s, s, c),
        "mrc": (b, cfg.model.max_objects),
        "og": (b,),
    }
    x = {k: jnp.asarray(v) for k, v in batch.items()}
    for task in tasks:

        def loss(p, task=task):
            out = model.apply({"params": p}, x, task)
            values, weights = task_losses(task, out, x)
            return reduce_loss(values, weights), (values, weights)

        (value, (values, weights)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
        assert values.shape == weights.shape == shapes[task], task
        assert np.all(np.isfinite(values)) and float(np.sum(weights)) > 0, task
        assert np.isfinite(float(value)) and float(value) > 0, task
        leaves = jax.tree_util.tree_leaves(grads)
        assert all(np.all(np.isfinite(g)) for g in leaves), task
        head = jax.tree_util.tree_leaves(grads[HEADS[task]])
        assert sum(float(jnp.sum(jnp.abs(g))) for g in head) > 0, task
        text = jax.tree_util.tree_leaves(grads["text"])
        assert sum(float(jnp.sum(jnp.abs(g))) for g in text) > 0, task
