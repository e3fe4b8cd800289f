"""The shared training layer on hand-computed values: one update of a known loss, the best
rule's file, and the loops' log/eval steps."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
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


class _CountingStage:
    """A stage whose state counts its updates; its loss after ``d`` updates is ``1 / d`` and a
    validation scores ``d``; it keeps what the loop asked of it."""

    def __init__(self):
        self.calls: list[tuple] = []

    def step(self, state, s, window):
        self.calls.append(("step", s))
        w = state["params"]["w"] + 1.0
        m = {"loss": 1.0 / w, "grad_norm": w, "lr": jnp.float32(0.1)}
        window.pending.append((s + 1, "count", m, ()))
        return {"params": {"w": w}, "step": state["step"] + 1}

    def log_values(self, window, fetched):
        self.calls.append(("log", [d for d, *_ in window.pending]))
        values = {"train/loss": float(np.mean([m["loss"] for m in fetched]))}
        return values, {"loss": values["train/loss"]}

    def evaluate(self, state, done):
        self.calls.append(("eval", done))
        return {"eval/val/count": float(done)}, None, None

    def summary(self, done, scores):
        return f"validated {done}"

    def data_state(self, done):
        return {"done": done}


def _run_counting(tmp_path, total, start=0, **overrides):
    from bevbert_jax import checkpoint
    from bevbert_jax.config import load as config_lib

    cfg = config_lib.load_config(
        "tiny",
        {
            "schedule.total_steps": total,
            "log.every": 2,
            "eval.every": 3,
            "ckpt.every": 4,
            "ckpt.max_to_keep": 0,
            "ckpt.async_save": False,
            "log.progress": False,
            **overrides,
        },
    )
    stage, said = _CountingStage(), []
    log = loop.RunLog(cfg, tmp_path, start, total)
    state = {"params": {"w": jnp.float32(start)}, "step": jnp.int32(start)}
    try:
        state = loop.run(stage, log, state, start, said.append)
    finally:
        log.close()
    with checkpoint.Checkpoints(checkpoint.checkpoint_dir(tmp_path)) as c:
        steps = c.all_steps()
    return stage, said, log, state, steps


def test_the_loop_logs_validates_and_saves_on_its_cadence(tmp_path):
    stage, said, log, state, steps = _run_counting(tmp_path, 7)
    assert float(state["params"]["w"]) == 7.0
    logs_ = [c[1] for c in stage.calls if c[0] == "log"]
    assert logs_ == [[1, 2], [3, 4], [5, 6], [7]]  # every 2 and the last
    assert [c[1] for c in stage.calls if c[0] == "eval"] == [3, 6, 7]
    assert said == ["validated 3", "validated 6", "validated 7"]
    assert steps == [4, 7]  # every 4, then the end
    assert math.isclose(log.last["train/loss"], 1 / 7, rel_tol=1e-6)
    assert log.last["eval/val/count"] == 7.0
    assert log.done_line("step").startswith("done: step 7;")
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    # the window of steps 5-6: mean of 1/5 and 1/6
    assert any(
        r.get("step") == 6 and abs(r["train/loss"] - (1 / 5 + 1 / 6) / 2) < 1e-6 for r in rows
    )


def test_a_preemption_stops_the_loop_after_its_save(tmp_path, monkeypatch):
    from orbax.checkpoint import utils as orbax_utils

    # the hosts agree to stop at step 3 (the coordination service caught a signal)
    monkeypatch.setattr(orbax_utils, "reached_preemption", lambda step: step == 3)
    stage, _, log, state, steps = _run_counting(tmp_path, 7)
    assert float(state["params"]["w"]) == 3.0 and log.preempted == 3
    assert steps == [3]  # saved there although ckpt.every is 4; nothing after
    assert "preempted: stopped after step 3 of 7" in log.done_line("step")


def test_a_preempted_command_exits_75_with_its_line(monkeypatch, capsys):
    from bevbert_jax import main
    from bevbert_jax.cli import pretrain as pretrain_cli
    from bevbert_jax.errors import Preempted

    def stopped(args):
        raise Preempted("preempted: stopped after step 3 of 7, saved; run the same command")

    monkeypatch.setattr(pretrain_cli, "run", stopped)
    assert main.main(["pretrain", "--config", "tiny", "--workdir", "W"]) == 75
    err = capsys.readouterr().err.strip()
    assert (
        err
        == "bevbert-jax pretrain: preempted: stopped after step 3 of 7, saved; run the same command"
    )


def test_run_stage_says_done_or_raises_preempted(tmp_path, monkeypatch):
    from orbax.checkpoint import utils as orbax_utils

    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import Preempted

    over = {"schedule.total_steps": 4, "log.every": 2, "eval.every": 4, "ckpt.every": 2}
    over.update({"ckpt.async_save": False, "log.progress": False})
    cfg = config_lib.load_config("tiny", over)
    state = {"params": {"w": jnp.float32(0)}, "step": jnp.int32(0)}
    said = []
    last = loop.run_stage(
        _CountingStage(), loop.RunLog(cfg, tmp_path / "a", 0, 4), state, 0, said.append, "step"
    )
    assert said[-1].startswith("done: step 4;") and math.isclose(
        last["train/loss"], (1 / 3 + 1 / 4) / 2, rel_tol=1e-6
    )
    monkeypatch.setattr(orbax_utils, "reached_preemption", lambda step: step == 1)
    with pytest.raises(Preempted, match="stopped after step 1 of 4, saved"):
        loop.run_stage(
            _CountingStage(), loop.RunLog(cfg, tmp_path / "b", 0, 4), state, 0, said.append, "step"
        )
