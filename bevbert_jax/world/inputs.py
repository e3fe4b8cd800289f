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
from bevbert_jax.world import instructions, observations, tokenizers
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
    """The data folders a config points at (``data.*`` with their defaults under the root)."""
    d = config.data
    root = Path(d.root)
    return dict(
        root=root,
        connectivity=Path(d.connectivity_dir) if d.connectivity_dir else root / "connectivity",
        observations=Path(d.observations) if d.observations else root / "observations",
        maps=Path(d.maps_dir) if d.maps_dir else root / default_maps_name(d.dataset),
    )


def default_maps_name(dataset: str) -> str:
    """The maps folder's name under the data root: ``maps`` for R2R-style instructions (the
    synthetic world's default, R2R), ``maps_<dataset>`` for the others, so that one world's
    REVERIE and R2R maps do not collide."""
    return "maps" if str(dataset) in ("synthetic", "r2r") else f"maps_{dataset}"


def annotation_file(config, split: str) -> tuple[Path, str]:
    """(annotation file, reader dataset name) of ``split`` for a config."""
    d = config.data
    dataset = "r2r" if d.dataset == "synthetic" else str(d.dataset)
    if d.annotations:
        return Path(str(d.annotations).format(split=split)), dataset
    return instructions.annotation_path(data_paths(config)["root"], dataset, split), dataset


def load_inputs(config, split: str) -> Inputs:
    """Annotations of ``split``, the navigation graphs and the observation store of a config."""
    paths = data_paths(config)
    ann, dataset = annotation_file(config, split)
    items = instructions.load_annotations(
        ann,
        dataset=dataset,
        tokenizer=tokenizers.tokenizer_from_config(config),
        max_len=None,  # whole: build_maps cuts them to model.max_text_len and says how many
    )
    scenes = scenes_lib.Scenes(paths["connectivity"])
    if not paths["observations"].exists():
        raise DataError(
            f"observation store {paths['observations']} does not exist; set "
            "--config.data.observations or build the world first"
        )
    store = observations.open_store(paths["observations"])
    ann_stat = ann.stat()
    describe = dict(
        annotations=str(ann.resolve()),
        annotations_bytes=ann_stat.st_size,
        connectivity=str(paths["connectivity"].resolve()),
        observations=str(paths["observations"].resolve()),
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
    paths = data_paths(cfg)
    conn = paths["connectivity"]
    if not conn.is_dir():
        if not cfg.data.connectivity_dir:
            check_data_root(paths["root"])  # the data root's own message
        key = "data.connectivity_dir" if cfg.data.connectivity_dir else "data.root"
        raise DataError(
            f"connectivity folder {conn} does not exist ({key}); point at the folder holding "
            "{scan}_connectivity.json with --config.data.connectivity_dir=DIR"
        )
    return scenes_lib.load_graph(conn, scan)
