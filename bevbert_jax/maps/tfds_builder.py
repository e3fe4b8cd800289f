"""What build-maps wrote, as a TFDS dataset: ``tfds.data_source`` over the maps, no copy.

For pipelines built on TensorFlow Datasets (``pip install -e '.[tfds]'``; TensorFlow itself is
not needed)::

    import tensorflow_datasets as tfds
    import bevbert_jax.maps.tfds_builder  # registers "bevbert_maps"

    source = tfds.data_source("bevbert_maps", split="train", builder_kwargs=dict(maps="MAPS"))
    source[0]  # one finished sample: {field: numpy array}, the batch layout of bevbert_jax.batch

``MAPS`` is the folder ``build-maps --maps`` wrote (one subfolder per split). Preparing the
dataset writes only TFDS's description of it (``dataset_info.json``, ``features.json``,
``metadata.json``) under ``MAPS/tfds`` (or ``data_dir``); the samples are read from the maps'
ArrayRecord shards in place, by :class:`bevbert_jax.maps.dataset.MapsDataset`, which is also
what ``as_data_source`` returns, so a grain pipeline takes it as it is. Our records are not
``tf.Example`` protos, so ``as_dataset`` (tf.data) is not offered.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.maps import check
from bevbert_jax.maps.dataset import MapsDataset
from bevbert_jax.maps.records import MANIFEST, VERSION

try:
    import tensorflow_datasets as tfds
except ImportError as e:  # optional: tfds
    raise ImportError(
        "bevbert_jax.maps.tfds_builder needs TensorFlow Datasets: pip install -e '.[tfds]'"
    ) from e

INFO_FOLDER = "tfds"  # under the maps folder: TFDS's description of the dataset, nothing else
DESCRIPTION = ("dataset_info.json", "features.json", "metadata.json")  # all that is written there


def _splits(maps: Path) -> dict[str, dict[str, Any]]:
    """``{split: manifest}`` of the complete split folders under ``maps``."""
    if not maps.is_dir():
        raise DataError(f"{maps}: no such maps folder; run bevbert-jax build-maps --maps {maps}")
    out = {}
    for sub in sorted(p for p in maps.iterdir() if (p / MANIFEST).is_file()):
        m = check.read_manifest(sub)
        if not m.get("complete"):
            raise DataError(
                f"{sub}: the build is not complete; rerun build-maps with the same arguments"
            )
        out[sub.name] = m
    if not out:
        raise DataError(
            f"{maps} holds no built split (no */{MANIFEST}); run bevbert-jax build-maps "
            f"--maps {maps}"
        )
    return out


def _fingerprint(splits: dict[str, dict[str, Any]]) -> dict[str, str]:
    return {s: f"{m['config_hash']}:{m['plan_hash']}" for s, m in splits.items()}


class BevbertMaps(tfds.core.DatasetBuilder):
    """The finished pre-training samples of a maps folder (module doc)."""

    VERSION = tfds.core.Version(f"{VERSION}.0.0")
    RELEASE_NOTES = {f"{VERSION}.0.0": f"bevbert-jax maps format v{VERSION}."}

    def __init__(self, *, maps: str | Path, data_dir: str | Path | None = None, **kwargs):
        self._maps = Path(maps)
        self._manifests = _splits(self._maps)
        if data_dir is None:
            data_dir = self._maps / INFO_FOLDER
            self._drop_stale_info(Path(data_dir))
        super().__init__(data_dir=data_dir, **kwargs)

    def _drop_stale_info(self, root: Path) -> None:
        # The description is ours (MAPS/tfds): a rebuilt maps folder gets a fresh one.
        folder = root / self.name / str(self.VERSION)
        stored = folder / "metadata.json"
        if stored.is_file():
            try:
                old = tfds.core.MetadataDict()
                old.load_metadata(str(folder))
                fresh = dict(old) == _fingerprint(self._manifests)
            except (ValueError, OSError):
                fresh = False
            if not fresh:
                extra = sorted(p.name for p in folder.iterdir() if p.name not in DESCRIPTION)
                if extra:
                    raise DataError(
                        f"{folder} describes another build of {self._maps} and holds files "
                        f"TFDS's description does not ({', '.join(extra)}); move them or "
                        "pass data_dir= elsewhere"
                    )
                shutil.rmtree(folder)

    def _info(self) -> tfds.core.DatasetInfo:
        first = next(iter(self._manifests))
        sample = MapsDataset(self._maps / first)[0]
        features = {
            k: tfds.features.Tensor(shape=np.shape(v), dtype=np.asarray(v).dtype)
            for k, v in sample.items()
        }
        return tfds.core.DatasetInfo(
            builder=self,
            description=f"bevbert-jax pre-training samples read in place from {self._maps}",
            features=tfds.features.FeaturesDict(features),
            metadata=tfds.core.MetadataDict(_fingerprint(self._manifests)),
        )

    def _download_and_prepare(self, dl_manager, download_config=None) -> None:
        del dl_manager, download_config  # nothing to download: the maps are the data
        self.info.set_file_format("array_record", override=True)
        self.info.set_splits(
            tfds.core.SplitDict(
                [
                    tfds.core.SplitInfo(
                        name=split,
                        shard_lengths=[int(m["num_samples"])],
                        num_bytes=int(m.get("total_bytes", 0)),
                    )
                    for split, m in self._manifests.items()
                ]
            )
        )

    def as_data_source(self, split=None, **kwargs):
        """:class:`MapsDataset` of ``split`` (a name, a list, or None: ``{split: dataset}``)."""
        del kwargs  # decoders, deserialize_method, file_format: the samples decode themselves
        if split is None:
            return {s: self.as_data_source(s) for s in self._manifests}
        if isinstance(split, (list, tuple)):
            return [self.as_data_source(s) for s in split]
        name = str(split)
        if name not in self._manifests:
            raise DataError(
                f"{self._maps} has no split {name!r} (built: {', '.join(self._manifests)}); "
                f"run bevbert-jax build-maps --maps {self._maps} --split {name}"
            )
        return MapsDataset(self._maps / name)

    def _as_dataset(self, split, decoders=None, read_config=None, shuffle_files=False):
        raise DataError(
            "bevbert_maps has no tf.data form (its records are not tf.Example protos); "
            "use tfds.data_source('bevbert_maps', ...) or builder.as_data_source()"
        )
