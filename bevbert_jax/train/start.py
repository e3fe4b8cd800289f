"""Where a run starts from, for both stages, and fitting an export's parameters to a model.

The order is :func:`resume_source`'s (the first that applies wins):
  1. the workdir's latest checkpoint: state, optimiser, step and input-pipeline state restored;
     the config must be the saved one except for :data:`~bevbert_jax.checkpoint.RESUMABLE_KEYS`;
  2. a named full checkpoint (``ckpt.resume``): state, optimiser and step;
  3. params-only init (``ckpt.init``), with a fresh optimiser state at step 0: an export, which
     must fit the model exactly (``fit='exact'``, pre-training) or gives the parameters the
     model has, the rest kept at their fresh init (``fit='partial'``, fine-tuning from a
     pre-training export); or a state dict in the authors' LXMERT layout, converted on top of
     a fresh init (:func:`bevbert_jax.train.state.init_train_state`);
  4. scratch: the fresh init.

A named source (2 or 3) that does not exist is an error, never a silent fall to scratch.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import traverse_util

from bevbert_jax import checkpoint
from bevbert_jax import export as export_lib
from bevbert_jax.errors import DataError
from bevbert_jax.train import state as state_lib

# config keys a parameter file must share with the config it is used with: they change the
# parameters' shapes or what the parameters mean (feature sizes, vocabulary, map geometry)
FIT_KEYS = (
    "model.hidden_size",
    "model.num_heads",
    "model.intermediate_size",
    "model.text_layers",
    "model.pano_layers",
    "model.topo_layers",
    "model.metric_layers",
    "model.vocab_size",
    "model.max_position_embeddings",
    "model.type_vocab_size",
    "model.text_position_offset",
    "model.view_feat_dim",
    "model.grid_feat_dim",
    "model.angle_feat_dim",
    "model.obj_feat_dim",
    "model.max_action_steps",
    "model.map_variant",
    "model.fusion",
    "maps.map_scale",
    "maps.cell_size",
)

SCRATCH_NOTES = {"finetune": " (no ckpt.init: the agent starts untrained)"}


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


def locate_checkpoint(path: str | os.PathLike) -> tuple[Path, int]:
    """A named full checkpoint -> ``(checkpoint folder, step)``.

    ``path`` is a workdir, its ``checkpoints`` folder (latest step) or one step folder.
    """
    p = Path(path)
    for directory in (checkpoint.checkpoint_dir(p), p):
        steps = checkpoint.finished_steps(directory)
        if steps:
            return directory, steps[-1]
    if p.name.isdigit() and int(p.name) in checkpoint.finished_steps(p.parent):
        return p.parent, int(p.name)
    raise DataError(
        f"ckpt.resume={str(path)!r}: no finished checkpoint there; give a workdir, "
        "its checkpoints folder or one of its step folders, or '' for none"
    )


def resume_source(workdir: str | os.PathLike, cfg) -> ResumeSource:
    """Which source a run in ``workdir`` with ``cfg`` starts from (the order above)."""
    steps = checkpoint.finished_steps(checkpoint.checkpoint_dir(workdir))
    if steps:
        where = checkpoint.checkpoint_dir(workdir).absolute()
        return ResumeSource("workdir", where, steps[-1], "orbax")
    if str(cfg.ckpt.resume):
        directory, step = locate_checkpoint(cfg.ckpt.resume)
        return ResumeSource("checkpoint", directory.absolute(), step, "orbax")
    init = str(cfg.ckpt.init)
    if init:
        p = Path(init)
        if p.is_dir():
            if not (p / export_lib.MANIFEST_FILE).is_file():
                raise DataError(
                    f"ckpt.init={init!r} is a folder without {export_lib.MANIFEST_FILE}: not an "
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


@dataclasses.dataclass(frozen=True)
class Start:
    """A run's first state: ``state``, the input pipeline's saved state (``data_state``, None
    unless resumed), the ``step`` it starts at, and ``where``, a sentence saying where from."""

    state: Any
    data_state: Any
    step: int
    where: str


def initial_state(
    cfg, workdir: Path, model, mesh, tx, shardings, rng, *, stage: str, fit: str
) -> Start:
    """The state a run in ``workdir`` starts from (the module doc's order).

    Args:
      cfg, model, mesh, tx, shardings: the run's config, model, mesh, optimiser and the
        train state's shardings (:func:`bevbert_jax.train.state.state_shardings`).
      rng: key of the fresh init.
      stage: ``pretrain`` or ``finetune`` (a fine-tuning run resumes fine-tuning checkpoints
        only).
      fit: ``exact`` or ``partial``: how an export given as ``ckpt.init`` must fit the model.

    Raises:
      DataError: a named source is missing or does not fit.
    """
    src = resume_source(workdir, cfg)
    if src.kind in ("workdir", "checkpoint"):
        return _resume(src, cfg, state_lib.abstract_state(cfg, model, tx, shardings), stage)
    if src.kind == "init" and src.format == "export":
        if fit == "exact":
            return _from_whole_export(src.path, cfg, model, tx, shardings)
        return _from_partial_export(src.path, cfg, model, mesh, tx, shardings, rng)
    state = state_lib.init_train_state(cfg, model, mesh, rng, tx, shardings)  # LXMERT here
    if src.kind == "init":
        return Start(state, None, 0, f"initialised from {src.path}")
    return Start(state, None, 0, "initialised from scratch" + SCRATCH_NOTES.get(stage, ""))


def _resume(src, cfg, abstract, stage: str) -> Start:
    ck = checkpoint.Checkpoints(src.path)
    try:
        # a workdir's damaged latest checkpoint gives way to the newest one that reads
        steps = [s for s in ck.all_steps() if s <= src.step] if src.kind == "workdir" else []
        skipped = []
        for step in reversed(steps or [src.step]):
            try:
                saved = ck.restore_config(step)
            except Exception as e:  # orbax: a cut or corrupt file of this step
                skipped.append(_damaged(src, step, e))
                continue
            if stage == "finetune" and saved.get("stage", "pretrain") != "finetune":
                raise DataError(
                    f"{src.path} holds a pre-training run; fine-tune in another --workdir "
                    "with --config.ckpt.init=<its export>"
                )
            changes = checkpoint.check_same_config(saved, cfg)
            try:
                restored = ck.restore(abstract, step)
                break
            except Exception as e:  # orbax / tensorstore: a cut or corrupt file
                skipped.append(_damaged(src, step, e))
        else:
            raise DataError(
                f"{src.path}: no checkpoint reads (step {skipped[0][0]}: {skipped[0][1]}); "
                "move the checkpoints folder away to start afresh in this --workdir"
            )
    finally:
        ck.close()
    notes = [
        f"skipped step {s}, damaged ({why}), kept as {_set_aside(src.path, s)}"
        for s, why in skipped
    ]
    what = ", ".join(f"{k}: {a} -> {b}" for k, a, b in changes)
    notes += [f"changed: {what}"] if what else []
    return Start(
        restored.state,
        restored.data_state,
        int(restored.step),
        f"resumed from {src.path} step {restored.step}"
        + (f" ({'; '.join(notes)})" if notes else ""),
    )


def _damaged(src, step: int, e: Exception) -> tuple[int, str]:
    """(step, why) of a checkpoint that does not read; a DataError where no other step may
    stand in for it (a named ``ckpt.resume``)."""
    why = checkpoint.read_error(e)
    if src.kind != "workdir":
        raise DataError(
            f"{src.path} step {step} cannot be read ({why}): the checkpoint is damaged; "
            "resume from another step or run"
        ) from None
    return step, why


def _set_aside(directory: Path, step: int) -> Path:
    """Renames a damaged step folder so that orbax lists it no more and the run can save
    that step again (process 0 only; nothing is deleted)."""
    aside = Path(directory) / f"{step}.damaged"
    if jax.process_index() == 0:
        n = 1
        while aside.exists():
            aside, n = Path(directory) / f"{step}.damaged-{n}", n + 1
        (Path(directory) / str(step)).rename(aside)
    return aside


def _from_whole_export(path, cfg, model, tx, shardings) -> Start:
    """Every parameter from the export, restored straight into the model's shardings."""
    abstract = state_lib.abstract_state(cfg, model, tx, shardings)
    params, _, manifest = export_lib.load_export(path, target=abstract.params)
    state = state_lib.state_from_params(params, tx, shardings)
    return Start(state, None, 0, f"initialised from the export {path} (step {manifest['step']})")


def _from_partial_export(path, cfg, model, mesh, tx, shardings, rng) -> Start:
    """The parameters the model has from the export, the others at their fresh init."""
    check_export_fits(cfg, path)  # refuse a misfit before compiling
    abstract = state_lib.abstract_state(cfg, model, tx, shardings)
    fresh = state_lib.fresh_state(cfg, model, mesh, rng, tx, shardings)
    picked, missing, _ = params_from_export(path, cfg, abstract.params)
    base = jax.device_get(fresh.params)
    params = jax.tree.map(lambda p, b: b if p is None else p, picked, base, is_leaf=_none)
    params = jax.device_put(params, shardings.params)
    state = state_lib.state_from_params(params, tx, shardings)
    note = f" ({len(missing)} parameter arrays new: {', '.join(missing[:4])})" if missing else ""
    return Start(state, None, 0, f"initialised from the export {path}{note}")


def _none(x) -> bool:
    return x is None


def _get(cfg, dotted: str):
    node = cfg
    for part in dotted.split("."):
        if part not in node:
            return None
        node = node[part]
    return node


def check_fits(cfg, other, what: str) -> None:
    """DataError naming the first :data:`FIT_KEYS` key where ``other`` (the config a parameter
    file was made with) differs from ``cfg``."""
    for k in FIT_KEYS:
        a, b = _get(other, k), _get(cfg, k)
        if a is not None and b is not None and a != b:
            raise DataError(
                f"{what} was made with {k}={a!r} but the config has {k}={b!r}; use a config "
                f"with {k}={a!r} (--config.{k}={a!r}) or parameters made for {b!r}"
            )


def check_export_fits(cfg, path: Path) -> None:
    """:func:`check_fits` on an export's config file alone (cheap; an unreadable file is left
    to :func:`export_lib.load_export`, which names it)."""
    try:
        ecfg = json.loads((Path(path) / export_lib.CONFIG_FILE).read_text())
    except (OSError, ValueError):
        return
    if isinstance(ecfg, dict):
        check_fits(cfg, ecfg, f"the export {path}")


def params_from_export(path, cfg, abstract_params) -> tuple[Any, list[str], Any]:
    """The parameters of an export folder fitted to a model: the ones the model has (by path)
    are taken, the ones it lacks are left out (e.g. the MLM head of a pre-training export).

    Returns:
      (params as numpy with the model's tree (None leaves where the export has none), the
      paths the export lacks, the export's config).

    Raises:
      DataError: the export's config differs on a :data:`FIT_KEYS` key, or a shape differs.
    """
    params, ecfg, _ = export_lib.load_export(path)
    check_fits(cfg, ecfg, f"the export {path}")
    flat = traverse_util.flatten_dict(params, sep="/")
    missing: list[str] = []

    def pick(kp, target):
        name = "/".join(_key_name(p) for p in kp)
        if name not in flat:
            missing.append(name)
            return None
        v = np.asarray(flat[name])
        if tuple(v.shape) != tuple(target.shape):
            raise DataError(
                f"the export {path}: parameter {name} has shape {tuple(v.shape)} but the "
                f"model needs {tuple(target.shape)}; the export was made with another model "
                "config"
            )
        return v.astype(target.dtype)

    picked = jax.tree_util.tree_map_with_path(pick, abstract_params)
    return picked, missing, ecfg


def _key_name(p) -> str:
    return str(getattr(p, "key", getattr(p, "name", getattr(p, "idx", p))))
