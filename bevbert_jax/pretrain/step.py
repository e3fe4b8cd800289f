"""Pre-training's loss and its jitted train step per task.

A task's loss is ``reduce_loss(*task_losses(task, model(batch, task), batch))`` over the GLOBAL
batch: XLA sums numerator and denominator over the data axis before dividing, so the result does
not depend on the number of devices. :func:`make_train_step` turns it into the shared update
step (:func:`bevbert_jax.train.update.make_update_step`: explicit shardings, state donated,
dropout rng folded with the step); the train state, its shardings and its initialisation are
:mod:`bevbert_jax.train.state`'s, where a run starts from :mod:`bevbert_jax.train.start`'s.

:class:`TrainSteps` holds one jitted step per task and makes each on first use, so a run of
mixed tasks compiles every task exactly once (``traces`` counts how often each was traced).
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable

import jax

from bevbert_jax.config import names as registry
from bevbert_jax.pretrain.losses import reduce_loss, task_losses
from bevbert_jax.train.optim import OptimSpec, lr_schedule, make_optimizer
from bevbert_jax.train.state import TrainState, init_train_state, state_shardings
from bevbert_jax.train.update import make_update_step


def task_loss(model, task: str, params, batch: dict, rng: jax.Array):
    """``(loss [], {})``: one task's loss of a batch, dropout on with ``rng``."""
    out = model.apply({"params": params}, batch, task, False, rngs={"dropout": rng})
    return reduce_loss(*task_losses(task, out, batch)), {}


def make_train_step(
    cfg,
    model,
    mesh,
    task: str,
    tx=None,
    shardings: TrainState | None = None,
    on_trace: Callable[[str], None] | None = None,
):
    """One task's jitted train step ``(state, batch, rng) -> (state, metrics)``.

    Args:
      cfg, model, mesh: as for :func:`bevbert_jax.train.state.init_train_state`.
      task: a task of the model (aliases accepted).
      tx: the optimiser the state was made with (default :func:`make_optimizer`).
      shardings: :func:`bevbert_jax.train.state.state_shardings` (computed when None).
      on_trace: called with the task each time the step is traced (recompile guard).

    Returns:
      A jitted function: ``state`` (donated), ``batch`` ``{name: [B, ...]}`` over ``data``,
      ``rng`` the run's key (replicated); metrics ``loss``, ``grad_norm`` (before clipping)
      and ``lr`` (of this update), float32 scalars.
    """
    task = registry.canonical_task(task)
    spec = OptimSpec.from_config(cfg)
    tx = make_optimizer(spec) if tx is None else tx
    if shardings is None:
        shardings = state_shardings(cfg, model, mesh, tx)
    schedule = lr_schedule(spec)
    trace = None if on_trace is None else functools.partial(on_trace, task)
    return make_update_step(
        functools.partial(task_loss, model, task), tx, schedule, mesh, shardings, on_trace=trace
    )


class TrainSteps:
    """The jitted step of every task, each made (and compiled) once for the whole run.

    ``steps(task, state, batch, rng)`` runs one step; ``traces[task]`` counts its traces (1
    after any number of steps of fixed-shape batches).
    """

    def __init__(self, cfg, model, mesh, tx=None):
        self.cfg, self.model, self.mesh = cfg, model, mesh
        self.tx = make_optimizer(OptimSpec.from_config(cfg)) if tx is None else tx
        self.shardings = state_shardings(cfg, model, mesh, self.tx)
        self.traces: collections.Counter[str] = collections.Counter()
        self._fns: dict[str, Callable] = {}

    def _count(self, task: str) -> None:
        self.traces[task] += 1

    def get(self, task: str) -> Callable:
        """The jitted step of ``task`` (made on first use)."""
        task = registry.canonical_task(task)
        if task not in self._fns:
            self._fns[task] = make_train_step(
                self.cfg, self.model, self.mesh, task, self.tx, self.shardings, on_trace=self._count
            )
        return self._fns[task]

    def init(self, rng: jax.Array) -> TrainState:
        """:func:`bevbert_jax.train.state.init_train_state` with these steps' optimiser and
        shardings."""
        return init_train_state(self.cfg, self.model, self.mesh, rng, self.tx, self.shardings)

    def __call__(self, task: str, state: TrainState, batch: dict, rng: jax.Array):
        return self.get(task)(state, batch, rng)
