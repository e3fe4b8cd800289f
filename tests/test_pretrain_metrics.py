"""Validation metrics (bevbert_jax/pretrain/metrics.py): each count against hand-computed values
on tiny hand-made logits, padding rows excluded, accumulation over batches, the AUC against a
brute-force pairwise count, chance levels, the best-checkpoint rule and its config check, and one
end-to-end eval step of the tiny model over the 8-device mesh."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from bevbert_jax import parallel, testing
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError
from bevbert_jax.models import bevbert as M
from bevbert_jax.pretrain import metrics as E
from bevbert_jax.train import best as best_lib

NEG = -1e9


def _host(sums):
    return {k: np.asarray(v) for k, v in jax.device_get(sums).items()}


def _ce(logits, t):
    logits = np.asarray(logits, np.float64)
    return float(np.log(np.exp(logits - logits.max()).sum()) + logits.max() - logits[t])


# ---- hand-made cases ----------------------------------------------------------------------------
def _mlm_case():
    logits = np.full((2, 3, 4), 0.0, np.float32)
    # sample 0: labels 1, 2 (+ a padded slot); predictions 1 (right), 3 (wrong)
    logits[0, 0, 1] = 2.0
    logits[0, 1, 3] = 1.0
    logits[0, 2, 0] = 5.0  # padded prediction slot, weight 0
    # sample 1: label 3, predicted 3 (right)
    logits[1, 0, 3] = 3.0
    batch = {
        "mlm_labels": np.array([[1, 2, 0], [3, 0, 0]], np.int32),
        "mlm_weights": np.array([[1, 1, 0], [1, 0, 0]], np.float32),
    }
    return {"mlm_logits": logits}, batch


def test_count_mlm_by_hand():
    out, batch = _mlm_case()
    s = _host(E.count_mlm(out, batch))
    assert (s["acc/num"], s["acc/den"]) == (2.0, 3.0)
    lg = out["mlm_logits"]
    want = _ce(lg[0, 0], 1) + _ce(lg[0, 1], 2) + _ce(lg[1, 0], 3)
    assert s["loss/den"] == 3.0
    np.testing.assert_allclose(s["loss/num"], want, rtol=1e-5)


def _hsap_case():
    # 3 samples over 4 nodes; targets: global (2, 0, -1), local (1, -1, 3)
    g = np.array([[0, 1, 5, 2], [0, 4, 1, 1], [9, 0, 0, 0]], np.float32)  # argmax 2, 1, 0
    loc = np.array([[3, 1, NEG, NEG], [1, 0, NEG, NEG], [0, NEG, NEG, 2]], np.float32)  # 0, 0, 3
    f = np.array([[0, 0, 2, 1], [3, 1, 0, 0], [0, 0, 0, 1]], np.float32)  # argmax 2, 0, 3
    out = {
        "global_logits": g,
        "local_logits": loc,
        "fused_logits": f,
        "node_embeds": np.zeros((3, 4, 1)),
        "node_cell_embeds": np.zeros((3, 9, 1)),
    }
    batch = {
        "hsap_target": np.array([2, 0, -1], np.int32),
        "hsap_local_target": np.array([1, -1, 3], np.int32),
    }
    return out, batch


def test_count_hsap_by_hand():
    out, batch = _hsap_case()
    s = _host(E.count_hsap(out, batch))
    assert (s["global_acc/num"], s["global_acc/den"]) == (1.0, 2.0)  # right, wrong, no target
    assert (s["local_acc/num"], s["local_acc/den"]) == (1.0, 2.0)  # wrong, none, right
    assert (s["fused_acc/num"], s["fused_acc/den"]) == (2.0, 2.0)  # vs the global target
    g, loc, f = out["global_logits"], out["local_logits"], out["fused_logits"]
    want = (
        (_ce(g[0], 2) + _ce(loc[0], 1) + _ce(f[0], 2))
        + (_ce(g[1], 0) + _ce(f[1], 0))
        + _ce(loc[2], 3)
    )
    assert s["loss/den"] == 3.0  # every sample has some target
    np.testing.assert_allclose(s["loss/num"], want, rtol=1e-5)


def test_count_hsap_metric_only_variant_scores_fused_on_the_local_target():
    out, batch = _hsap_case()
    del out["node_embeds"]
    s = _host(E.count_hsap(out, batch))
    assert "global_acc/num" not in s
    # fused argmax (2, 0, 3) vs local targets (1, -1, 3): wrong, none, right
    assert (s["fused_acc/num"], s["fused_acc/den"]) == (1.0, 2.0)
    out, _ = _hsap_case()
    del out["node_cell_embeds"]
    assert "local_acc/num" not in _host(E.count_hsap(out, batch))


def _msi_case():
    # one sample, 2x2 cells, 2 classes; cells (0,0) and (1,1) are masked, (1,1) unobserved
    logits = np.array([[[[2.0, -1.0], [5.0, 5.0]], [[0.0, 5.0], [-3.0, 3.0]]]], np.float32)
    labels = np.array([[[[1, 1], [0, 0]], [[0, 0], [1, 0]]]], np.float32)
    batch = {
        "msi_labels": labels,
        "msi_cells": np.array([[[True, False], [True, True]]]),
        "map_mask": np.array([[[True, True], [True, False]]]),
    }
    return {"msi_logits": logits}, batch


def test_count_msi_by_hand():
    out, batch = _msi_case()
    s = _host(E.count_msi(out, batch))
    # scored: cell (0,0): pred (1, 0) vs (1, 1) -> 1 of 2; cell (1,0): pred (0, 1) vs (0, 0)
    # -> 1 of 2 (a logit of exactly 0 predicts 'absent')
    assert (s["acc/num"], s["acc/den"]) == (2.0, 4.0)
    w = s["auc/weights"]
    assert w.sum() == 4 and w[0, 0, 0].all() and w[0, 1, 0].all() and not w[0, 1, 1].any()
    # positives score 2, -1; negatives 0, 5: of the 4 pairs only (2, 0) is ordered right
    assert E.roc_auc(s["auc/scores"], s["auc/labels"], w) == 0.25
    x, z = out["msi_logits"][0], batch["msi_labels"][0]
    bce = lambda a, y: (
        -(y * math.log(1 / (1 + math.exp(-a))) + (1 - y) * math.log(1 / (1 + math.exp(a))))
    )
    want = sum(bce(x[r, c, k], z[r, c, k]) for r, c in ((0, 0), (1, 0)) for k in range(2))
    assert s["loss/den"] == 4.0
    np.testing.assert_allclose(s["loss/num"], want, rtol=1e-5)


def _mrc_case():
    logits = np.array([[[0, 2, 1], [5, 0, 0], [0, 0, 1]]], np.float32)  # argmax 1, 0, 2
    probs = np.array(
        [[[0.1, 0.8, 0.1], [0.2, 0.2, 0.6], [0.1, 0.1, 0.8]]], np.float32
    )  # argmax 1, 2, 2
    batch = {"mrc_probs": probs, "mrc_mask": np.array([[True, True, False]])}
    return {"mrc_logits": logits}, batch


def test_count_mrc_by_hand():
    out, batch = _mrc_case()
    s = _host(E.count_mrc(out, batch))
    assert (s["acc/num"], s["acc/den"]) == (1.0, 2.0)  # object 2 is not masked
    p, lg = batch["mrc_probs"][0], out["mrc_logits"][0].astype(np.float64)
    logq = lg - np.log(np.exp(lg).sum(-1, keepdims=True))
    want = sum(float(np.sum(p[o] * (np.log(p[o]) - logq[o]))) for o in (0, 1))
    assert s["loss/den"] == 2.0
    np.testing.assert_allclose(s["loss/num"], want, rtol=1e-5)


def _og_case():
    logits = np.array([[1, 3, NEG], [2, 0, 1], [0, 1, 0]], np.float32)  # argmax 1, 0, 1
    batch = {"og_target": np.array([1, 2, -1], np.int32)}
    return {"og_logits": logits}, batch


def test_count_og_by_hand():
    out, batch = _og_case()
    s = _host(E.count_og(out, batch))
    assert (s["acc/num"], s["acc/den"]) == (1.0, 2.0)
    lg = out["og_logits"]
    np.testing.assert_allclose(s["loss/num"], _ce(lg[0], 1) + _ce(lg[1], 2), rtol=1e-5)


CASES = {"mlm": _mlm_case, "hsap": _hsap_case, "msi": _msi_case, "mrc": _mrc_case, "og": _og_case}


# ---- padding rows -------------------------------------------------------------------------------
def _with_garbage_row(out, batch):
    """Appends a row of NaN logits and targets that would count (weights and masks 1, target
    index 0), marked valid=False."""

    def grow(x, fill):
        x = np.asarray(x)
        return np.concatenate([x, np.full((1,) + x.shape[1:], fill, x.dtype)], 0)

    out2 = {k: grow(v, np.nan) for k, v in out.items()}
    batch2 = {k: grow(v, 0 if np.asarray(v).dtype.kind == "i" else 1) for k, v in batch.items()}
    n = len(next(iter(batch.values())))
    batch2["valid"] = np.arange(n + 1) < n
    return out2, batch2


@pytest.mark.parametrize("task", list(CASES))
def test_padding_rows_are_excluded(task):
    out, batch = CASES[task]()
    out2, batch2 = _with_garbage_row(out, batch)
    ref, got = _host(E.count_task(task, out, batch)), _host(E.count_task(task, out2, batch2))
    assert set(ref) == set(got)
    for k in ref:
        if k in E.AUC_KEYS:
            np.testing.assert_array_equal(got[k][:-1], ref[k], err_msg=k)
            assert not got[k][-1].any(), k  # the padded row: weight, score and label 0
        else:
            np.testing.assert_allclose(got[k], ref[k], rtol=1e-6, err_msg=k)
    # the garbage row would count if it were valid (so the mask is what excludes it)
    batch2["valid"][:] = True
    on = _host(E.count_task(task, out2, batch2))
    assert any(on[k] != ref[k] for k in ref if k.endswith("/den")), task


# ---- accumulation -------------------------------------------------------------------------------
def _random_case(task, rng, b):
    s, c, n, o, p, v = 3, 4, 5, 3, 4, 6
    if task == "mlm":
        out = {"mlm_logits": rng.standard_normal((b, p, v)).astype(np.float32)}
        batch = {
            "mlm_labels": rng.integers(0, v, (b, p)).astype(np.int32),
            "mlm_weights": (rng.random((b, p)) < 0.6).astype(np.float32),
        }
    elif task == "hsap":
        out = {
            k: rng.standard_normal((b, n)).astype(np.float32)
            for k in ("global_logits", "local_logits", "fused_logits")
        }
        out.update(node_embeds=np.zeros((b, n, 1)), node_cell_embeds=np.zeros((b, 9, 1)))
        batch = {
            "hsap_target": rng.integers(-1, n, b).astype(np.int32),
            "hsap_local_target": rng.integers(-1, n, b).astype(np.int32),
        }
    elif task == "msi":
        out = {"msi_logits": np.round(rng.standard_normal((b, s, s, c)), 1).astype(np.float32)}
        batch = {
            "msi_labels": (rng.random((b, s, s, c)) < 0.3).astype(np.float32),
            "msi_cells": rng.random((b, s, s)) < 0.5,
            "map_mask": rng.random((b, s, s)) < 0.8,
        }
    elif task == "mrc":
        out = {"mrc_logits": rng.standard_normal((b, o, c)).astype(np.float32)}
        pr = rng.random((b, o, c)).astype(np.float32)
        batch = {"mrc_probs": pr / pr.sum(-1, keepdims=True), "mrc_mask": rng.random((b, o)) < 0.7}
    else:
        out = {"og_logits": rng.standard_normal((b, o)).astype(np.float32)}
        batch = {"og_target": rng.integers(-1, o, b).astype(np.int32)}
    return out, batch


@pytest.mark.parametrize("task", list(CASES))
def test_two_batches_accumulate_to_one_batch_of_both(task):
    rng = np.random.default_rng(1)
    (oa, ba), (ob, bb) = _random_case(task, rng, 3), _random_case(task, rng, 5)
    two = E.Accumulator("val_seen")
    two.add(task, E.count_task(task, oa, ba))
    two.add(task, E.count_task(task, ob, bb))
    cat = lambda x, y: {k: np.concatenate([x[k], y[k]]) for k in x}
    one = E.Accumulator("val_seen")
    one.add(task, E.count_task(task, cat(oa, ob), cat(ba, bb)))
    r2, r1 = two.result(), one.result()
    assert set(r2) == set(r1) == {f"eval/val_seen/{task}/{m}" for m in E.EVAL_METRICS[task]}
    for k in r1:
        np.testing.assert_allclose(r2[k], r1[k], rtol=1e-6, err_msg=k)
    if task == "msi":  # the AUC ranks the scored (cell, class) pairs of both batches only
        x, z = cat(oa, ob)["msi_logits"], cat(ba, bb)["msi_labels"]
        cells = cat(ba, bb)["msi_cells"] & cat(ba, bb)["map_mask"]
        assert r1["eval/val_seen/msi/auc"] == pytest.approx(_auc_pairs(x[cells], z[cells]))
    # ... and is not the mean of the two batches' values (unequal sizes weigh differently)
    a, b = E.Accumulator("x"), E.Accumulator("x")
    a.add(task, E.count_task(task, oa, ba))
    b.add(task, E.count_task(task, ob, bb))
    means = {k: (a.result()[k] + b.result()[k]) / 2 for k in a.result()}
    assert any(not np.isclose(means[k], r1[k.replace("/x/", "/val_seen/")]) for k in means)


def test_result_names_and_empty_denominator_is_nan():
    acc = E.Accumulator("val_unseen")
    out, batch = _hsap_case()
    acc.add("sap", E.count_hsap(out, batch))  # the alias is stored under the canonical name
    batch = dict(batch, hsap_local_target=np.full(3, -1, np.int32))
    acc.add("hsap", E.count_hsap(out, batch))
    r = acc.result()
    assert set(r) == {"eval/val_unseen/hsap/" + m for m in E.EVAL_METRICS["hsap"]}
    assert r["eval/val_unseen/hsap/fused_acc"] == pytest.approx(4 / 4)
    assert r["eval/val_unseen/hsap/local_acc"] == pytest.approx(1 / 2)
    assert acc.counts()["eval/val_unseen/hsap/global_acc"] == 4.0
    none = E.Accumulator("val_unseen")
    none.add("og", E.count_og(_og_case()[0], {"og_target": np.full(3, -1, np.int32)}))
    assert math.isnan(none.result()["eval/val_unseen/og/acc"])


# ---- AUC ----------------------------------------------------------------------------------------
def _auc_pairs(scores, labels):
    pos, neg = scores[labels > 0.5], scores[labels <= 0.5]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p in pos for n in neg)
    return wins / (len(pos) * len(neg))


def test_auc_by_hand_and_against_the_pairwise_count():
    assert E.roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert E.roc_auc([1.0, 1.0], [0, 1]) == 0.5  # one tie
    rng = np.random.default_rng(2)
    for n in (2, 7, 50, 301):
        s = rng.integers(0, 5, n).astype(np.float32)  # many ties
        y = (rng.random(n) < 0.4).astype(np.float32)
        y[:2] = (0, 1)
        w = rng.random(n) < 0.8
        w[:2] = True
        got = E.roc_auc(s, y, w)
        assert got == pytest.approx(_auc_pairs(s[w], y[w]), abs=1e-12), n
    assert math.isnan(E.roc_auc([1.0, 2.0], [1, 1]))
    assert math.isnan(E.roc_auc([1.0, 2.0], [0, 1], [True, False]))


# ---- chance levels ------------------------------------------------------------------------------
def test_chance_levels():
    batch = {
        "node_mask": np.array([[1, 1, 1, 1, 0], [1, 1, 1, 0, 0], [1, 1, 0, 0, 0]], bool),
        "node_visited": np.array([[0, 1, 0, 0, 0], [0, 0, 0, 0, 0], [0, 1, 0, 0, 0]], bool),
        "node_cell": np.array([[4, 2, -1, -1, -1], [4, 1, 3, -1, -1], [4, -1, -1, -1, -1]]),
        "hsap_target": np.array([2, 1, -1], np.int32),
        "hsap_local_target": np.array([0, 2, 0], np.int32),
        "valid": np.array([True, True, True]),
    }
    # choosable: 3 and 3 nodes (sample 2 has no target); local: 2, 3, 1 nodes
    c = E.chance("hsap", batch)
    assert c["global_acc"] == c["fused_acc"] == pytest.approx(1 / 3)
    assert c["local_acc"] == pytest.approx((1 / 2 + 1 / 3 + 1) / 3)
    c = E.chance("hsap", dict(batch, valid=np.array([True, False, False])))
    assert c["global_acc"] == pytest.approx(1 / 3) and c["local_acc"] == pytest.approx(1 / 2)
    c = E.chance("hsap", batch, map_variant="metric")
    assert "global_acc" not in c and c["fused_acc"] == c["local_acc"]
    assert E.chance("mlm", {"mlm_labels": np.zeros((2, 3))}, vocab_words=400) == {"acc": 1 / 400}
    with pytest.raises(ValueError):
        E.chance("mlm", {"mlm_labels": np.zeros((2, 3))})
    _, msi = _msi_case()
    assert E.chance("msi", msi) == {"acc": pytest.approx(2 / 4), "auc": 0.5}
    _, mrc = _mrc_case()
    assert E.chance("mrc", mrc) == {"acc": pytest.approx(1 / 3)}
    og = {
        "og_target": np.array([0, 1, -1], np.int32),
        "node_step_ids": np.array([[0, 1, 2], [0, 1, 0], [0, 1, 0]]),
        "obj_mask": np.array(
            [[[1, 0, 0], [1, 1, 0]], [[1, 1, 1], [0, 0, 0]], [[1, 0, 0], [0, 0, 0]]], bool
        ),
    }
    # current steps 1, 0 (, 0 without target): 2 and 3 objects
    assert E.chance("og", og) == {"acc": pytest.approx((1 / 2 + 1 / 3) / 2)}


# ---- the best checkpoint and its config ---------------------------------------------------------
def test_is_better():
    assert best_lib.is_better(0.5, 0.4, "max") and not best_lib.is_better(0.4, 0.5, "max")
    assert best_lib.is_better(0.4, 0.5, "min") and not best_lib.is_better(0.5, 0.4, "min")
    assert not best_lib.is_better(0.5, 0.5, "max") and not best_lib.is_better(0.5, 0.5, "min")
    assert best_lib.is_better(0.1, None, "max") and best_lib.is_better(0.1, math.nan, "min")
    assert not best_lib.is_better(math.nan, 0.1, "max") and not best_lib.is_better(
        None, None, "max"
    )
    assert not best_lib.is_better(math.nan, None, "max") and not best_lib.is_better(
        math.nan, math.nan, "min"
    )
    with pytest.raises(ValueError):
        best_lib.is_better(1.0, 0.0, "up")


def test_best_metric_config_default_and_check():
    cfg = config_lib.load_config("tiny")
    assert best_lib.best_metric(cfg) == ("eval/val_unseen/hsap/fused_acc", "max")
    assert not [p for p in config_checks.problems(cfg) if p.startswith("[eval]")]
    ok = config_lib.load_config("tiny", ["eval.best_metric=eval/val_seen/msi/auc"])
    assert best_lib.best_metric(ok)[0] == "eval/val_seen/msi/auc"
    config_lib.load_config(
        "tiny", ["eval.best_metric=eval/val_unseen/mlm/loss", "eval.best_mode=min"]
    )


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["eval.best_metric=val_unseen/hsap/fused_acc"], "eval/<split>/<task>/<metric>"),
        (["eval.best_metric=eval/val_unseen/hsap"], "eval/<split>/<task>/<metric>"),
        (["eval.best_metric=eval//hsap/fused_acc"], "eval/<split>/<task>/<metric>"),
        (["eval.best_metric=eval/test/hsap/fused_acc"], "eval.splits"),
        (["eval.best_metric=eval/val_unseen/og/acc"], "tasks.names"),
        (["eval.best_metric=eval/val_unseen/sap/fused_acc"], "'hsap'"),
        (["eval.best_metric=eval/val_unseen/hsap/auc"], "no metric 'auc'"),
        (["eval.best_mode=up"], "eval.best_mode"),
        (["eval.best_metric=eval/val_unseen/hsap/loss"], "eval.best_mode='min'"),
        (
            ["eval.best_metric=eval/val_unseen/hsap/global_acc", "model.map_variant=metric"],
            "no topo map",
        ),
    ],
)
def test_config_check_rejects_a_malformed_best_metric(overrides, words):
    with pytest.raises(ConfigError) as e:
        config_lib.load_config("tiny", overrides)
    assert words in str(e.value) and "[eval]" in str(e.value)


# ---- end to end: the tiny model over the 8-device mesh ------------------------------------------
@pytest.fixture(scope="module")
def tiny8():
    assert jax.device_count() == 8, "tests/conftest.py fakes 8 CPU devices"
    # dropout on: the eval step must switch it off (repeated calls agree)
    cfg = config_lib.load_config("tiny", ["model.dropout=0.3", "model.attention_dropout=0.3"])
    model = M.from_config(cfg)
    mesh = parallel.make_mesh(cfg)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    return dict(cfg=cfg, model=model, mesh=mesh, params=params)


@pytest.mark.slow  # compiles three eval steps on the 8-device mesh: ~25-45 s; run with -m slow
def test_eval_step_end_to_end_on_the_mesh(tiny8):
    cfg, model, mesh, params = (tiny8[k] for k in ("cfg", "model", "mesh", "params"))
    b = int(cfg.batch_size)
    acc = E.Accumulator("val_unseen")
    traces = []
    for task in cfg.tasks.names:
        step = E.make_eval_step(cfg, model, mesh, task, on_trace=traces.append)
        batch = testing.dummy_batch(cfg, b, 3, tasks=[task])
        batch["valid"] = np.arange(b) < b - 2  # two padded rows
        sums = step(params, batch)
        again = step(params, batch)
        for k in sums:
            np.testing.assert_array_equal(np.asarray(sums[k]), np.asarray(again[k]), err_msg=k)
            assert sums[k].sharding.is_fully_replicated, k
        # the jitted, sharded step counts what the plain forward's outputs count
        out = model.apply({"params": params}, batch, task, True)
        ref = _host(E.count_task(task, out, batch))
        for k, v in _host(sums).items():
            np.testing.assert_allclose(v, ref[k], rtol=2e-4, atol=1e-5, err_msg=f"{task} {k}")
        acc.add(task, sums)
        if task == "mlm":  # only the 6 valid rows' masked tokens count
            assert float(sums["acc/den"]) == batch["mlm_weights"][: b - 2].sum()
    assert sorted(traces) == sorted(cfg.tasks.names)  # one trace per task for two calls
    r = acc.result()
    want = {f"eval/val_unseen/{t}/{m}" for t in cfg.tasks.names for m in E.EVAL_METRICS[t]}
    assert set(r) == want
    for k, v in r.items():
        assert math.isfinite(v), k
        if not k.endswith("/loss"):
            assert 0.0 <= v <= 1.0, (k, v)


def test_shuffled_text_sums_swap_in_the_partner_instructions():
    """The grounding check scores the same rows with other instructions: the eval pass's
    partner instructions when given, else the row B/2 away's; only the fused-accuracy sums are
    kept."""
    from bevbert_jax import parallel
    from bevbert_jax.pretrain import train

    cfg = config_lib.load_config("tiny", ["mesh.data=1", "mesh.model=1"])
    mesh = parallel.make_mesh(cfg, jax.devices()[:1])
    ids = np.arange(8, dtype=np.int32)[:, None] * np.ones((1, 3), np.int32)  # row r says r
    arrays = {"txt_ids": ids, "txt_mask": np.ones((8, 3), bool), "row": np.arange(8)}

    def fn(params, batch):  # "right" when the text names the row itself
        hit = (batch["txt_ids"][:, 0] == batch["row"]).sum()
        return {"fused_acc/num": hit, "fused_acc/den": 8, "global_acc/num": 8}

    got = train._shuffled_text_sums(jax.jit(fn), None, arrays, mesh)
    assert sorted(got) == ["shuffled_text_fused_acc/den", "shuffled_text_fused_acc/num"]
    assert int(got["shuffled_text_fused_acc/num"]) == 0  # every row got another row's text
    assert int(fn(None, arrays)["fused_acc/num"]) == 8
    # with the eval pass's partner instructions, those are used: rows 2 and 5 get their own
    other_ids = np.array([7, 6, 2, 4, 3, 5, 0, 1], np.int32)[:, None] * np.ones((1, 3), np.int32)
    other = {"other_txt_ids": other_ids, "other_txt_mask": np.ones((8, 3), bool)}
    got = train._shuffled_text_sums(jax.jit(fn), None, arrays, mesh, other)
    assert int(got["shuffled_text_fused_acc/num"]) == 2
