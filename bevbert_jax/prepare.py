"""Data preparation: the inputs every stage needs, made where absent, in one place.

The stages (pre-training, fine-tuning, the demo) and the benchmarks call these before their
first step: :func:`ensure_world` makes the built-in synthetic world when the config asks for it
(``data.make_world``), :func:`prepare_maps` builds (or resumes, or repairs) the maps of every
train and validation split. Real datasets are not made here: a missing one is an error that
names it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import jax
from jax.experimental import multihost_utils

from bevbert_jax.errors import DataError
from bevbert_jax.maps import build, dataset
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world.synthetic import generate


def prepare_maps(cfg, *, progress: bool = True, say: Callable[[str], None] = print) -> dict:
    """The maps datasets of every train and validation split, made first where absent.

    Returns:
      ``{split: MapsDataset}`` for ``data.train_splits + eval.splits``.
    """
    paths = inputs_lib.data_paths(cfg)
    ensure_world(cfg, progress=progress, say=say)
    out = {}
    splits = list(dict.fromkeys(list(cfg.data.train_splits) + list(cfg.eval.splits)))
    for split in splits:
        folder = paths["maps"] / split
        done = _complete(folder)
        if not done:
            say(f"building the {split} maps in {folder}")
        build.build_maps(
            cfg, folder, split=split, progress=progress and not done, log=say if not done else None
        )
        out[split] = dataset.open_maps(folder)
    return out


def ensure_world(cfg, *, progress: bool = True, say: Callable[[str], None] = print) -> None:
    """Makes the synthetic world at ``data.root`` when the config asks for it (``data.make_world``)
    and it is absent; refuses a missing data root, or a folder there that holds something else.
    Pre-training and fine-tuning share it."""
    root = inputs_lib.data_paths(cfg)["root"]
    if bool(cfg.data.make_world) and not (root / "world.json").is_file():
        if root.exists() and any(root.iterdir()):
            raise DataError(
                f"data.root={str(root)!r} exists but holds no synthetic world "
                "(no world.json); point --config.data.root at a world, or at a new "
                "folder where the world is made"
            )
        say(f"making the synthetic world in {root} (absent)")
        houses = len(generate.house_tasks(cfg.world))
        generate.make_world(
            cfg, root, workers=generate.default_workers(houses), progress=progress, log=say
        )
    elif not root.exists():
        raise DataError(
            f"data.root={str(root)!r} does not exist; point --config.data.root at "
            "the dataset's folder (see README: where real data goes)"
        )


def prepare_maps_once(cfg, lead: bool, say: Callable[[str], None]) -> dict:
    """:func:`prepare_maps` by process 0 first, the others after it (a barrier), so that
    processes sharing a filesystem do not write the same world and maps at once; on a host
    without process 0's files the others then make their own (the same, deterministic)."""
    if jax.process_count() == 1:
        return prepare_maps(cfg, progress=bool(cfg.log.progress), say=say)

    if lead:
        datasets = prepare_maps(cfg, progress=bool(cfg.log.progress), say=say)
    multihost_utils.sync_global_devices("bevbert_jax.prepare_maps")
    if not lead:
        datasets = prepare_maps(cfg, progress=False, say=say)
    return datasets


def _complete(folder: Path) -> bool:
    try:
        return bool(json.loads((folder / "manifest.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False
