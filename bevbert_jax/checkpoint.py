"""Training checkpoints (orbax) and where a run resumes from.

A checkpoint is one orbax ``CheckpointManager`` step folder ``W/checkpoints/<step>/`` holding
three items: ``state`` (the train state pytree, any pytree of possibly sharded jax arrays, saved
with ``StandardSave``), ``data`` (the input pipeline's iterator state, a JSON-able dict) and
``config`` (the resolved config, ``config_lib.to_json_dict``). The step is the folder's number.
Which steps are saved is orbax's save-decision policy (every ``ckpt.every``, a preemption) and
which are kept its preservation policy (the latest ``ckpt.max_to_keep``). Saves are
asynchronous when ``ckpt.async_save`` (orbax copies the arrays to host before ``save``
returns, so the caller may donate the state to the next step right away); call
:meth:`Checkpoints.wait_until_finished` (or ``close``) before the process exits. Restores go
straight into the shardings of an abstract target (``jax.eval_shape`` output whose leaves carry
``.sharding``), so nothing is gathered on one device.

A resumed run must have the config it was saved with, except the keys of
:data:`RESUMABLE_KEYS` (:func:`check_same_config`). Params-only exports are
:mod:`bevbert_jax.export`.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as keep_policy
from orbax.checkpoint.checkpoint_managers import save_decision_policy as save_policy

from bevbert_jax import fileio
from bevbert_jax.config import defaults as base_configs
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.trees import tree_bytes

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


def read_error(e: Exception) -> str:
    """The first line of an orbax / tensorstore read error (they run to many lines), for a
    one-line message about a damaged checkpoint."""
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def checkpoint_dir(workdir: str | os.PathLike) -> Path:
    """Where a run in ``workdir`` keeps its checkpoints."""
    return Path(workdir) / CHECKPOINT_DIR


def json_roundtrip(value: Any, what: str) -> Any:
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
        data_state = json_roundtrip(dict(data_state), "the data iterator state")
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
        return json_roundtrip(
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


def finished_steps(directory: Path) -> list[int]:
    """The finished checkpoint steps in ``directory``, oldest first ([] where there is none)."""
    if not directory.is_dir():
        return []
    return Checkpoints(directory).all_steps()
