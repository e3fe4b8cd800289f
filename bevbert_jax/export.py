"""Params-only exports: write one from a workdir or a train state, read one back.

An export (:func:`export`, ``bevbert-jax export``) is a folder with ``params/`` (an orbax
``StandardSave`` of the parameters only, no optimiser state), ``config.json`` and
``manifest.json`` (format marker, step, versions, parameter count, dtype). Orbax rather than npz
because it keeps bfloat16 (npz cannot name it), the tree structure and, on restore, the target
shardings; :func:`load_export` gives numpy arrays that ``convert.to_torch`` takes as they are.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from bevbert_jax import fileio, locks
from bevbert_jax.checkpoint import (
    Checkpoints,
    checkpoint_dir,
    finished_steps,
    json_roundtrip,
    read_error,
)
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.trees import count_params, tree_bytes

EXPORT_FORMAT = "bevbert-jax-export"
EXPORT_VERSION = 1
PARAMS_DIR, CONFIG_FILE, MANIFEST_FILE = "params", "config.json", "manifest.json"
_EXPORT_ENTRIES = {PARAMS_DIR, CONFIG_FILE, MANIFEST_FILE}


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
            if not finished_steps(directory):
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
                tmp / CONFIG_FILE, json_roundtrip(config, "the config"), indent=2, sort_keys=True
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
