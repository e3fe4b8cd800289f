"""The update step of both stages: a stage's loss, its gradient and one optimiser update.

A stage supplies ``loss_fn(params, batch, rng) -> (loss, aux)``; :func:`make_update_step`
turns it into the jitted ``(state, batch, rng) -> (state, metrics)`` with explicit in/out
shardings (state by the rules, batch over ``data``, rng and metrics replicated), the state
donated and the dropout rng ``fold_in(rng, state.step)`` (a pure function of the run's seed
and the step, on every host).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from bevbert_jax import parallel
from bevbert_jax.train.state import TrainState


def make_update_step(
    loss_fn: Callable,
    tx,
    schedule: Callable,
    mesh,
    shardings: TrainState,
    on_trace: Callable[[], None] | None = None,
):
    """The jitted update ``(state, batch, rng) -> (state, metrics)``.

    Args:
      loss_fn: ``(params, batch, rng) -> (loss [], aux {name: scalar})``, differentiated in
        ``params``; ``rng`` is already folded with the step.
      tx: the optimiser the state was made with.
      schedule: its learning rate of update ``k`` (the ``lr`` metric).
      mesh: the device mesh (the batch is split over its ``data`` axis).
      shardings: the train state's shardings.
      on_trace: called each time the step is traced (recompile guard).

    Returns:
      A jitted function: ``state`` (donated), ``batch`` over ``data``, ``rng`` the run's key
      (replicated); metrics ``loss``, every ``aux`` entry, ``grad_norm`` (before clipping) and
      ``lr`` (of this update).
    """

    def step(state: TrainState, batch, rng: jax.Array):
        if on_trace is not None:
            on_trace()
        rng = jax.random.fold_in(rng, state.step)
        grad_fn = jax.value_and_grad(lambda p: loss_fn(p, batch, rng), has_aux=True)
        (loss, aux), grads = grad_fn(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        new = TrainState(
            params=optax.apply_updates(state.params, updates),
            opt_state=opt_state,
            step=state.step + 1,
        )
        metrics = {
            "loss": loss,
            **aux,
            "grad_norm": optax.tree.norm(grads),
            "lr": jnp.asarray(schedule(state.step), jnp.float32),
        }
        return new, metrics

    rep = parallel.replicated(mesh)
    return jax.jit(
        step,
        in_shardings=(shardings, parallel.batch_sharding(mesh), rep),
        out_shardings=(shardings, rep),
        donate_argnums=0,
    )
