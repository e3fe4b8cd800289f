"""BEVBert model behaviour on hand-checkable cases (tiny config); full-size shapes by eval_shape."""

from __future__ import annotations

import math

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import batch as batch_lib
from bevbert_jax import testing, trees
from bevbert_jax.config import load as config_lib
from bevbert_jax.config import names as registry
from bevbert_jax.models import bevbert as M
from bevbert_jax.models import cpu_ops, heads, layers, metric_encoder, ops, pano, text, topo_encoder

TASKS = ("mlm", "hsap", "msi")


@pytest.fixture(scope="module")
def tiny():
    """One tiny model, its params and jitted forwards shared by every test here."""
    cfg = config_lib.load_config("tiny")
    model = M.from_config(cfg, tasks=TASKS)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    fwd = {t: jax.jit(lambda p, b, t=t: model.apply({"params": p}, b, t)) for t in TASKS}
    batch = testing.dummy_batch(cfg, 3, 0, tasks=TASKS)
    return dict(cfg=cfg, model=model, params=params, fwd=fwd, batch=batch)


# ---- the batch layout ---------------------------------------------------------------------


def test_batch_spec_and_dummy_batch_agree(tiny):
    cfg, b = tiny["cfg"], tiny["batch"]
    spec = batch_lib.batch_spec(cfg, tasks=TASKS)
    assert set(spec) == set(b)
    for k, s in spec.items():
        assert b[k].shape == (3,) + s.shape and b[k].dtype == s.dtype, k
    # every field documented; masks consistent
    assert all(len(batch_lib.FIELD_BY_NAME[k].doc) > 20 for k in spec)
    w = b["node_view_w"]
    real = b["node_mask"] & (np.arange(w.shape[1]) > 0)
    np.testing.assert_allclose(w.sum(-1)[real], 1.0, rtol=1e-6)
    assert np.all(w[:, 0] == 0)  # stop node: all-zero weights
    assert np.all(b["node_cell"][:, 0] == (7 * 7 - 1) // 2)  # stop -> centre cell
    assert not np.any(b["node_visited"][:, 0])


def test_location_feature_stop_and_values():
    f = batch_lib.location_feature(0.0, 0.0, 0.0, 0.0, 0)
    np.testing.assert_allclose(f, [0, 1, 0, 1, 0, 0, 0])
    f = batch_lib.location_feature(math.pi / 2, 0.0, 3.0, 6.0, 2)
    np.testing.assert_allclose(f, [1, 0, 0, 1, 0.1, 0.2, 0.2], atol=1e-6)


# ---- masks ----------------------------------------------------------------------------------


def test_padded_tokens_change_nothing(tiny):
    b, fwd, p = tiny["batch"], tiny["fwd"], tiny["params"]
    rng = np.random.default_rng(5)
    pert = {k: v.copy() for k, v in b.items()}
    pad_txt = ~b["txt_mask"]
    pert["txt_ids"][pad_txt] = rng.integers(1, 999, pad_txt.sum())
    pad_v = ~b["pano_mask"]
    pert["pano_feats"][pad_v] = rng.standard_normal((pad_v.sum(), b["pano_feats"].shape[-1]))
    pert["pano_angles"][pad_v] = rng.standard_normal((pad_v.sum(), b["pano_angles"].shape[-1]))
    pad_n = ~b["node_mask"]
    pert["node_loc_fts"][pad_n] = rng.standard_normal((pad_n.sum(), 7))
    pert["node_step_ids"][pad_n] = 3
    pert["node_dists"] += rng.uniform(0, 9, b["node_dists"].shape) * pad_n[:, None, :]
    ref, out = fwd["hsap"](p, b), fwd["hsap"](p, pert)
    real = b["node_mask"]
    for k in ("fused_logits", "global_logits", "local_logits"):
        np.testing.assert_allclose(
            np.asarray(out[k])[real], np.asarray(ref[k])[real], rtol=1e-5, atol=1e-5
        )
    np.testing.assert_allclose(out["gate"], ref["gate"], rtol=1e-5)
    np.testing.assert_allclose(
        fwd["mlm"](p, pert)["mlm_logits"], fwd["mlm"](p, b)["mlm_logits"], rtol=1e-4, atol=1e-4
    )


def test_gasa_bias_changes_attention_as_the_formula_says():
    """softmax(q k / sqrt(d) + w d_ij / 30 + b) over unmasked keys, against numpy by hand."""
    rng = np.random.default_rng(0)
    n, d = 4, 8
    q = rng.standard_normal((1, n, d)).astype(np.float32)
    k = rng.standard_normal((1, n, d)).astype(np.float32)
    v = rng.standard_normal((1, n, d)).astype(np.float32)
    dists = np.array([[0, 0, 0, 0], [0, 0, 3, 9], [0, 3, 0, 6], [0, 9, 6, 0]], np.float32)[None]
    mask = np.array([[True, True, True, False]])
    w, b = -2.5, 0.7
    bias = topo_encoder.gasa_bias(jnp.asarray(dists), jnp.asarray(mask), lambda x: w * x + b, 30.0)
    out = ops.attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), bias, 1, 0.0, True, None)
    logits = q[0] @ k[0].T / math.sqrt(d) + w * dists[0] / 30.0 + b
    logits[:, ~mask[0]] = -np.inf
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(out)[0], probs @ v[0], rtol=1e-5, atol=1e-6)
    # without GASA the same attention differs (the bias matters)
    plain = ops.attention(
        jnp.asarray(q),
        jnp.asarray(k),
        jnp.asarray(v),
        topo_encoder.gasa_bias(jnp.asarray(dists), jnp.asarray(mask)),
        1,
        0.0,
        True,
        None,
    )
    assert not np.allclose(np.asarray(plain), np.asarray(out), atol=1e-3)


def test_topo_encoder_uses_its_gasa_params(tiny):
    model, p, b = tiny["model"], tiny["params"], tiny["batch"]
    enc = topo_encoder.TopoEncoder(model.hidden, model.num_heads, model.intermediate, 1)
    g = {"gasa": {"kernel": jnp.array([[-3.0]]), "bias": jnp.array([0.5])}}
    bias = enc.apply(
        {"params": {**p["topo"], **g}},
        jnp.asarray(b["node_mask"]),
        jnp.asarray(b["node_dists"]),
        method=enc.self_bias,
    )
    m = b["node_mask"]
    want = -3.0 * b["node_dists"] / 30.0 + 0.5
    got = np.asarray(bias)[:, 0]
    keys = np.broadcast_to(m[:, None, :], got.shape)
    np.testing.assert_allclose(got[keys], want[keys], rtol=1e-6, atol=1e-6)
    assert np.all(got[~keys] < -1e8)


# ---- HSAP -----------------------------------------------------------------------------------


def test_hsap_fusion_hand_built_case():
    # nodes: 0 stop, 1 visited-current, 2 visited & adjacent, 3 ghost adjacent, 4 ghost far,
    # 5 padding. Nodes 2 and 3 share a cell; node 0 is the centre cell.
    sg = jnp.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    sm = jnp.array([[10.0, 0.0, 20.0, 30.0, 0.0, 0.0]])
    gate = jnp.array([0.25])
    mask = jnp.array([[True] * 5 + [False]])
    visited = jnp.array([[False, True, True, False, False, False]])
    local = jnp.array([[True, False, True, True, False, False]])
    neg = layers.NEG_INF
    out = heads.fuse_scores(sg, sm, gate, mask, visited, local, "paper")
    np.testing.assert_allclose(
        out["fused_logits"][0], [0.25 * 1 + 0.75 * 10, neg, neg, 0.25 * 4 + 0.75 * 30, 5.0, neg]
    )
    np.testing.assert_allclose(out["global_logits"][0], [1, neg, neg, 4, 5, neg])
    np.testing.assert_allclose(out["local_logits"][0], [10, neg, 20, 30, neg, neg])
    ref = heads.fuse_scores(sg, sm, gate, mask, visited, local, "reference")
    back = 0.75 * 20  # the visited adjacent node's local score backs off to far ghosts
    np.testing.assert_allclose(
        ref["fused_logits"][0], [0.25 + 7.5, neg, neg, 1 + 22.5, 1.25 + back, neg]
    )
    np.testing.assert_allclose(ref["global_logits"][0], [0.25, neg, neg, 1.0, 1.25, neg])


def test_gate_in_open_interval_and_visited_never_chosen(tiny):
    b = tiny["batch"]
    out = tiny["fwd"]["hsap"](tiny["params"], b)
    gate = np.asarray(out["gate"])
    assert np.all((gate > 0) & (gate < 1))
    fused = np.asarray(out["fused_logits"])
    blocked = b["node_visited"] | ~b["node_mask"]
    assert np.all(fused[blocked] <= layers.NEG_INF / 2)
    assert not np.any(blocked[np.arange(len(fused)), fused.argmax(-1)])
    # even when visited nodes would score highest
    s = np.where(b["node_visited"], 1e6, 0.0).astype(np.float32)
    f = heads.fuse_scores(
        jnp.asarray(s),
        jnp.asarray(s),
        jnp.asarray(gate),
        jnp.asarray(b["node_mask"]),
        jnp.asarray(b["node_visited"]),
        jnp.asarray(b["node_cell"] >= 0),
    )["fused_logits"]
    assert not np.any(blocked[np.arange(len(f)), np.asarray(f).argmax(-1)])


def test_stages_compose_to_the_full_forward(tiny):
    model, p, b = tiny["model"], tiny["params"], tiny["batch"]
    from bevbert_jax.models.pano import gather_nodes

    @jax.jit
    def staged(p, b):
        v = {"params": p}
        txt = model.apply(v, b["txt_ids"], b["txt_mask"], method=M.BEVBert.encode_text)
        tokens, _ = model.apply(
            v,
            b["pano_feats"],
            b["pano_angles"],
            b["pano_nav_types"],
            b["pano_mask"],
            method=M.BEVBert.encode_pano,
        )
        nodes = gather_nodes(tokens, b["node_view_idx"], b["node_view_w"])
        out = model.apply(
            v,
            txt,
            b["txt_mask"],
            nodes,
            b["node_step_ids"],
            b["node_loc_fts"],
            b["node_mask"],
            b["node_visited"],
            b["node_dists"],
            b["map_feats"],
            b["map_nav"],
            b["map_mask"],
            b["map_start_loc_fts"],
            b["node_cell"],
            method=M.BEVBert.navigate,
        )
        return tokens, nodes, out

    tokens, nodes, out = staged(p, b)
    # the hand-made gather: node 1 of sample 0 = mean of its step's real tokens
    i = b["node_view_idx"][0, 1][b["node_view_w"][0, 1] > 0]
    flat = np.asarray(tokens[0]).reshape(-1, tokens.shape[-1])
    np.testing.assert_allclose(nodes[0, 1], flat[i].mean(0), rtol=1e-5, atol=1e-5)
    full = tiny["fwd"]["hsap"](p, b)
    for k in ("global_logits", "local_logits", "fused_logits", "gate"):
        np.testing.assert_allclose(out[k], full[k], rtol=1e-5, atol=1e-5)


# ---- MLM / MSI --------------------------------------------------------------------------------


def test_mlm_decoder_is_tied_to_word_embeddings(tiny):
    p = tiny["params"]
    assert set(p["mlm_head"]) == {"transform", "ln", "bias"}  # no decoder matrix of its own
    head = heads.MLMHead(tiny["model"].hidden, tiny["model"].vocab_size)
    h = np.random.default_rng(1).standard_normal((2, 32)).astype(np.float32)
    emb = np.asarray(p["text"]["embeddings"]["word_embeddings"]["embedding"])
    got = head.apply({"params": p["mlm_head"]}, jnp.asarray(h), lambda x: x @ emb.T)
    hp = p["mlm_head"]
    x = h @ np.asarray(hp["transform"]["kernel"]) + np.asarray(hp["transform"]["bias"])
    x = 0.5 * x * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))
    x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-12)
    x = x * np.asarray(hp["ln"]["scale"]) + np.asarray(hp["ln"]["bias"])
    want = x @ emb.T + np.asarray(hp["bias"])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    # a subset of the vocabulary: those columns of the numpy logits, in the ids' order
    ids = np.array([1037, 5, 30521, 2000])
    bias = np.random.default_rng(2).standard_normal(emb.shape[0]).astype(np.float32)
    hb = dict(hp, bias=jnp.asarray(bias))  # a bias that is not zero, as after training
    sub = head.apply(
        {"params": hb}, jnp.asarray(h), lambda x: x @ emb[ids].T, vocab_ids=jnp.asarray(ids)
    )
    want = want - np.asarray(hp["bias"]) + bias
    np.testing.assert_allclose(sub, want[:, ids], rtol=1e-4, atol=1e-4)
    # and inside the model: changing the embedding table changes the MLM logits
    b = tiny["batch"]
    p2 = jax.tree_util.tree_map(lambda a: a, p)
    p2["text"]["embeddings"]["word_embeddings"]["embedding"] = jnp.asarray(emb) * 2.0
    a1 = np.asarray(tiny["fwd"]["mlm"](p, b)["mlm_logits"])
    a2 = np.asarray(tiny["fwd"]["mlm"](p2, b)["mlm_logits"])
    assert a1.shape == (3, 6, 30522) and not np.allclose(a1, a2)


def test_msi_masks_cells_and_predicts_40_classes(tiny):
    b, p = tiny["batch"], tiny["params"]
    out = np.asarray(tiny["fwd"]["msi"](p, b)["msi_logits"])
    assert out.shape == (3, 7, 7, 40)
    # features of masked cells are not seen: changing them changes nothing
    pert = dict(b)
    pert["map_feats"] = np.where(b["msi_cells"][..., None], 123.0, b["map_feats"]).astype(
        np.float32
    )
    np.testing.assert_allclose(tiny["fwd"]["msi"](p, pert)["msi_logits"], out, rtol=1e-5, atol=1e-5)


# ---- variants, dtypes, remat, dropout -----------------------------------------------------------


def test_map_variants(tiny):
    p, b = tiny["params"], tiny["batch"]
    topo = tiny["model"].clone(map_variant="topo")
    pt = {k: v for k, v in p.items() if k not in ("metric", "local_sap", "sap_fuse", "msi_head")}
    out = jax.jit(lambda p, x: topo.apply({"params": p}, x, "hsap"))(pt, b)
    np.testing.assert_allclose(out["gate"], 1.0)
    assert np.all(np.asarray(out["local_logits"]) <= layers.NEG_INF / 2)
    metric = tiny["model"].clone(map_variant="metric")
    pm = {k: v for k, v in p.items() if k not in ("topo", "pano", "global_sap", "sap_fuse")}
    out = jax.jit(lambda p, x: metric.apply({"params": p}, x, "hsap"))(pm, b)
    fused = np.asarray(out["fused_logits"])
    np.testing.assert_allclose(out["gate"], 0.0)
    assert np.all(fused[b["node_cell"] < 0] <= layers.NEG_INF / 2)  # local action space only
    assert np.all(fused[(b["node_cell"] >= 0) & ~b["node_visited"]] > -1e3)


def assert_bf16_close(out16, ref):
    """bf16 compute against float32 with a tolerance from bf16's precision.

    bf16 keeps 8 significant bits: each rounding is off by up to 2**-9 (0.2%) relative. The
    tiny model runs ~10 bf16 products and LayerNorms per path and the errors partly cancel;
    measured, the RMS error is 0.6-1.2% of the logits' spread and the worst error 1-3% of their
    largest magnitude. The bounds leave ~3x margin; a wrong operation (a product or statistic
    in the wrong precision, a missed cast, a dropped term) is off by tens of percent.
    """
    out16, ref = np.asarray(out16, np.float64), np.asarray(ref, np.float64)
    err = out16 - ref
    assert np.sqrt(np.mean(err**2)) <= 0.03 * ref.std(), (np.sqrt(np.mean(err**2)), ref.std())
    assert np.abs(err).max() <= 0.06 * np.abs(ref).max(), (np.abs(err).max(), np.abs(ref).max())
    assert np.corrcoef(out16.ravel(), ref.ravel())[0, 1] > 0.999


@pytest.mark.parametrize(
    "task,key", [("hsap", "fused_logits"), ("mlm", "mlm_logits"), ("msi", "msi_logits")]
)
def test_bf16_close_to_fp32(tiny, task, key):
    b, p = tiny["batch"], tiny["params"]
    ref = np.asarray(tiny["fwd"][task](p, b)[key])
    m16 = M.from_config(tiny["cfg"], tasks=TASKS, dtype="bfloat16")
    out16 = jax.jit(lambda p, x: m16.apply({"params": p}, x, task))(p, b)[key]
    assert out16.dtype == jnp.float32 and out16.shape == ref.shape
    real = ref > layers.NEG_INF / 2
    if task == "hsap":  # the same nodes masked, the rest close
        np.testing.assert_array_equal(np.asarray(out16) > layers.NEG_INF / 2, real)
    assert real.sum() > 10
    assert_bf16_close(np.asarray(out16)[real], ref[real])
    # the bound rejects an error of a few percent (here the float32 logits scaled by 1.08)
    with pytest.raises(AssertionError):
        assert_bf16_close(1.08 * ref[real], ref[real])


@pytest.mark.slow  # about 30 s on 2 cores
def test_bf16_training_step_runs_and_tracks_fp32_gradients(tiny):
    """bf16 forward + backward (the fast mixed-precision products) against float32 grads."""
    b, p = tiny["batch"], tiny["params"]
    m16 = M.from_config(tiny["cfg"], tasks=TASKS, dtype="bfloat16")

    def grads(model):
        def loss(q):
            out = model.apply({"params": q}, b, "hsap")
            return jnp.sum(
                jnp.where(out["fused_logits"] > layers.NEG_INF / 2, out["fused_logits"], 0.0)
            )

        return jax.jit(jax.grad(loss))(p)

    g32, g16 = grads(tiny["model"]), grads(m16)
    for path in (
        ("global_sap", "out", "kernel"),
        ("topo", "layer_0", "visn_ffn", "inter", "kernel"),
    ):
        a32, a16 = g32, g16
        for k in path:
            a32, a16 = a32[k], a16[k]
        a32, a16 = np.asarray(a32), np.asarray(a16)
        assert a16.dtype == np.float32 and np.all(np.isfinite(a16))
        cos = float(np.sum(a32 * a16) / (np.linalg.norm(a32) * np.linalg.norm(a16) + 1e-30))
        assert cos > 0.98, (path, cos)


@pytest.mark.parametrize(
    "spec,sa,sb",
    [
        ("md,df->mf", (6, 5), (5, 7)),
        ("bhqd,bhkd->bhqk", (2, 3, 4, 5), (2, 3, 6, 5)),
        ("bhqk,bhkd->bhqd", (2, 3, 4, 6), (2, 3, 6, 5)),
    ],
)
def test_mixed_einsum_matches_float32_einsum_and_its_gradients(spec, sa, sb):
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.normal(size=sa), jnp.bfloat16)
    b = jnp.asarray(rng.normal(size=sb), jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=jnp.einsum(spec, a, b).shape), jnp.float32)
    a32, b32 = a.astype(jnp.float32), b.astype(jnp.float32)
    out = cpu_ops.mixed_einsum(spec, a, b)
    assert out.dtype == jnp.float32  # bf16 x bf16 products are exact in f32
    np.testing.assert_allclose(out, jnp.einsum(spec, a32, b32), rtol=1e-5, atol=1e-5)
    da, db = jax.grad(lambda x, y: jnp.sum(cpu_ops.mixed_einsum(spec, x, y) * w), argnums=(0, 1))(
        a, b
    )
    ra, rb = jax.grad(lambda x, y: jnp.sum(jnp.einsum(spec, x, y) * w), argnums=(0, 1))(a32, b32)
    assert da.dtype == jnp.bfloat16 and db.dtype == jnp.bfloat16
    np.testing.assert_allclose(da.astype(jnp.float32), ra, rtol=2e-2, atol=2e-2)
    np.testing.assert_allclose(db.astype(jnp.float32), rb, rtol=2e-2, atol=2e-2)


def test_keep_mask_rates_and_independence():
    shape = (16, 256, 257)  # odd last axis: strides are not powers of two
    key = jax.random.key(7)
    for p in (0.1, 0.5, 0.9):
        m = np.asarray(cpu_ops.keep_mask(key, shape, p))
        assert abs(m.mean() - p) < 2e-3, (p, m.mean())
    m = np.asarray(cpu_ops.keep_mask(key, shape, 0.9)).reshape(-1)
    # neighbours (consecutive counters) and rows are independent: pair rates are p * p
    assert abs(np.mean(m[1:] & m[:-1]) - 0.81) < 3e-3
    assert abs(np.mean(m[257:] & m[:-257]) - 0.81) < 3e-3
    other = np.asarray(cpu_ops.keep_mask(jax.random.key(8), shape, 0.9)).reshape(-1)
    assert abs(np.mean(m & other) - 0.81) < 3e-3  # another key: an independent mask
    # any key kind works, the same key gives the same mask, and jit changes nothing
    again = jax.jit(lambda k: cpu_ops.keep_mask(k, shape, 0.9))(key)
    np.testing.assert_array_equal(np.asarray(again).reshape(-1), m)
    rbg = np.asarray(cpu_ops.keep_mask(jax.random.key(7, impl="rbg"), shape, 0.9))
    assert abs(rbg.mean() - 0.9) < 2e-3


def test_dropout_scales_kept_values_and_is_reproducible(tiny):
    x = jnp.ones((64, 128), jnp.float32)
    y = np.asarray(ops.dropout(x, 0.25, jax.random.key(0)))
    assert set(np.unique(y).tolist()) <= {0.0, float(np.float32(1.0 / 0.75))}
    assert abs(y.mean() - 1.0) < 0.03  # inverted dropout keeps the expectation
    b, p = tiny["batch"], tiny["params"]
    model = tiny["model"].clone(dropout=0.3, attention_dropout=0.1, feat_dropout=0.2)
    f = jax.jit(
        lambda q, k: model.apply({"params": q}, b, "hsap", False, rngs={"dropout": k})[
            "fused_logits"
        ]
    )
    one, same, other = f(p, jax.random.key(3)), f(p, jax.random.key(3)), f(p, jax.random.key(4))
    np.testing.assert_array_equal(one, same)
    assert not np.allclose(one, other)


class _Stacks(nn.Module):
    """The three rematerialisable stacks (text, pano, cross-modal both directions), small."""

    remat: bool

    @nn.compact
    def __call__(
        self, ids, txt_mask, views, angles, nav, view_mask, cells, cell_mask, deterministic
    ):
        d = dict(hidden=16, num_heads=2, intermediate=32, remat=self.remat, dropout=0.3)
        txt = text.TextEncoder(50, num_layers=1, attention_dropout=0.2, name="text", **d)(
            ids, txt_mask, deterministic
        )
        tokens, _ = pano.PanoEncoder(num_layers=1, name="pano", **d)(
            views, angles, nav, view_mask, jnp.zeros(16), deterministic=deterministic
        )
        enc = metric_encoder.MetricEncoder(
            num_layers=1, map_scale=3, lang_side=True, attention_dropout=0.2, name="metric", **d
        )
        tb = layers.key_bias(txt_mask)
        return (
            txt,
            tokens,
            enc(txt, tb, cells, cell_mask, deterministic),
            enc.lang(txt, tb, cells, cell_mask, deterministic),
        )


@pytest.mark.slow  # about 30 s on 2 cores
def test_remat_with_dropout_gives_identical_outputs_and_gradients():
    """Every rematerialised stack, dropout live, the same rng: the recomputed forward draws the
    same masks, so outputs and gradients equal the plain ones (the MLM side included)."""
    rng = np.random.default_rng(0)
    ids = jnp.asarray(rng.integers(1, 50, (2, 5)), jnp.int32)
    tmask = jnp.array([[True] * 5, [True] * 3 + [False] * 2])
    views = jnp.asarray(rng.standard_normal((2, 2, 4, 8)), jnp.float32)
    angles = jnp.asarray(rng.standard_normal((2, 2, 4, 4)), jnp.float32)
    nav = jnp.asarray(rng.integers(0, 2, (2, 2, 4)), jnp.int32)
    vmask = jnp.ones((2, 2, 4), bool)
    cells = jnp.asarray(rng.standard_normal((2, 9, 16)), jnp.float32)
    cmask = jnp.ones((2, 9), bool)
    args = (ids, tmask, views, angles, nav, vmask, cells, cmask)
    plain, rem = _Stacks(False), _Stacks(True)
    v = jax.jit(lambda k: plain.init(k, *args, True))(jax.random.key(0))

    def grad_fn(m):
        def loss(v, k):
            outs = m.apply(v, *args, False, rngs={"dropout": k})
            return sum(jnp.sum(jnp.sin(2.0 * o)) for o in outs), outs

        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    with_remat = grad_fn(rem)
    (_, o0), g0 = grad_fn(plain)(v, jax.random.key(5))
    (_, o1), g1 = with_remat(v, jax.random.key(5))
    chex.assert_trees_all_close(o1, o0, rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(g1, g0, rtol=1e-4, atol=1e-5)
    # dropout was live (another key, other outputs) and every stack gets gradients
    (_, o2), _ = with_remat(v, jax.random.key(6))
    for a, b in zip(o2, o0):
        assert not np.allclose(a, b, atol=1e-3)
    for part in ("text", "pano", "metric"):
        assert all(
            float(jnp.abs(x).sum()) > 0
            for x in jax.tree_util.tree_leaves(g0["params"][part]["layer_0"])
        )


def test_dropout_only_in_training(tiny):
    p, b = tiny["params"], tiny["batch"]
    e1, e2 = tiny["fwd"]["hsap"](p, b), tiny["fwd"]["hsap"](p, b)
    np.testing.assert_array_equal(e1["fused_logits"], e2["fused_logits"])
    model = tiny["model"].clone(dropout=0.3, attention_dropout=0.1, feat_dropout=0.2)
    train = jax.jit(
        lambda p, x, k: model.apply({"params": p}, x, "hsap", False, rngs={"dropout": k})[
            "fused_logits"
        ]
    )
    t1, t2 = train(p, b, jax.random.key(1)), train(p, b, jax.random.key(2))
    assert not np.allclose(t1, t2)


def test_reverie_objects_og_and_mrc():
    tasks = ("mrc", "hsap", "og")
    cfg = config_lib.load_config("tiny", {"model.obj_feat_dim": 8, "model.obj_prob_size": 5})
    model = M.from_config(cfg, tasks=tasks)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    b = testing.dummy_batch(cfg, 2, 0, tasks=tasks)
    assert "obj_embed" in params["pano"]  # 8 != view dim 16: own projection

    @jax.jit
    def run(p, x):
        return {t: model.apply({"params": p}, x, t) for t in tasks}

    out = run(params, b)
    og = np.asarray(out["og"]["og_logits"])
    cur = b["node_step_ids"].max(1) - 1
    cur_mask = b["obj_mask"][np.arange(2), cur]
    assert og.shape == (2, 3)
    assert np.all(og[~cur_mask] <= layers.NEG_INF / 2) and np.all(og[cur_mask] > -1e3)
    assert out["mrc"]["mrc_logits"].shape == (2, 3, 5)
    assert out["hsap"]["og_logits"].shape == (2, 3)


# ---- full size, no FLOPs ----------------------------------------------------------------------


def _bert_layer(d, i):
    return 4 * (d * d + d) + 2 * d + (d * i + i) + (i * d + d) + 2 * d


def test_full_size_param_counts_and_shapes():
    """Counted by hand from the authors' layout (their vilmodel.py and configs/r2r_model.json):
    R2R views are 512-d CLIP features (``img_linear`` 512 -> 768), grid features 768-d."""
    d, i, v, f = 768, 3072, 30522, 512
    head = (d * d + d) + 2 * d + (d + 1)
    text = v * d + 512 * d + 2 * d + 2 * d + 9 * _bert_layer(d, i)
    pre_ln = 4 * (d * d + d) + 4 * d + (d * i + i) + (i * d + d)
    pano = (f * d + d + 2 * d) + (7 * d + d + 2 * d) + 3 * d + 2 * d + 2 * pre_ln + 2 * d
    attn = 4 * (d * d + d) + 2 * d
    ffn = (d * i + i) + (i * d + d) + 2 * d
    visn_layer = 2 * attn + ffn
    topo = (7 * d + d + 2 * d) + 100 * d + 2 + 4 * visn_layer
    metric = (768 * d + d + 2 * d) + (10 * d + d + 2 * d) + 2 * d + 4 * visn_layer
    fuse = (2 * d * d + d) + 2 * d + (d + 1)
    finetune = text + pano + topo + metric + 2 * head + fuse
    lang = 8 * (attn + ffn)
    mlm = (d * d + d) + 2 * d + v
    msi = (d * d + d) + 2 * d + (d * 40 + 40)
    for spec, want in (
        ("configs/r2r_finetune.py", finetune),
        ("configs/r2r_pretrain.py", finetune + lang + mlm + msi),
    ):
        cfg = config_lib.load_config(spec)
        model = M.from_config(cfg)
        shapes = M.param_shapes(model, cfg)
        assert trees.count_params(shapes) == want, spec
    # DESIGN.md's count of the authors' R2R pre-training model (GlocalTextPathCMTPreTraining)
    assert finetune + lang + mlm + msi == 238_831_719
    assert abs(finetune / 1e6 - 181) < 0.5
    assert spec == "configs/r2r_pretrain.py"  # cfg, model, shapes: the loop's last pass
    assert shapes["pano"]["img_embed"]["dense"]["kernel"].shape == (512, 768)
    assert shapes["metric"]["fts_embed"]["dense"]["kernel"].shape == (768, 768)
    example = jax.eval_shape(lambda: M.init_batch(cfg, 2))
    outs = {
        t: jax.eval_shape(lambda p, x, t=t: model.apply({"params": p}, x, t), shapes, example)
        for t in TASKS
    }
    assert outs["hsap"]["fused_logits"].shape == (2, 44)
    assert outs["hsap"]["node_cell_embeds"].shape == (2, 44, 768)
    every = jax.eval_shape(
        lambda p, x: model.apply({"params": p}, x, "hsap", all_cells=True), shapes, example
    )
    assert every["cell_embeds"].shape == (2, 441, 768)
    assert outs["mlm"]["mlm_logits"].shape == (2, 20, 30522)
    assert outs["msi"]["msi_logits"].shape == (2, 21, 21, 40)


def test_model_info_cli(capsys):
    from bevbert_jax import main

    assert main.main(["model-info", "--config", "configs/r2r_finetune.py", "--no-flops"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == "180883205 params (180.88M)"  # 512-d CLIP views
    assert (
        main.main(
            [
                "model-info",
                "--config",
                "configs/r2r_finetune.py",
                "--no-flops",
                "--config.model.fusion=average",
            ]
        )
        == 2
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "spec",
    [
        "r2r_pretrain",
        "r2r_finetune",
        "reverie_pretrain",
        "reverie_finetune",
        "rxr_pretrain",
        "rxr_finetune",
    ],
)
def test_every_shipped_config_traces_its_tasks_at_full_size(spec):
    """Full-size params and every task forward of each shipped config by eval_shape (no FLOPs,
    but every path traced), output shapes from the batch layout's sizes."""
    cfg = config_lib.load_config(f"configs/{spec}.py")
    model = M.from_config(cfg)
    shapes = M.param_shapes(model, cfg)
    s = batch_lib.sizes(cfg)
    if s["Fo"]:  # REVERIE: 768-d objects go through the view projection
        assert s["Fo"] == s["F"] and "obj_embed" not in shapes["pano"]
    example = jax.eval_shape(lambda: M.init_batch(cfg, 2))
    want = dict(
        hsap=("fused_logits", (2, s["N"])),
        mlm=("mlm_logits", (2, s["P"], cfg.model.vocab_size)),
        msi=("msi_logits", (2, s["S"], s["S"], s["C"])),
        mrc=("mrc_logits", (2, s["O"], s["Cobj"])),
        og=("og_logits", (2, s["O"])),
    )
    tasks = {registry.canonical_task(t) for t in cfg.tasks.names}
    assert tasks
    for t in sorted(tasks):
        out = jax.eval_shape(lambda p, x, t=t: model.apply({"params": p}, x, t), shapes, example)
        key, shape = want[t]
        assert out[key].shape == shape and out[key].dtype == jnp.float32, (spec, t)


@pytest.mark.slow
def test_full_size_bf16_close_to_fp32():
    """The bf16 fast path at full depth (9 text layers, 4 + 4 map layers, 768 wide; ~50 s on
    two cores): the same precision bounds as the tiny model (measured: RMS error 1-1.8% of the
    spread, worst error 1-1.3% of the largest logit)."""
    cfg = config_lib.load_config("configs/r2r_pretrain.py")
    model = M.from_config(cfg, tasks=TASKS)
    m16 = M.from_config(cfg, tasks=TASKS, dtype="bfloat16")
    p = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    b = testing.dummy_batch(cfg, 1, 0, tasks=TASKS)
    for task, key in (("hsap", "fused_logits"), ("mlm", "mlm_logits"), ("msi", "msi_logits")):
        ref = np.asarray(jax.jit(lambda q, x, t=task: model.apply({"params": q}, x, t))(p, b)[key])
        out = np.asarray(jax.jit(lambda q, x, t=task: m16.apply({"params": q}, x, t))(p, b)[key])
        real = ref > layers.NEG_INF / 2
        np.testing.assert_array_equal(out > layers.NEG_INF / 2, real)
        assert_bf16_close(out[real], ref[real])
