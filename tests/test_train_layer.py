"""The shared training layer on hand-computed values: one update of a known loss, the best
rule's file, and the loops' log/eval steps."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from bevbert_jax import parallel
from bevbert_jax.train import best as best_lib
from bevbert_jax.train import loop
from bevbert_jax.train.state import state_of
from bevbert_jax.train.update import make_update_step


def test_the_update_step_is_one_optimiser_update_of_the_stage_loss():
    mesh = Mesh(np.array(jax.devices()[:2]).reshape(2, 1), ("data", "model"))
    tx = optax.sgd(0.25)
    state = state_of({"w": jnp.array([1.0, -2.0])}, tx)
    shardings = jax.tree.map(lambda _: parallel.replicated(mesh), state)
    state = jax.device_put(state, shardings)  # as the sharded init makes it
    traces = []

    def loss_fn(params, batch, rng):  # sum(w^2) * mean(x): with x = 1, grad = 2 w
        loss = jnp.sum(params["w"] ** 2) * jnp.mean(batch["x"])
        return loss, {"twice": 2 * loss}

    step = make_update_step(
        loss_fn, tx, lambda k: 0.25 + 0 * k, mesh, shardings, on_trace=lambda: traces.append(1)
    )
    batch = {"x": jnp.ones((2,), jnp.float32)}
    state, m = step(state, batch, jax.random.key(0))
    np.testing.assert_allclose(np.asarray(state.params["w"]), [0.5, -1.0])  # w - 0.25 * 2 w
    assert int(state.step) == 1
    assert sorted(m) == ["grad_norm", "loss", "lr", "twice"]
    np.testing.assert_allclose(float(m["loss"]), 5.0)
    np.testing.assert_allclose(float(m["twice"]), 10.0)
    np.testing.assert_allclose(float(m["grad_norm"]), math.sqrt(4.0 + 16.0), rtol=1e-6)
    np.testing.assert_allclose(float(m["lr"]), 0.25)
    state, m = step(state, batch, jax.random.key(0))
    np.testing.assert_allclose(float(m["loss"]), 1.25)
    assert len(traces) == 1  # no recompile


def test_best_json_keeps_the_value_of_its_own_metric(tmp_path):
    assert best_lib.best_so_far(tmp_path, "eval/a") is None
    best_lib.write_best(tmp_path, "eval/a", 0.5, 7)
    assert json.loads((tmp_path / "best.json").read_text()) == {
        "metric": "eval/a",
        "value": 0.5,
        "step": 7,
    }
    assert best_lib.best_so_far(tmp_path, "eval/a") == 0.5
    assert best_lib.best_so_far(tmp_path, "eval/b") is None  # another metric starts afresh
    keeper = best_lib.Best(tmp_path, "eval/a", "max")
    assert keeper.value == 0.5
    assert not keeper.offer(0.4, None, None, 8)  # worse: nothing gathered or written
    assert not keeper.offer(None, None, None, 8)
    assert best_lib.best_so_far(tmp_path, "eval/a") == 0.5


def test_log_and_eval_steps():
    assert [d for d in range(1, 8) if loop.log_due(d, 3, 7)] == [3, 6, 7]
    assert [d for d in range(1, 8) if loop.eval_due(d, 3, 7)] == [3, 6, 7]
    assert not any(loop.eval_due(d, 0, 7) for d in range(1, 8))  # eval.every=0: never
