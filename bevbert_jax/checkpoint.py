"""Training checkpoints (orbax), where a run starts from, and params-only exports.

A checkpoint is one orbax ``CheckpointManager`` step folder ``W/checkpoints/<step>/`` holding
three items: ``state`` (the train state pytree, any pytree of possibly sharded jax arrays, saved
with ``StandardSave``), ``data`` (the input pipeline's iterator state, a JSON-able dict) and
``config`` (the resolved config, ``config_lib.to_json_dict``). The step is the folder's number.
Saves are asynchronous when ``ckpt.async_save`` (orbax copies the arrays to host before
``save`` returns, so the caller may donate the state to the next step right away); call
:meth:`Checkpoints.wait_until_finished` (or ``close``) before the process exits. Restores go
straight into the shardings of an abstract target (``jax.eval_shape`` output whose leaves carry
``.sharding``), so nothing is gathered on one device.

A resumed run must have the config it was saved with, except the keys of
:data:`RESUMABLE_KEYS` (:func:`check_same_config`).

An export (:func:`export`, ``bevbert-jax export``) is a folder with ``params/`` (an orbax
``StandardSave`` of the parameters only, no optimiser state), ``config.json`` and
``manifest.json`` (format marker, step, versions, parameter count, dtype). Orbax rather than npz
because it keeps bfloat16 (npz cannot name it), the tree structure and, on restore, the target
shardings; :func:`load_export` gives numpy arrays that ``convert.to_torch`` takes as they are.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from orbax.checkpoint.checkpoint_managers import preservation_policy as keep_policy
from orbax.checkpoint.checkpoint_managers import save_decision_policy as save_policy

from bevbert_jax import config_lib, fileio, locks
from bevbert_jax.configs import base as base_configs
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.models.bevbert import count_params

CHECKPOINT_DIR = "checkpoints"  # W/checkpoints/<step>/{state,data,config}
ITEMS = ("state", "data", "config")

# Keys a resumed run may change. Each changes how often or how much the run writes, where the
# arrays are placed, or how far the run goes, never the update of one step:
#   schedule.total_steps - extends (or shortens) a run; the contract resumes a 300-step run with
#       400 (linear decay is then re-stretched from the resumed step on);
#   ckpt.every / max_to_keep / async_save - checkpoint frequency, retention, async writes;
#   ckpt.init / ckpt.resume - read only when the workdir has no checkpoint (ignored on resume);
#   log.* - log frequency and the progress bar; eval.every - validation frequency;
#   mesh.* - device layout only (orbax restores into any target sharding; sums over another
#       mesh differ within float tolerance), so a run can move to another slice;
#   model.remat - recomputes activations in the backward pass, same values.
# Not listed on purpose: batch_size, optim.*, seed, data.* (paths could point at other data;
# data.num_workers is recorded in grain's iterator state), model.dtype, eval.splits / metrics.
# The workdir itself is not part of the config, so a moved workdir resumes.
# Keys added to the config after checkpoints of earlier versions were written (the agent for
# fine-tuning and the demo; model.kernels, whose default 'auto' is the kernel set
# every earlier run used on CPU): a saved config without them resumes while they keep their
# defaults.
ADDED_KEYS: tuple[str, ...] = (
    "stage",
    "agent.*",
    "demo.*",
    "model.kernels",
    "tasks.hsap_text_repeat",
    "world.val_instructions_per_path",  # read by make-world only: the world is used as made
)

RESUMABLE_KEYS: tuple[str, ...] = (
    "schedule.total_steps",
    "ckpt.every",
    "ckpt.max_to_keep",
    "ckpt.async_save",
    "ckpt.init",
    "ckpt.resume",
    "log.*",
    "eval.every",
    "eval.max_samples",
    "mesh.*",
    "model.remat",
)

EXPORT_FORMAT = "bevbert-jax-export"
EXPORT_VERSION = 1
PARAMS_DIR, CONFIG_FILE, MANIFEST_FILE = "params", "config.json", "manifest.json"
_EXPORT_ENTRIES = {PARAMS_DIR, CONFIG_FILE, MANIFEST_FILE}


def read_error(e: Exception) -> str:
    """The first line of an orbax / tensorstore read error (they run to many lines), for a
    one-line message about a damaged checkpoint."""
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def checkpoint_dir(workdir: str | os.PathLike) -> Path:
    """Where a run in ``workdir`` keeps its checkpoints."""
    return Path(workdir) / CHECKPOINT_DIR


def _json_roundtrip(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what} must be JSON-able (dicts, lists, str, numbers): {e}") from None


@dataclasses.dataclass(frozen=True)
class Restored:
    """One restored checkpoint: the state (in the target's shardings), the iterator state, the
    saved config (a JSON dict) and the step."""

    state: Any
    data_state: dict
    config: dict
    step: int


class Checkpoints:
    """An orbax ``CheckpointManager`` over ``directory`` saving (state, data state, config).

    Args:
      directory: the checkpoint folder (:func:`checkpoint_dir` of the workdir).
      cfg: the run's config: ``ckpt.max_to_keep`` (<= 0 keeps all), ``ckpt.async_save`` and
        ``ckpt.every`` (:meth:`should_save`); its resolved form is saved in every checkpoint.
        Without it the manager is read-only (restore, list steps).
    """

    def __init__(self, directory: str | os.PathLike, cfg=None):
        self.directory = Path(directory).absolute()
        self._config = None if cfg is None else config_lib.to_json_dict(cfg)
        self._bytes: int | None = None  # the last saved state's, for a full disk's line
        if cfg is None:
            options = ocp.CheckpointManagerOptions(create=False)  # save() refuses (no cfg)
        else:
            keep = int(cfg.ckpt.max_to_keep)
            # no InitialSavePolicy: a run's first step is saved only when ckpt.every says so
            options = ocp.CheckpointManagerOptions(
                save_decision_policy=save_policy.AnySavePolicy(
                    [
                        save_policy.FixedIntervalPolicy(max(1, int(cfg.ckpt.every))),
                        save_policy.PreemptionCheckpointingPolicy(),
                    ]
                ),
                preservation_policy=(
                    keep_policy.LatestN(keep) if keep > 0 else keep_policy.PreserveAll()
                ),
                enable_async_checkpointing=bool(cfg.ckpt.async_save),
            )
        # handlers named up front so that metadata can be read before anything is restored
        self._mgr = ocp.CheckpointManager(
            self.directory,
            options=options,
            item_handlers=dict(
                state=ocp.StandardCheckpointHandler(),
                data=ocp.JsonCheckpointHandler(),
                config=ocp.JsonCheckpointHandler(),
            ),
        )

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def all_steps(self) -> list[int]:
        """Steps of the finished checkpoints, oldest first (unfinished saves are not listed)."""
        return sorted(self._mgr.all_steps())

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def should_save(self, step: int) -> bool:
        """Whether orbax's policies save ``step``: a multiple of ``ckpt.every`` or a
        preemption, after the latest checkpoint."""
        return self._mgr.should_save(int(step))

    def reached_preemption(self, step: int) -> bool:
        """Whether the hosts agreed to stop at ``step`` (the coordination service caught a
        preemption signal); the policies saved it."""
        return bool(self._mgr.reached_preemption(int(step)))

    def save(
        self, step: int, state: Any, data_state: Mapping[str, Any], *, force: bool = False
    ) -> bool:
        """Saves ``state`` and ``data_state`` (and the config) as checkpoint ``step``.

        Without ``force`` only steps that :meth:`should_save` are written; returns whether a
        save started. Every process of a multi-host run must call it with the same step.
        """
        if self._config is None:
            raise ValueError(
                f"{self.directory} was opened read-only (no cfg); pass the run's "
                "config to Checkpoints to save"
            )
        data_state = _json_roundtrip(dict(data_state), "the data iterator state")
        if not (force or self.should_save(step)):
            return False
        self._bytes = tree_bytes(state)
        fileio.check_room(self.directory, "a checkpoint", self._bytes)
        with self._no_space_is_one_line():
            return self._mgr.save(
                int(step),
                force=True,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state),
                    data=ocp.args.JsonSave(data_state),
                    config=ocp.args.JsonSave(self._config),
                ),
            )

    def _no_space_is_one_line(self):
        """A full disk in a save (or in an earlier asynchronous one, which orbax reports at the
        next call) as one line; orbax never lists the unfinished step, so a later run
        resumes from the last finished one."""
        return fileio.no_space_is_one_line(self.directory, "a checkpoint", lambda: self._bytes)

    def _step(self, step: int | None) -> int:
        steps = self.all_steps()
        if step is None and steps:
            return steps[-1]
        if step is None or step not in steps:
            what = "no checkpoint" if step is None else f"no step {step}"
            have = f"steps {steps}" if steps else "no finished checkpoint"
            raise DataError(f"{self.directory}: {what} ({have})")
        return int(step)

    def restore(self, abstract_state: Any, step: int | None = None) -> Restored:
        """Restores checkpoint ``step`` (default: the latest).

        Args:
          abstract_state: the state's ``jax.eval_shape`` tree with ``.sharding`` on every leaf;
            each array is read straight into its sharding (and dtype).
          step: which checkpoint; default the latest.
        """
        step = self._step(step)
        r = self._mgr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(),
                config=ocp.args.JsonRestore(),
            ),
        )
        return Restored(state=r.state, data_state=r.data, config=r.config, step=step)

    def restore_config(self, step: int | None = None) -> dict:
        """The config saved with checkpoint ``step`` (default: the latest), a JSON dict."""
        return self._mgr.restore(
            self._step(step), args=ocp.args.Composite(config=ocp.args.JsonRestore())
        ).config

    def restore_params(self, step: int | None = None) -> tuple[Any, int]:
        """The ``params`` subtree of checkpoint ``step``'s state as numpy arrays, read alone
        (the optimiser state stays on disk); returns ``(params, step)``."""
        step = self._step(step)
        path = self.directory / str(step) / "state"
        tree = self._mgr.item_metadata(step).state
        tree = getattr(tree, "tree", tree)
        if not isinstance(tree, Mapping) or "params" not in tree:
            raise DataError(
                f"{path}: the state has no 'params' entry (it has "
                f"{sorted(tree) if isinstance(tree, Mapping) else type(tree)})"
            )
        to_np = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree["params"])
        with ocp.PyTreeCheckpointer() as ckptr:
            r = ckptr.restore(
                path,
                args=ocp.args.PyTreeRestore(
                    item={"params": tree["params"]},
                    restore_args={"params": to_np},
                    partial_restore=True,
                ),
            )
        return r["params"], step

    def wait_until_finished(self) -> None:
        """Blocks until every started save is on disk."""
        with self._no_space_is_one_line():
            self._mgr.wait_until_finished()

    def close(self) -> None:
        """Waits for pending saves and releases the manager."""
        self.wait_until_finished()
        self._mgr.close()


# ---------------------------------------------------------------------------------------------
# a resumed run's config


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def check_same_config(
    saved, current, allowed: Sequence[str] = RESUMABLE_KEYS
) -> list[tuple[str, Any, Any]]:
    """Refuses to resume a run whose config differs from the one its checkpoint was saved with.

    Args:
      saved: the checkpoint's config (a JSON dict, e.g. :meth:`Checkpoints.restore_config`).
      current: this run's config (ConfigDict or dict).
      allowed: dotted keys that may differ; ``group.*`` allows a whole group.

    Returns:
      The allowed differences as ``(key, saved value, current value)`` (to log them).

    Raises:
      ConfigError: listing every other differing key as ``key: saved -> current``. A key of
      :data:`ADDED_KEYS` that the saved config lacks is no difference while it has its default
      value (the saved run, made before the key existed, behaved as the default); any other
      absent key is one.
    """

    def as_json(c):
        return _json_roundtrip(
            config_lib.to_json_dict(c) if not isinstance(c, Mapping) else c, "a config"
        )

    old, new = _flatten(as_json(saved)), _flatten(as_json(current))
    default = _flatten(as_json(base_configs.base_config()))
    missing = object()
    diffs = [
        (k, old.get(k, missing), new.get(k, missing))
        for k in sorted(set(old) | set(new))
        if old.get(k, missing) != new.get(k, missing)
        # a key added after the checkpoint was saved, at its default: the saved run had it too
        and not (
            k not in old
            and k in default
            and new.get(k) == default[k]
            and any(fnmatch.fnmatchcase(k, p) for p in ADDED_KEYS)
        )
    ]
    ok = [d for d in diffs if any(fnmatch.fnmatchcase(d[0], p) for p in allowed)]
    bad = [d for d in diffs if d not in ok]
    if bad:
        show = lambda v: "<absent>" if v is missing else json.dumps(v)
        lines = "\n  ".join(f"{k}: {show(a)} -> {show(b)}" for k, a, b in bad)
        raise ConfigError(
            f"the config differs from the one the checkpoint was saved with (saved -> now):\n  "
            f"{lines}\nresume with the saved values or start a new --workdir; keys that may "
            f"change on resume: {', '.join(allowed)}"
        )
    return [(k, None if a is missing else a, None if b is missing else b) for k, a, b in ok]


# ---------------------------------------------------------------------------------------------
# where a run starts from
#
# Resume order (the first that applies wins):
#   1. the workdir's latest checkpoint (W/checkpoints): state, optimiser, step and data
#      iterator restored; the config must match (check_same_config);
#   2. a named full checkpoint, ckpt.resume (another run's workdir, its checkpoints folder or
#      one step folder): state, optimiser and step, not the iterator or the config;
#   3. params-only init, ckpt.init: an export (a folder with manifest.json, load_export) or a
#      state dict in the authors' LXMERT layout (.pth/.pt/.npz, converted by
#      pretrain.step.init_train_state); fresh optimiser, step 0;
#   4. scratch: a fresh init.
# A named source (2 or 3) that does not exist is an error, never a silent fall to scratch.


@dataclasses.dataclass(frozen=True)
class ResumeSource:
    """Where a run starts: ``kind`` is ``workdir``, ``checkpoint``, ``init`` or ``scratch``.

    ``path`` is the checkpoint folder (workdir/checkpoint), the export folder or state-dict
    file (init), or None (scratch); ``step`` the checkpoint step; ``format`` ``orbax``,
    ``export`` or ``state_dict``.
    """

    kind: str
    path: Path | None = None
    step: int | None = None
    format: str | None = None


def _finished_steps(directory: Path) -> list[int]:
    if not directory.is_dir():
        return []
    return Checkpoints(directory).all_steps()


def locate_checkpoint(path: str | os.PathLike) -> tuple[Path, int]:
    """A named full checkpoint -> ``(checkpoint folder, step)``.

    ``path`` is a workdir, its ``checkpoints`` folder (latest step) or one step folder.
    """
    p = Path(path)
    for directory in (checkpoint_dir(p), p):
        steps = _finished_steps(directory)
        if steps:
            return directory, steps[-1]
    if p.name.isdigit() and int(p.name) in _finished_steps(p.parent):
        return p.parent, int(p.name)
    raise DataError(
        f"ckpt.resume={str(path)!r}: no finished checkpoint there; give a workdir, "
        "its checkpoints folder or one of its step folders, or '' for none"
    )


def resume_source(workdir: str | os.PathLike, cfg) -> ResumeSource:
    """Which source a run in ``workdir`` with ``cfg`` starts from (the order above)."""
    steps = _finished_steps(checkpoint_dir(workdir))
    if steps:
        return ResumeSource("workdir", checkpoint_dir(workdir).absolute(), steps[-1], "orbax")
    if str(cfg.ckpt.resume):
        directory, step = locate_checkpoint(cfg.ckpt.resume)
        return ResumeSource("checkpoint", directory.absolute(), step, "orbax")
    init = str(cfg.ckpt.init)
    if init:
        p = Path(init)
        if p.is_dir():
            if not (p / MANIFEST_FILE).is_file():
                raise DataError(
                    f"ckpt.init={init!r} is a folder without {MANIFEST_FILE}: not an "
                    "export; give a bevbert-jax export folder or a state-dict file"
                )
            return ResumeSource("init", p.absolute(), None, "export")
        if not p.is_file():
            raise DataError(
                f"ckpt.init={init!r}: not found; give an export folder, a .pth/.pt/"
                ".npz state dict, or '' to start from scratch"
            )
        return ResumeSource("init", p.absolute(), None, "state_dict")
    return ResumeSource("scratch")


# ---------------------------------------------------------------------------------------------
# exports


def params_of(state: Any) -> Any:
    """The parameters of a train state (``state.params`` or ``state['params']``)."""
    if hasattr(state, "params"):
        return state.params
    if isinstance(state, Mapping) and "params" in state:
        return state["params"]
    raise TypeError(
        f"cannot find the params of a {type(state).__name__}: expected a train "
        "state with .params or a dict with 'params'"
    )


def gather_params(state: Any) -> Any:
    """The parameters of a train state as host numpy arrays, whole on every process.

    In a multi-host run every process must call it (parameters sharded over devices of several
    processes are gathered with a collective); replicated ones are read locally. Then one
    process can :func:`export` the result (``{"params": gathered}`` with ``step``).
    """

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree.map(one, params_of(state))


def _state_step(state: Any) -> int:
    step = (
        state.step
        if hasattr(state, "step")
        else (state.get("step") if isinstance(state, Mapping) else None)
    )
    if step is None:
        raise ValueError("the train state has no step; pass step= to export")
    return int(jax.device_get(step))


def _float_dtype(tree: Any) -> str:
    kinds = {
        str(np.dtype(x.dtype))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    }
    return kinds.pop() if len(kinds) == 1 else ("mixed" if kinds else "none")


def _versions() -> dict[str, str]:
    out = {}
    for dist in ("jax", "jaxlib", "flax", "orbax-checkpoint", "numpy", "bevbert-jax"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def _read_manifest(path: Path) -> dict | None:
    try:
        m = json.loads((path / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) else None


def check_export_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise DataError(f"--export {out} is a file; give a folder for the export")
    entries = sorted(e.name for e in out.iterdir())
    if not entries:
        return
    manifest = _read_manifest(out)
    ours = manifest is not None and manifest.get("format") == EXPORT_FORMAT
    if not ours:
        raise DataError(
            f"--export {out} is not empty ({', '.join(entries[:5])}"
            f"{'...' if len(entries) > 5 else ''}) and was not written by bevbert-jax "
            "export; choose another --out"
        )
    if set(entries) - _EXPORT_ENTRIES:
        raise DataError(
            f"--export {out} is an export but also holds "
            f"{', '.join(sorted(set(entries) - _EXPORT_ENTRIES))}; move them out "
            "or choose another --out"
        )
    if not overwrite:
        raise DataError(
            f"--export {out} holds an export already (step {manifest.get('step')}); "
            "pass --overwrite to replace it or choose another --out"
        )


def tree_bytes(tree: Any) -> int:
    """The bytes of a pytree's arrays (what a checkpoint or an export of it writes)."""
    return int(sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(tree)))


def export(
    source: Any,
    out_dir: str | os.PathLike,
    cfg=None,
    *,
    dtype: Any = None,
    step: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes the parameters of ``source`` (no optimiser state) as an export folder.

    Args:
      source: a workdir (its latest checkpoint, or ``step``) or a train state (``.params``).
      out_dir: the export folder; it must not exist, be empty, or (with ``overwrite``) hold
        only an export.
      cfg: the config to store; default the checkpoint's. Required for a state.
      dtype: cast floating parameters to it (e.g. ``"bfloat16"``); default as stored.
      step: for a workdir, which checkpoint; for a state, the step to record (default
        ``state.step``).
      overwrite: replace an earlier export at ``out_dir``.

    Returns:
      ``out_dir``. The folder appears complete or not at all (written beside it, then renamed).

    Raises:
      DataError: no checkpoint in the workdir; ``out_dir`` holds something else; another
        process is writing ``out_dir``.
    """
    out = Path(out_dir).absolute()
    with locks.hold(out, "export"):
        check_export_out(out, overwrite)
        if isinstance(source, (str, os.PathLike)):
            directory = checkpoint_dir(source)
            if not _finished_steps(directory):
                raise DataError(
                    f"{source}: no checkpoint to export ({directory} is absent or holds "
                    "no finished step); train first with bevbert-jax pretrain --workdir "
                    f"{source}"
                )
            with Checkpoints(directory) as ckpts:
                try:
                    params, step = ckpts.restore_params(step)
                except DataError:
                    raise
                except Exception as e:  # orbax / tensorstore: cut or corrupt files
                    have = ckpts.all_steps()
                    raise DataError(
                        f"{directory} step {have[-1] if step is None else step} cannot be "
                        f"read ({read_error(e)}): the checkpoint is damaged; export another "
                        f"step with --step (finished steps: {have})"
                    ) from None
                config = ckpts.restore_config(step) if cfg is None else config_lib.to_json_dict(cfg)
            origin = str(directory / str(step))
        else:
            if cfg is None:
                raise ValueError("export of a train state needs its cfg")
            params = jax.device_get(params_of(source))
            if step is None:
                step = _state_step(source)
            config, origin = config_lib.to_json_dict(cfg), "train state"
        params = jax.tree.map(np.asarray, params)
        if dtype is not None:
            dt = np.dtype(jnp.dtype(dtype))
            params = jax.tree.map(
                lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, params
            )
        manifest = dict(
            format=EXPORT_FORMAT,
            format_version=EXPORT_VERSION,
            step=int(step),
            param_count=count_params(params),
            dtype=_float_dtype(params),
            params=PARAMS_DIR,
            params_format="orbax StandardSave",
            source=origin,
            versions=_versions(),
        )

        tmp = out.with_name(f".{out.name}.export-tmp")
        old = out.with_name(f".{out.name}.export-old")
        for stale in (tmp, old):  # left by an interrupted export: names only export uses
            shutil.rmtree(stale, ignore_errors=True)
        what, need = f"the export {out.name}", tree_bytes(params)
        fileio.check_room(out.parent, what, need)
        tmp.mkdir(parents=True)
        # an export is written by the one process that calls it (in a multi-host run, process 0 with
        # gather_params' host copy): orbax must not wait at barriers for the others
        me = jax.process_index()
        alone = ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"export{me}"
        )
        half = lambda: shutil.rmtree(tmp, ignore_errors=True)  # noqa: E731 (frees its space)
        with fileio.no_space_is_one_line(out.parent, what, need, half):
            with ocp.StandardCheckpointer(multiprocessing_options=alone) as ckptr:
                ckptr.save(tmp / PARAMS_DIR, params)
                ckptr.wait_until_finished()
            fileio.write_json(
                tmp / CONFIG_FILE, _json_roundtrip(config, "the config"), indent=2, sort_keys=True
            )
            fileio.write_json(tmp / MANIFEST_FILE, manifest, indent=2)  # last: marks it complete
        if out.exists():
            if any(out.iterdir()):
                os.replace(out, old)
            else:
                out.rmdir()
        os.replace(tmp, out)
        fileio.fsync_dir(out.parent)
        shutil.rmtree(old, ignore_errors=True)
        return out


def load_export(path: str | os.PathLike, target: Any = None):
    """Reads an export folder.

    Args:
      path: the folder :func:`export` wrote.
      target: optional abstract params (ShapeDtypeStructs with ``.sharding``): restore into
        those shardings and dtypes; default numpy arrays as stored.

    Returns:
      ``(params, cfg, manifest)``: cfg is the locked ConfigDict the export was made with.

    Raises:
      DataError: naming the missing or corrupt file.
    """
    p = Path(path)
    if not p.is_dir():
        raise DataError(f"export {p} not found; give a folder written by bevbert-jax export")
    mfile, cfile, pdir = p / MANIFEST_FILE, p / CONFIG_FILE, p / PARAMS_DIR
    if not mfile.is_file():
        raise DataError(
            f"{mfile} is missing: {p} is not an export or its export was "
            "interrupted; run bevbert-jax export again"
        )
    manifest = _read_manifest(p)
    if manifest is None:
        raise DataError(f"{mfile} is corrupt (not a JSON object); run bevbert-jax export again")
    if manifest.get("format") != EXPORT_FORMAT:
        raise DataError(
            f"{mfile}: format {manifest.get('format')!r} is not {EXPORT_FORMAT!r}; "
            f"{p} is not a bevbert-jax export"
        )
    if int(manifest.get("format_version", 0)) > EXPORT_VERSION:
        raise DataError(
            f"{mfile}: export format version {manifest['format_version']} is newer "
            f"than this bevbert-jax reads ({EXPORT_VERSION}); upgrade bevbert-jax"
        )
    try:
        config = json.loads(cfile.read_text())
    except (OSError, ValueError) as e:
        raise DataError(
            f"{cfile} is missing or corrupt ({type(e).__name__}); run bevbert-jax export again"
        ) from None
    if not pdir.is_dir():
        raise DataError(f"{pdir} is missing; run bevbert-jax export again")
    pdir = pdir.absolute()  # orbax finds no item metadata under a relative path
    try:
        with ocp.StandardCheckpointer() as ckptr:
            if target is None:
                tree = ckptr.metadata(pdir).item_metadata.tree
                to_np = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
                with ocp.PyTreeCheckpointer() as reader:
                    params = reader.restore(pdir, args=ocp.args.PyTreeRestore(restore_args=to_np))
            else:
                params = ckptr.restore(pdir, target)
    except Exception as e:  # orbax/tensorstore raise many types
        raise DataError(
            f"{pdir} cannot be read ({type(e).__name__}: {str(e)[:200]}); run "
            "bevbert-jax export again"
        ) from None
    if count_params(params) != manifest.get("param_count"):
        raise DataError(
            f"{pdir} holds {count_params(params)} parameters but {mfile} says "
            f"{manifest.get('param_count')}; run bevbert-jax export again"
        )
    return params, config_lib.from_json_dict(config), manifest
