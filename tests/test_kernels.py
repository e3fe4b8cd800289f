"""The two kernel sets of models.ops compute the same model.

'cpu' uses hand-written mixed-precision einsums and the counter-hash dropout; 'accelerator'
uses plain dot_generals, bernoulli dropout and jax.nn.dot_product_attention. The two are
independent implementations of the same formulas, so with dropout off each checks the other.
The set is the process's (ops.select at a run's start, by the backend otherwise); ops.using
scopes one for a traced function.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import checkpoint, testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError
from bevbert_jax.models import bevbert as M
from bevbert_jax.models import cpu_ops, layers, ops
from bevbert_jax.pretrain.losses import reduce_loss, task_losses

TASKS = ("mlm", "hsap", "msi")


class _Under:
    """The model with every call traced afresh under one kernel set (a jitted function keeps
    the set it was traced under)."""

    def __init__(self, model, kernels: str):
        self.model, self.kernels = model, kernels

    def apply(self, *args, **kwargs):
        with ops.using(self.kernels):
            return self.model.apply(*args, **kwargs)


def _models(dtype: str):
    cfg = config_lib.load_config("tiny")
    config_lib.apply_override(cfg, "model.dtype", dtype)
    model = M.from_config(cfg, tasks=TASKS)
    return cfg, {k: _Under(model, k) for k in ops.KERNELS}


def _jit(f):
    """jit with no cache shared between kernel sets: a new function object per call site."""
    return jax.jit(lambda *a: f(*a))


@pytest.fixture(scope="module")
def fp32():
    cfg, models = _models("float32")
    params = jax.jit(lambda k: M.init_params(models["cpu"].model, cfg, k))(jax.random.key(0))
    batch = {k: jnp.asarray(v) for k, v in testing.dummy_batch(cfg, 2, 0, tasks=TASKS).items()}
    return cfg, models, params, batch


def _leaves(tree):
    return {
        jax.tree_util.keystr(p): np.asarray(v, np.float32)
        for p, v in jax.tree_util.tree_leaves_with_path(tree)
    }


def test_the_set_is_the_backends_unless_a_run_selects_one(monkeypatch):
    cfg = config_lib.load_config("tiny")
    assert cfg.model.kernels == "auto"
    monkeypatch.setattr(ops, "_chosen", None)
    assert ops.active() == "cpu"  # the tests run on the CPU backend
    assert ops.resolve("auto", backend="gpu") == "accelerator"
    assert ops.resolve("auto", backend="tpu") == "accelerator"
    assert ops.resolve("accelerator", backend="cpu") == "accelerator"
    with pytest.raises(ValueError, match="model.kernels='gpu'; use one of auto, cpu"):
        ops.resolve("gpu")
    with ops.using("accelerator"):
        assert ops.active() == "accelerator"
        assert isinstance(ops.dense(3), nn.Dense)
    assert ops.active() == "cpu" and isinstance(ops.dense(3), cpu_ops.CpuDense)
    ops.select("accelerator")
    assert ops.active() == "accelerator"  # monkeypatch restores the process's choice
    # no module carries a kernel set: a BEVBert built directly computes with the process's
    assert "kernels" not in {f.name for f in dataclasses.fields(M.BEVBert)}


def test_unknown_kernels_value_is_refused_by_the_config_checks():
    with pytest.raises(ConfigError, match=r"model.kernels='cuda'; use one of auto, cpu, accel"):
        config_lib.load_config("tiny", ["model.kernels=cuda"])


def test_a_saved_config_without_the_key_loads_and_resumes():
    cfg = config_lib.load_config("tiny")
    old = config_lib.to_json_dict(cfg)
    del old["model"]["kernels"]  # as written before the key existed
    assert config_lib.from_json_dict(old).model.kernels == "auto"
    assert checkpoint.check_same_config(old, cfg) == []
    cfg.model.kernels = "accelerator"  # a real change is still one
    with pytest.raises(ConfigError, match="model.kernels"):
        checkpoint.check_same_config(old, cfg)


@pytest.mark.parametrize("task", TASKS)
def test_fp32_forward_outputs_agree(fp32, task):
    _, models, params, batch = fp32
    a = _jit(lambda p, b: models["cpu"].apply({"params": p}, b, task))(params, batch)
    b_ = _jit(lambda p, b: models["accelerator"].apply({"params": p}, b, task))(params, batch)
    la, lb = _leaves(a), _leaves(b_)
    assert la.keys() == lb.keys() and la
    for k in la:
        np.testing.assert_allclose(la[k], lb[k], rtol=1e-5, atol=1e-5, err_msg=f"{task} {k}")


@pytest.mark.parametrize("task", (pytest.param("hsap", marks=pytest.mark.slow), "mlm"))
def test_fp32_gradients_agree(fp32, task):
    _, models, params, batch = fp32

    def loss(model):
        def f(p):
            out = model.apply({"params": p}, batch, task)
            return reduce_loss(*task_losses(task, out, batch))

        return _jit(jax.value_and_grad(f))(params)

    (va, ga), (vb, gb) = loss(models["cpu"]), loss(models["accelerator"])
    np.testing.assert_allclose(float(va), float(vb), rtol=1e-5)
    la, lb = _leaves(ga), _leaves(gb)
    scale = max(np.abs(v).max() for v in la.values())
    for k in la:
        np.testing.assert_allclose(la[k], lb[k], rtol=1e-4, atol=1e-5 * scale, err_msg=k)


def test_bf16_forward_outputs_agree_loosely():
    cfg, models = _models("bfloat16")
    params = jax.jit(lambda k: M.init_params(models["cpu"].model, cfg, k))(jax.random.key(0))
    batch = {k: jnp.asarray(v) for k, v in testing.dummy_batch(cfg, 2, 0, tasks=TASKS).items()}
    outs = [
        _leaves(_jit(lambda p, m=m: m.apply({"params": p}, batch, "hsap"))(params))
        for m in (models["cpu"], models["accelerator"])
    ]
    for k in outs[0]:
        a, b = outs[0][k], outs[1][k]
        ok = np.abs(a) < 1e8  # NEG_INF-masked logits are equal up to bf16 rounding of -1e9
        np.testing.assert_allclose(a[ok], b[ok], rtol=0.05, atol=0.05, err_msg=k)


def test_attention_kernels_agree_with_a_float64_reference():
    """Both attention paths against numpy softmax(q k^T / sqrt(dh) + bias) v in float64."""
    rng = np.random.default_rng(0)
    b, lq, lk, h, dh = 2, 3, 5, 2, 4
    q, k, v = (rng.standard_normal((b, n, h * dh)).astype(np.float32) for n in (lq, lk, lk))
    mask = np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
    bias = np.where(mask, 0.0, layers.NEG_INF).astype(np.float32)[:, None, None, :]
    qh, kh, vh = (
        x.reshape(b, -1, h, dh).transpose(0, 2, 1, 3).astype(np.float64) for x in (q, k, v)
    )
    logits = qh @ kh.transpose(0, 1, 3, 2) / np.sqrt(dh) + bias
    p = np.exp(logits - logits.max(-1, keepdims=True))
    want = ((p / p.sum(-1, keepdims=True)) @ vh).transpose(0, 2, 1, 3).reshape(b, lq, h * dh)
    for kern in ops.KERNELS:
        with ops.using(kern):
            got = ops.attention(q, k, v, jnp.asarray(bias), h, 0.1, True, None)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5, err_msg=kern)


def test_accelerator_dropout_rate():
    x = jnp.ones((200, 500), jnp.float32)
    with ops.using("accelerator"):
        y = np.asarray(ops.dropout(x, 0.25, jax.random.key(3)))
    kept = y != 0
    assert abs(kept.mean() - 0.75) < 0.01
    np.testing.assert_allclose(y[kept], 1 / 0.75, rtol=1e-6)


@pytest.mark.parametrize("dtype", (jnp.float32, jnp.bfloat16))
def test_add_bias_forward_and_bias_gradient_match_numpy(dtype):
    rng = np.random.default_rng(1)
    y = rng.standard_normal((3, 5, 7)).astype(np.float32)
    b = rng.standard_normal(7).astype(np.float32)
    w = rng.standard_normal((3, 5, 7)).astype(np.float32)
    yj, bj = jnp.asarray(y, dtype), jnp.asarray(b, dtype)
    out = cpu_ops.add_bias(yj, bj)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(yj + bj))
    gy, gb = jax.grad(
        lambda y_, b_: jnp.sum(cpu_ops.add_bias(y_, b_).astype(jnp.float32) * w), argnums=(0, 1)
    )(yj, bj)
    tol = 1e-5 if dtype == jnp.float32 else 3e-2
    np.testing.assert_allclose(np.asarray(gy, np.float32), w, rtol=tol, atol=tol)
    want = w.astype(np.float64).sum((0, 1))  # d/db sum(w * (y + b)) = sum of w over rows
    np.testing.assert_allclose(np.asarray(gb, np.float32), want, rtol=tol, atol=tol * 10)


def test_cpu_dense_has_nn_dense_params_and_outputs():
    x = jax.random.normal(jax.random.key(0), (2, 3, 6))
    with ops.using("cpu"):
        ours = ops.dense(4)
    with ops.using("accelerator"):
        flax_dense = ops.dense(4)
    p = ours.init(jax.random.key(1), x)
    q = flax_dense.init(jax.random.key(1), x)
    assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(q)
    np.testing.assert_array_equal(p["params"]["kernel"], q["params"]["kernel"])
    want = np.asarray(x) @ np.asarray(p["params"]["kernel"]) + np.asarray(p["params"]["bias"])
    np.testing.assert_allclose(np.asarray(ours.apply(p, x)), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(flax_dense.apply(p, x)), want, rtol=1e-6, atol=1e-6)
