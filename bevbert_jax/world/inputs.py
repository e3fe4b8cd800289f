"""The inputs a stage reads: a split's annotations, the navigation graphs, the observation
store and the object store, loaded from where :mod:`bevbert_jax.world.layout` (the one owner of
the data paths) says they are; the map builder, the navigation environment, fine-tuning and the
commands all load here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from bevbert_jax import batch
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


def annotation_file(config, split: str) -> tuple[Path, str]:
    """(annotation file, its reader) of ``split`` for a config; DataError when it is missing."""
    if not config.data.annotations and not layout.is_authors(config.data.root):
        layout.check_data_root(config.data.root)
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


def load_graph(cfg, scan: str):
    """The navigation graph of ``scan`` from the config's connectivity folder."""
    if not cfg.data.connectivity_dir and not layout.is_authors(cfg.data.root):
        layout.check_data_root(cfg.data.root)  # the data root's own message
    return scenes_lib.load_graph(layout.connectivity(cfg).get(), scan)
