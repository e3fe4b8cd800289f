"""The device mesh and the shardings of parameters, optimiser state and batches.

One :class:`jax.sharding.Mesh` with axes ``('data', 'model')`` spans every device of every
process (``jax.devices()``); its sizes come from ``cfg.mesh`` (-1 = the rest). Batches are split
over ``data`` (:func:`batch_sharding`); parameters follow ``cfg.mesh.param_rules``, a list of
``(regex, spec)`` pairs matched against each parameter's '/'-joined path
(``text/layer_0/attn/query/kernel``), the first full match winning. A spec is a
PartitionSpec-like tuple (``()`` = replicated, ``(None, 'model')`` = the last of two dimensions
over ``model``) or the string ``'fsdp'``; the default ``((".*", ()),)`` replicates everything
(plain data parallelism).

``'fsdp'`` (fully sharded data parallel, the preset ``configs/common.PARAM_RULES['fsdp']``, e.g.
``configs/r2r_pretrain.py:sharding=fsdp``) splits each parameter of at least
``cfg.mesh.fsdp_min_size`` elements over the ``data`` axis along its largest dimension that the
axis size divides, and replicates the rest (biases, LayerNorms, small tables). Parameters and
AdamW moments then take 1 / ``data`` of the memory per device; XLA gathers a kernel where the
step uses it and reduce-scatters its gradient, so the losses are those of replicated
parameters up to float summation order.
Optimiser state takes the sharding of the parameter it mirrors (:func:`tree_shardings` reads
the parameter path out of the state's key path), so rules written for params cover it too.

Multi-host runs start every process with :func:`initialize_distributed` before anything touches
a device (``bevbert-jax pretrain`` does); after it ``jax.devices()`` lists the devices of every
process and the same mesh code spans them all.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import overlays as common
from bevbert_jax.errors import ConfigError, LaunchError

# ---- multi-host start ------------------------------------------------------------------------

COORDINATOR_ENV = "BEVBERT_COORDINATOR"  # host:port of process 0's coordinator service
NUM_PROCESSES_ENV = "BEVBERT_NUM_PROCESSES"
PROCESS_ID_ENV = "BEVBERT_PROCESS_ID"
DISTRIBUTED_ENV = "BEVBERT_DISTRIBUTED"  # 1: jax.distributed.initialize() auto-detects; 0: never


def _int_env(env: Mapping[str, str], name: str) -> int:
    value = env.get(name)
    if value is None or not value.strip():
        raise LaunchError(
            f"{COORDINATOR_ENV} is set but {name} is not; set {NUM_PROCESSES_ENV} "
            f"(the number of processes) and {PROCESS_ID_ENV} (0 .. n-1) too"
        )
    try:
        return int(value)
    except ValueError:
        raise LaunchError(f"{name}={value!r} is not an integer") from None


def distributed_request(environ: Mapping[str, str] | None = None) -> dict | None:
    """What the environment asks :func:`initialize_distributed` for, without starting anything.

    Returns:
      ``None`` for a single-process run, else the keyword arguments for
      ``jax.distributed.initialize`` (``{}`` = let jax detect the cluster), in this order:

      1. ``BEVBERT_DISTRIBUTED=0``: ``None`` (never initialise, whatever else is set).
      2. ``BEVBERT_COORDINATOR=host:port`` with ``BEVBERT_NUM_PROCESSES`` and
         ``BEVBERT_PROCESS_ID``: those, explicitly (any cluster, or processes on one machine).
      3. ``BEVBERT_DISTRIBUTED=1``: ``{}`` (jax's detection: SLURM, Open MPI, Cloud TPU, ...).
      4. SLURM with ``SLURM_NTASKS`` > 1 (one task per host, ``srun``): ``{}``.
      5. Otherwise ``None``. A TPU pod slice needs nothing: every worker runs the same command
         and the TPU runtime connects them (``jax.process_count()`` is then the worker count).

    Raises:
      LaunchError: incomplete or malformed variables.
    """
    env = os.environ if environ is None else environ
    flag = env.get(DISTRIBUTED_ENV, "").strip().lower()
    if flag not in ("", "0", "1", "false", "true", "no", "yes"):
        raise LaunchError(
            f"{DISTRIBUTED_ENV}={env[DISTRIBUTED_ENV]!r}: use 1 (initialise, "
            "auto-detecting the cluster) or 0 (single process)"
        )
    if flag in ("0", "false", "no"):
        return None
    coordinator = env.get(COORDINATOR_ENV, "").strip()
    if coordinator:
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LaunchError(
                f"{COORDINATOR_ENV}={coordinator!r} is not host:port "
                "(e.g. 10.0.0.1:12345, the address of process 0)"
            )
        n = _int_env(env, NUM_PROCESSES_ENV)
        pid = _int_env(env, PROCESS_ID_ENV)
        if n < 1 or not 0 <= pid < n:
            raise LaunchError(
                f"{PROCESS_ID_ENV}={pid} with {NUM_PROCESSES_ENV}={n}: the id "
                "must be in 0 .. n-1 and n at least 1"
            )
        return dict(coordinator_address=coordinator, num_processes=n, process_id=pid)
    for name in (NUM_PROCESSES_ENV, PROCESS_ID_ENV):
        if env.get(name, "").strip():
            raise LaunchError(
                f"{name} is set but {COORDINATOR_ENV} is not; set it to host:port "
                "of process 0 (or unset both for a single-process run)"
            )
    if flag in ("1", "true", "yes"):
        return {}
    tasks = env.get("SLURM_NTASKS", "").strip()
    if tasks.isdigit() and int(tasks) > 1:
        return {}
    return None


def initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
    """Starts ``jax.distributed`` when the environment asks for it (:func:`distributed_request`);
    a no-op on a single host and when it is already initialised. Call it before anything uses
    a jax device. Returns whether this process is part of a multi-process run it started.

    Raises:
      LaunchError: malformed variables, or ``jax.distributed.initialize`` failed (coordinator
        unreachable, another process missing past the timeout); one line naming the settings.
    """
    request = distributed_request(environ)
    if request is None:
        return False
    if jax.distributed.is_initialized():
        return True
    try:
        jax.distributed.initialize(**request)
    except Exception as e:  # jax raises RuntimeError / XlaRuntimeError / ValueError
        what = ", ".join(f"{k}={v}" for k, v in request.items())
        call = f"jax.distributed.initialize({what})" + ("" if what else " (cluster detection)")
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise LaunchError(f"{call} failed: {first}") from None
    return True


# ---- meshes and shardings -----------------------------------------------------------------------

AXES = config_checks.MESH_AXES  # ('data', 'model')
REPLICATED_RULES = common.PARAM_RULES["replicate"]


@dataclasses.dataclass(frozen=True)
class Fsdp:
    """The ``'fsdp'`` spec of a rule: split a parameter of at least ``min_size`` elements over
    ``axis`` along its largest dimension the axis size divides (the first such of equal
    ones); replicate it when it is smaller or no dimension divides."""

    min_size: int = common.FSDP_MIN_SIZE
    axis: str = "data"

    def spec(self, shape: tuple[int, ...], mesh: Mesh) -> P:
        n = int(mesh.shape[self.axis])
        if n == 1 or int(np.prod(shape)) < self.min_size:
            return P()
        fits = [i for i, d in enumerate(shape) if d % n == 0]
        if not fits:
            return P()
        best = max(fits, key=lambda i: (shape[i], -i))
        return P(*[self.axis if i == best else None for i in range(len(shape))])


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
    # Auto axes: the shardings are given per array (jax.make_mesh's default is Explicit)
    return jax.make_mesh(shape, AXES, (AxisType.Auto,) * len(AXES), devices=devices)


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
            if spec == common.FSDP_SPEC:
                spec = Fsdp()
            if isinstance(spec, Fsdp):
                return spec.spec(shape, mesh)
            spec = tuple(tuple(s) if isinstance(s, list) else s for s in spec)
            if len(spec) > len(shape):
                raise ConfigError(
                    f"mesh.param_rules: {regex!r} -> {spec} has more entries than "
                    f"{name} has dimensions {shape}"
                )
            for dim, entry in zip(shape, spec):
                axes = entry if isinstance(entry, tuple) else (entry,)
                size = int(np.prod([mesh.shape[a] for a in axes if a is not None]))
                if dim % size:
                    raise ConfigError(
                        f"mesh.param_rules: {regex!r} -> {spec} splits {name} "
                        f"{shape} over {size} devices, which does not divide "
                        f"{dim}; change the rule or the mesh"
                    )
            return P(*spec)
    raise ConfigError(
        f"mesh.param_rules match no rule for {name}; end the list with "
        "('.*', ()) to replicate the rest"
    )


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
    """``cfg.mesh.param_rules`` as a tuple of ``(regex, spec)`` pairs, a spec being a tuple or
    an :class:`Fsdp` (``'fsdp'`` with ``cfg.mesh.fsdp_min_size``)."""
    fsdp = Fsdp(min_size=int(cfg.mesh.get("fsdp_min_size", common.FSDP_MIN_SIZE)))
    return tuple(
        (str(r), fsdp if s == common.FSDP_SPEC else tuple(s)) for r, s in cfg.mesh.param_rules
    )
