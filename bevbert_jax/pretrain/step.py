"""The train state, its sharded initialisation, and one jitted train step per task.

big_vision style: the state's shapes come from ``jax.eval_shape`` of the init, their shardings
from the mesh and ``cfg.mesh.param_rules`` (:mod:`bevbert_jax.parallel`), and only then is
anything allocated, by the init jitted with those ``out_shardings``. The step
``(state, batch, rng) -> (state, metrics)`` is jitted with explicit in/out shardings (state by
the rules, batch over ``data``, rng and metrics replicated), the state donated, the dropout rng
``fold_in(rng, state.step)`` (a pure function of the run's seed and the step, on every host).
Its loss is ``reduce_loss(*task_losses(task, model(batch, task), batch))`` over the GLOBAL
batch: XLA sums numerator and denominator over the data axis before dividing, so the result does
not depend on the number of devices.

:class:`TrainSteps` holds one jitted step per task and makes each on first use, so a run of
mixed tasks compiles every task exactly once (``traces`` counts how often each was traced).

Where a run's parameters come from (the loop does 1 and 2; :func:`init_train_state` 3 and 4):
  1. the workdir's latest checkpoint (resume, optimiser state and step included);
  2. a named full checkpoint;
  3. params-only init: ``ckpt.init``, a state dict in the authors' LXMERT layout
     (``model_LXRT.pth``, or ``.npz`` of the same names), converted with
     :func:`bevbert_jax.convert.from_torch` (``source='lxmert'``) on top of a fresh init, which
     keeps everything LXMERT lacks (panorama encoder, map embeddings, HSAP/MSI heads); a fresh
     optimiser state and step 0;
  4. scratch: the fresh init.
"""

from __future__ import annotations

import collections
import logging
import os
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from bevbert_jax import parallel, registry
from bevbert_jax.errors import DataError
from bevbert_jax.models import bevbert
from bevbert_jax.pretrain.losses import reduce_loss, task_losses
from bevbert_jax.pretrain.optim import lr_schedule, make_optimizer

log = logging.getLogger(__name__)


@flax.struct.dataclass
class TrainState:
    """Everything a step updates: ``params``, ``opt_state`` (optax) and ``step`` (int32 [])."""

    params: Any
    opt_state: Any
    step: jax.Array


def _init_fn(cfg, model, tx):
    def init(rng):
        params = bevbert.init_params(model, cfg, rng)
        return TrainState(params=params, opt_state=tx.init(params), step=jnp.zeros((), jnp.int32))

    return init


def state_shapes(cfg, model, tx=None) -> TrainState:
    """The train state's ShapeDtypeStructs, from ``jax.eval_shape`` of its init (no
    allocation, no FLOPs)."""
    tx = make_optimizer(cfg) if tx is None else tx
    return jax.eval_shape(_init_fn(cfg, model, tx), jax.random.key(0))


def state_shardings(cfg, model, mesh, tx=None) -> TrainState:
    """The sharding of every leaf of the train state, from ``jax.eval_shape`` (no allocation)."""
    shapes = state_shapes(cfg, model, tx)
    return parallel.tree_shardings(mesh, shapes, parallel.rules_from_config(cfg))


def init_train_state(
    cfg, model, mesh, rng: jax.Array, tx=None, shardings: TrainState | None = None
) -> TrainState:
    """A sharded train state: the fresh init, or ``ckpt.init`` converted on top of it.

    Args:
      cfg: the experiment config (model, optim, schedule, mesh, ckpt.init).
      model: ``bevbert.from_config(cfg)``.
      mesh: :func:`bevbert_jax.parallel.make_mesh`.
      rng: key of the fresh init.
      tx: the optimiser (default :func:`make_optimizer`).
      shardings: :func:`state_shardings` if already computed.

    Raises:
      DataError: ``ckpt.init`` is missing, unreadable or does not fit the config.
    """
    tx = make_optimizer(cfg) if tx is None else tx
    path = str(cfg.ckpt.init)
    state_dict = load_state_dict(path) if path else None  # a bad path fails before any work
    if shardings is None:
        shardings = state_shardings(cfg, model, mesh, tx)
    state = jax.jit(
        _init_fn(cfg, model, tx), in_shardings=parallel.replicated(mesh), out_shardings=shardings
    )(rng)
    if state_dict is None:
        return state
    params, report = convert_init(cfg, model, state_dict, jax.device_get(state.params))
    log.info(
        "ckpt.init %s: %d params loaded, %d kept at init",
        path,
        len(report.loaded),
        len(report.missing),
    )
    params = jax.device_put(params, shardings.params)
    return jax.jit(
        lambda p: TrainState(params=p, opt_state=tx.init(p), step=jnp.zeros((), jnp.int32)),
        in_shardings=(shardings.params,),
        out_shardings=shardings,
        donate_argnums=0,
    )(params)


def load_state_dict(path: str) -> dict[str, np.ndarray]:
    """A ``.pth``/``.pt`` (torch) or ``.npz`` state dict as ``{name: numpy array}``."""
    from bevbert_jax import convert  # noqa: PLC0415

    if path.endswith(".npz"):
        if not os.path.isfile(path):
            raise DataError(
                f"ckpt.init={path!r}: file not found; give a .pth/.pt/.npz state "
                "dict in the LXMERT layout, or '' to start from scratch"
            )
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if not path.endswith((".pth", ".pt")):
        raise DataError(f"ckpt.init={path!r}: expected a .pth, .pt or .npz state dict")
    sd, notes = convert.load_torch_file(path)
    for n in notes:
        log.info("%s", n)
    return sd


def convert_init(cfg, model, state_dict, fresh_params):
    """An LXMERT state dict (:func:`load_state_dict` of ``ckpt.init``) mapped onto our params,
    everything it lacks taken from ``fresh_params``.

    Returns:
      (params as numpy, :class:`bevbert_jax.convert.ConversionReport`).
    """
    from bevbert_jax import convert  # noqa: PLC0415

    return convert.from_torch(
        state_dict, cfg, source="lxmert", init_params=fresh_params, tasks=tuple(model.tasks)
    )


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
      cfg, model, mesh: as for :func:`init_train_state`.
      task: a task of the model (aliases accepted).
      tx: the optimiser the state was made with (default :func:`make_optimizer`).
      shardings: :func:`state_shardings` (computed when None).
      on_trace: called with the task each time the step is traced (recompile guard).

    Returns:
      A jitted function: ``state`` (donated), ``batch`` ``{name: [B, ...]}`` over ``data``,
      ``rng`` the run's key (replicated); metrics ``loss``, ``grad_norm`` (before clipping)
      and ``lr`` (of this update), float32 scalars.
    """
    task = registry.canonical_task(task)
    tx = make_optimizer(cfg) if tx is None else tx
    if shardings is None:
        shardings = state_shardings(cfg, model, mesh, tx)
    schedule = lr_schedule(cfg)

    def step(state: TrainState, batch: dict, rng: jax.Array):
        if on_trace is not None:
            on_trace(task)
        rng = jax.random.fold_in(rng, state.step)

        def loss_fn(params):
            out = model.apply({"params": params}, batch, task, False, rngs={"dropout": rng})
            return reduce_loss(*task_losses(task, out, batch))

        loss, grads = jax.value_and_grad(loss_fn)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        new = TrainState(
            params=optax.apply_updates(state.params, updates),
            opt_state=opt_state,
            step=state.step + 1,
        )
        metrics = {
            "loss": loss,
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


class TrainSteps:
    """The jitted step of every task, each made (and compiled) once for the whole run.

    ``steps(task, state, batch, rng)`` runs one step; ``traces[task]`` counts its traces (1
    after any number of steps of fixed-shape batches).
    """

    def __init__(self, cfg, model, mesh, tx=None):
        self.cfg, self.model, self.mesh = cfg, model, mesh
        self.tx = make_optimizer(cfg) if tx is None else tx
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
        """:func:`init_train_state` with these steps' optimiser and shardings."""
        return init_train_state(self.cfg, self.model, self.mesh, rng, self.tx, self.shardings)

    def __call__(self, task: str, state: TrainState, batch: dict, rng: jax.Array):
        return self.get(task)(state, batch, rng)
