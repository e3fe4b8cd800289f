"""The device mesh and the shardings of parameters, optimiser state and batches.

One :class:`jax.sharding.Mesh` with axes ``('data', 'model')`` spans every device of every
process (``jax.devices()``); its sizes come from ``cfg.mesh`` (-1 = the rest). Batches are split
over ``data`` (:func:`batch_sharding`); parameters follow ``cfg.mesh.param_rules``, a list of
``(regex, spec)`` pairs matched against each parameter's '/'-joined path
(``text/layer_0/attn/query/kernel``), the first full match winning. A spec is a
PartitionSpec-like tuple (``()`` = replicated, ``(None, 'model')`` = the last of two dimensions
over ``model``); the default ``((".*", ()),)`` replicates everything (plain data parallelism).
Optimiser state takes the sharding of the parameter it mirrors (:func:`tree_shardings` reads
the parameter path out of the state's key path), so rules written for params cover it too.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bevbert_jax import config_checks
from bevbert_jax.config_lib import ConfigError

AXES = config_checks.MESH_AXES  # ('data', 'model')
REPLICATED_RULES = ((".*", ()),)


def make_mesh(cfg, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """The ``('data', 'model')`` mesh of ``cfg.mesh`` over ``devices`` (default: all devices of
    all processes).

    Raises:
      ConfigError: the axes' product is not the device count, or ``batch_size`` does not split
        over the data axis (the message names the keys to change).
    """
    devices = list(jax.devices() if devices is None else devices)
    problems = config_checks.mesh_problems(cfg, len(devices))
    if problems:
        raise ConfigError("invalid mesh:\n  " + "\n  ".join(problems))
    shape = config_checks.mesh_shape(cfg, len(devices))
    return Mesh(np.asarray(devices, dtype=object).reshape(shape), AXES)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis over ``data``, the rest whole."""
    return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _path_name(path) -> str:
    """'/'-joined dict keys of a key path (``mu`` / tuple indices of optimiser states dropped)."""
    return "/".join(str(k.key) for k in path if isinstance(k, jax.tree_util.DictKey))


def _spec_for(name: str, shape: tuple[int, ...], rules, mesh: Mesh) -> P:
    for regex, spec in rules:
        if re.fullmatch(regex, name):
            spec = tuple(tuple(s) if isinstance(s, list) else s for s in spec)
            if len(spec) > len(shape):
                raise ConfigError(f"mesh.param_rules: {regex!r} -> {spec} has more entries than "
                                  f"{name} has dimensions {shape}")
            for dim, entry in zip(shape, spec):
                axes = entry if isinstance(entry, tuple) else (entry,)
                size = int(np.prod([mesh.shape[a] for a in axes if a is not None]))
                if dim % size:
                    raise ConfigError(f"mesh.param_rules: {regex!r} -> {spec} splits {name} "
                                      f"{shape} over {size} devices, which does not divide "
                                      f"{dim}; change the rule or the mesh")
            return P(*spec)
    raise ConfigError(f"mesh.param_rules match no rule for {name}; end the list with "
                      "('.*', ()) to replicate the rest")


def tree_shardings(mesh: Mesh, shapes, rules=REPLICATED_RULES):
    """A NamedSharding per leaf of ``shapes`` (arrays or ShapeDtypeStructs): by the rules for a
    leaf under dict keys (params, or an optimiser state's params-shaped ``mu``/``nu``),
    replicated for the rest (step counters)."""

    def one(path, x):
        name, shape = _path_name(path), tuple(x.shape)
        if not name or not shape:
            return replicated(mesh)
        return NamedSharding(mesh, _spec_for(name, shape, rules, mesh))

    return jax.tree_util.tree_map_with_path(one, shapes)


def param_shardings(mesh: Mesh, params_shape, rules=REPLICATED_RULES):
    """The sharding of every parameter: the first rule whose regex fully matches its
    '/'-joined path (ConfigError when none does or a spec does not fit the shape)."""
    return tree_shardings(mesh, params_shape, rules)


def rules_from_config(cfg):
    """``cfg.mesh.param_rules`` as a tuple of ``(regex, spec tuple)`` pairs."""
    return tuple((str(r), tuple(s)) for r, s in cfg.mesh.param_rules)
