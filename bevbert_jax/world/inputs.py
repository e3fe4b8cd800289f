"""Where a config's data lives, and the inputs a stage reads from there.

One owner for the data folders (``data.*`` with their defaults under ``data.root``) and for
loading a split's annotations, navigation graphs, observation store and object store: the map
builder, the navigation environment, fine-tuning and the commands all ask here.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from bevbert_jax import batch
from bevbert_jax.errors import DataError
from bevbert_jax.world import instructions, layout, observations, tokenizers
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import scenes as scenes_lib


@dataclasses.dataclass
class Inputs:
    """What a build reads; ``describe`` names the files (for the manifest and the hash)."""

    items: list
    scenes: Any
    store: Any
    describe: dict[str, Any]
    objects: Any = None  # the object store (configs with objects)


def data_paths(config) -> dict[str, Path]:
    """The data folders a config points at (``data.*``, else where :mod:`layout` puts them
    under the root)."""
    d = config.data
    root = Path(d.root)
    return dict(
        root=root,
        connectivity=layout.connectivity(config).candidates[0],
        observations=layout.observations(config).candidates[0],
        maps=Path(d.maps_dir) if d.maps_dir else root / default_maps_name(d.dataset),
    )


def default_maps_name(dataset: str) -> str:
    """The maps folder's name under the data root: ``maps`` for R2R-style instructions (the
    synthetic world's default, R2R), ``maps_<dataset>`` for the others, so that one world's
    REVERIE and R2R maps do not collide."""
    return "maps" if str(dataset) in ("synthetic", "r2r") else f"maps_{dataset}"


def annotation_file(config, split: str) -> tuple[Path, str]:
    """(annotation file, its reader) of ``split`` for a config; DataError when it is missing."""
    if not config.data.annotations and not layout.is_authors(config.data.root):
        check_data_root(config.data.root)
    inp = layout.annotations(config, split)
    return inp.get(), inp.reader


def load_items(config, split: str, tokenizer=None, max_len: int | None = None) -> list:
    """The instructions of ``split``, and ``data.augmentation``'s after them for the training
    split (:func:`bevbert_jax.world.layout.augmentation`)."""
    tokenizer = tokenizer or tokenizers.tokenizer_from_config(config)
    ann, reader = annotation_file(config, split)
    items = instructions.load_annotations(ann, dataset=reader, tokenizer=tokenizer, max_len=max_len)
    aug = layout.augmentation(config) if split == str(config.data.train_splits[0]) else None
    if aug is not None:
        items += instructions.load_annotations(
            aug.get(), dataset=aug.reader, tokenizer=tokenizer, max_len=max_len
        )
    return items


def open_observations(config):
    """The config's observation store (:func:`bevbert_jax.world.layout.observations`)."""
    return observations.open_store(layout.observations(config).get())


def load_inputs(config, split: str) -> Inputs:
    """Annotations of ``split``, the navigation graphs and the observation store of a config."""
    ann, _ = annotation_file(config, split)
    # whole: build_maps cuts them to model.max_text_len and says how many
    items = load_items(config, split, max_len=None)
    conn = layout.connectivity(config).get()
    scenes = scenes_lib.Scenes(conn)
    obs = layout.observations(config).get()
    store = observations.open_store(obs)
    describe = dict(
        annotations=str(ann.resolve()),
        annotations_bytes=ann.stat().st_size,
        connectivity=str(conn.resolve()),
        observations=str(obs.resolve()),
    )
    aug = layout.augmentation(config) if split == str(config.data.train_splits[0]) else None
    if aug is not None:
        describe.update(
            augmentation=str(aug.get().resolve()), augmentation_bytes=aug.get().stat().st_size
        )
    objs = None
    if batch.sizes(config)["O"]:
        objs = objects_lib.open_objects(config)
        describe.update(objs.describe(), objects=str(Path(objs.path).resolve()))
    return Inputs(items, scenes, store, describe, objs)


def data_root_hint(root: str | os.PathLike) -> str:
    """What to do about a data root that does not exist (for error messages)."""
    root = Path(root)
    where = "" if root.is_absolute() else f" (relative to the current folder {Path.cwd()})"
    state = "is a file, not a folder" if root.exists() else "does not exist"
    return (
        f"data root {root}{where} {state}; point at one with "
        "--config.data.root=DIR, or make the synthetic world there with "
        f"bevbert-jax make-world --world {root}"
    )


def check_data_root(root: str | os.PathLike) -> Path:
    """``root`` as a Path if it is a folder; else DataError with :func:`data_root_hint`."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(data_root_hint(root))
    return root


def load_graph(cfg, scan: str):
    """The navigation graph of ``scan`` from the config's connectivity folder."""
    if not cfg.data.connectivity_dir and not layout.is_authors(cfg.data.root):
        check_data_root(cfg.data.root)  # the data root's own message
    return scenes_lib.load_graph(layout.connectivity(cfg).get(), scan)
