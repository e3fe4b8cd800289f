"""The train state of both stages: its init, its abstract (shapes + shardings) form, and the
sharded initial state, fresh or with an LXMERT / torch state dict converted on top.

big_vision style: the state's shapes come from ``jax.eval_shape`` of the init, their shardings
from the mesh and ``cfg.mesh.param_rules`` (:mod:`bevbert_jax.parallel`), and only then is
anything allocated, by the init jitted with those ``out_shardings``.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax import convert, parallel
from bevbert_jax.errors import DataError
from bevbert_jax.models import bevbert
from bevbert_jax.train.optim import OptimSpec, make_optimizer

log = logging.getLogger(__name__)


@flax.struct.dataclass
class TrainState:
    """Everything a step updates: ``params``, ``opt_state`` (optax) and ``step`` (int32 [])."""

    params: Any
    opt_state: Any
    step: jax.Array


def state_of(params, tx) -> TrainState:
    """``params`` with a fresh optimiser state, at step 0."""
    return TrainState(params=params, opt_state=tx.init(params), step=jnp.zeros((), jnp.int32))


def init_fn(cfg, model, tx):
    """``rng -> TrainState``: the model's fresh init with a fresh optimiser state."""

    def init(rng):
        return state_of(bevbert.init_params(model, cfg, rng), tx)

    return init


def state_shapes(cfg, model, tx=None) -> TrainState:
    """The train state's ShapeDtypeStructs, from ``jax.eval_shape`` of its init (no
    allocation, no FLOPs)."""
    tx = make_optimizer(OptimSpec.from_config(cfg)) if tx is None else tx
    return jax.eval_shape(init_fn(cfg, model, tx), jax.random.key(0))


def state_shardings(cfg, model, mesh, tx=None) -> TrainState:
    """The sharding of every leaf of the train state, from ``jax.eval_shape`` (no allocation)."""
    shapes = state_shapes(cfg, model, tx)
    return parallel.tree_shardings(mesh, shapes, parallel.rules_from_config(cfg))


def abstract_state(cfg, model, tx, shardings) -> TrainState:
    """The train state's ShapeDtypeStructs with their shardings (what a restore fills)."""
    return jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
        state_shapes(cfg, model, tx),
        shardings,
    )


def fresh_state(cfg, model, mesh, rng: jax.Array, tx, shardings) -> TrainState:
    """The fresh init, allocated straight into ``shardings``."""
    return jax.jit(
        init_fn(cfg, model, tx), in_shardings=parallel.replicated(mesh), out_shardings=shardings
    )(rng)


def state_from_params(params, tx, shardings, donate: bool = False) -> TrainState:
    """A sharded state of ``params`` (already placed by ``shardings.params``) with a fresh
    optimiser state at step 0."""
    return jax.jit(
        lambda p: state_of(p, tx),
        in_shardings=(shardings.params,),
        out_shardings=shardings,
        donate_argnums=0 if donate else (),
    )(params)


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
    tx = make_optimizer(OptimSpec.from_config(cfg)) if tx is None else tx
    path = str(cfg.ckpt.init)
    state_dict = load_state_dict(path) if path else None  # a bad path fails before any work
    if shardings is None:
        shardings = state_shardings(cfg, model, mesh, tx)
    state = fresh_state(cfg, model, mesh, rng, tx, shardings)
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
    return state_from_params(params, tx, shardings, donate=True)


def load_state_dict(path: str, what: str = "ckpt.init") -> dict[str, np.ndarray]:
    """A torch (``.pth``/``.pt``, or the authors' suffix-less ``ckpts/r2r_best``) or ``.npz``
    state dict as ``{name: numpy array}``; ``what`` names the setting in messages."""
    if not os.path.isfile(path):
        raise DataError(
            f"{what}={path!r}: file not found; give a .pth/.pt/.npz state dict"
            + (" in the LXMERT layout, or '' to start from scratch" if what == "ckpt.init" else "")
        )
    if path.endswith(".npz"):
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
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
    return convert.from_torch(
        state_dict, cfg, source="lxmert", init_params=fresh_params, tasks=tuple(model.tasks)
    )
