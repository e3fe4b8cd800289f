"""Data parallelism on the 8 fake CPU devices conftest.py sets up: a batch sharded over a
'data' mesh axis with replicated params gives the single-device results (forward, dropout,
gradients) and compiles once."""

from __future__ import annotations

import chex
import jax
import numpy as np
import optax
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.models import bevbert as M

TASKS = ("mlm", "hsap", "msi")


@pytest.fixture(scope="module")
def setup():
    devices = jax.devices()
    if len(devices) < 8:
        pytest.skip(f"needs 8 devices (conftest.py fakes 8 CPU devices); found {len(devices)}")
    mesh = Mesh(np.array(devices[:8]), ("data",))
    cfg = config_lib.load_config("tiny", {"model.vocab_size": 300})
    model = M.from_config(cfg, tasks=TASKS)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(0))
    batch = testing.dummy_batch(cfg, 8, 3, tasks=TASKS)
    one = devices[0]
    single = dict(params=jax.device_put(params, one), batch=jax.device_put(batch, one))
    sharded = dict(
        params=jax.device_put(params, NamedSharding(mesh, P())),
        batch=jax.device_put(batch, NamedSharding(mesh, P("data"))),
    )
    return dict(cfg=cfg, model=model, mesh=mesh, single=single, sharded=sharded, raw=batch)


def test_inputs_are_laid_out_as_asked(setup):
    b = setup["sharded"]["batch"]["pano_feats"]
    assert len(b.sharding.device_set) == 8
    assert {s.data.shape[0] for s in b.addressable_shards} == {1}  # one sample per device
    p = jax.tree_util.tree_leaves(setup["sharded"]["params"])[0]
    assert all(s.data.shape == p.shape for s in p.addressable_shards)  # replicated


def test_sharded_forward_equals_single_device(setup):
    model = setup["model"]

    def fwd(p, b):
        return {t: model.apply({"params": p}, b, t) for t in ("hsap", "mlm")}

    ref = jax.device_get(jax.jit(fwd)(setup["single"]["params"], setup["single"]["batch"]))
    out = jax.jit(fwd)(setup["sharded"]["params"], setup["sharded"]["batch"])
    fused = out["hsap"]["fused_logits"]
    assert len(fused.sharding.device_set) == 8  # the result stays sharded over the batch
    assert fused.addressable_shards[0].data.shape == (1, fused.shape[1])
    chex.assert_trees_all_close(jax.device_get(out), ref, rtol=1e-5, atol=1e-5)


def test_sharded_training_step_equals_single_device_and_compiles_once(setup):
    """Dropout masks are a function of (key, global index), so sharding cannot change them;
    the gradient all-reduce over the data axis gives the single-device gradients."""
    model = setup["model"].clone(dropout=0.2, attention_dropout=0.1, feat_dropout=0.1)

    def step(p, b, k):
        def loss(q):
            h = model.apply({"params": q}, b, "hsap", False, rngs={"dropout": k})
            return optax.softmax_cross_entropy_with_integer_labels(
                h["fused_logits"], b["hsap_target"]
            ).mean()

        return jax.value_and_grad(loss)(p)

    counted = jax.jit(chex.assert_max_traces(step, n=1))
    key = jax.random.key(4)
    v0, g0 = jax.device_get(jax.jit(step)(setup["single"]["params"], setup["single"]["batch"], key))
    v1, g1 = counted(setup["sharded"]["params"], setup["sharded"]["batch"], key)
    leaf = jax.tree_util.tree_leaves(g1)[0]
    assert len(leaf.sharding.device_set) == 8 and leaf.sharding.is_fully_replicated
    v1, g1 = jax.device_get((v1, g1))
    np.testing.assert_allclose(v1, v0, rtol=1e-5)
    # float32 sums in another order: equal to 1e-5 of each leaf's largest gradient (key
    # biases, whose true gradient is 0 under the softmax, to 1e-7 of the largest overall)
    scale = max(float(np.abs(x).max()) for x in jax.tree_util.tree_leaves(g0))
    assert scale > 0
    for path, a in jax.tree_util.tree_leaves_with_path(g1):
        b = g0
        for k in path:
            b = b[k.key]
        np.testing.assert_allclose(
            a,
            b,
            rtol=0,
            atol=1e-5 * np.abs(b).max() + 1e-7 * scale,
            err_msg=jax.tree_util.keystr(path),
        )
    # a second batch (new values, same layout): no retrace
    other = jax.device_put(
        testing.dummy_batch(setup["cfg"], 8, 9, tasks=TASKS),
        NamedSharding(setup["mesh"], P("data")),
    )
    v2, _ = counted(setup["sharded"]["params"], other, jax.random.key(5))
    assert np.isfinite(float(v2)) and float(v2) != float(v1)
    chex.clear_trace_counter()
