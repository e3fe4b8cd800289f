"""Combining stores (different fields from different stores), opening and copying stores."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from bevbert_jax.errors import DataError
from bevbert_jax.world.observations.array_store import ArrayStore, ArrayStoreWriter
from bevbert_jax.world.observations.base import (
    _H5_SUFFIXES,
    DEFAULT_DTYPES,
    MANIFEST,
    FieldSpec,
    Key,
    ObservationStore,
)
from bevbert_jax.world.observations.hdf5 import H5Store


class CompositeStore(ObservationStore):
    """Fields served by different stores: ``CompositeStore({"grid_feats": s1, "depth": s2})``
    or a list of stores (each field from the first store that has it).

    A viewpoint is ``in`` the composite when every member store holds it; :meth:`keys` is that
    intersection, in the order of the first store.
    """

    def __init__(self, stores: Mapping[str, ObservationStore] | Sequence[ObservationStore]):
        self._by_field: dict[str, ObservationStore] = {}
        if isinstance(stores, Mapping):
            for f, s in stores.items():
                if f not in s.fields:
                    raise DataError(
                        f"store {s.path} has no field {f} (it has "
                        f"{', '.join(s.fields)}); map each field to a store that "
                        "holds it"
                    )
                self._by_field[f] = s
        else:
            for s in stores:
                for f in s.fields:
                    self._by_field.setdefault(f, s)
        if not self._by_field:
            raise DataError("a composite store needs at least one member store")
        self._members = list({id(s): s for s in self._by_field.values()}.values())
        self.path = " + ".join(f"{f}: {s.path}" for f, s in self._by_field.items())

    @property
    def fields(self) -> dict[str, FieldSpec]:
        return {f: s.fields[f] for f, s in self._by_field.items()}

    def keys(self) -> list[Key]:
        first, *rest = self._members
        return [k for k in first.keys() if all(k in s for s in rest)]

    def __contains__(self, key: object) -> bool:
        return all(key in s for s in self._members)

    def _get(self, scan, vp, fields):
        out: dict[str, np.ndarray] = {}
        groups: dict[int, list[str]] = {}
        for f in fields:
            groups.setdefault(id(self._by_field[f]), []).append(f)
        for fs in groups.values():
            out.update(self._by_field[fs[0]]._get(scan, vp, fs))
        return {f: out[f] for f in fields}

    def close(self) -> None:
        for s in self._members:
            s.close()

    def fingerprint(self) -> str | None:
        parts = [(f, s.fingerprint()) for f, s in self._by_field.items()]
        if any(fp is None for _, fp in parts):
            return None

        return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def open_store(
    path: str | os.PathLike | ObservationStore | Mapping[str, Any], **kw: Any
) -> ObservationStore:
    """Opens an observation store.

    Args:
      path: an array-store folder (with ``manifest.json``); an HDF5 file of the authors'
        layout; ``{field: path_or_store}`` for a :class:`CompositeStore`; or a store (returned
        as is).
      **kw: ``field``, ``feat_dim``, ``depth_scale``, ``semantic_zero_as`` for HDF5 files;
        ``allow_incomplete`` for array stores.

    Raises:
      DataError: missing path, unknown layout or option.
    """
    h5_opts = {"field", "feat_dim", "depth_scale", "semantic_zero_as"}
    arr_opts = {"allow_incomplete"}
    unknown = set(kw) - h5_opts - arr_opts
    if unknown:
        raise DataError(
            f"open_store: unknown option(s) {', '.join(sorted(unknown))}; valid: "
            f"{', '.join(sorted(h5_opts | arr_opts))}"
        )
    if isinstance(path, ObservationStore):
        return path
    if isinstance(path, Mapping):
        rest = {k: v for k, v in kw.items() if k != "field"}
        members = {}
        for f, p in path.items():
            s = open_store(
                p,
                **(
                    {"field": f}
                    if not isinstance(p, ObservationStore) and Path(p).suffix in _H5_SUFFIXES
                    else {}
                ),
                **rest,
            )
            members[f] = s
        return CompositeStore(members)
    p = Path(path)
    if p.is_dir():
        return ArrayStore(p, **{k: v for k, v in kw.items() if k in arr_opts})
    if p.is_file():
        if p.suffix.lower() in _H5_SUFFIXES:
            return H5Store(p, **{k: v for k, v in kw.items() if k in h5_opts})
        raise DataError(
            f"{p} is neither an HDF5 file (.h5/.hdf5) nor an array-store folder; pass one of those"
        )
    if p.suffix.lower() in _H5_SUFFIXES:
        raise DataError(
            f"HDF5 store {p} does not exist; download the authors' feature file "
            "(e.g. img_features/depth_14x14.hdf5) or fix the path"
        )
    raise DataError(
        f"observation store {p} does not exist; pass an array-store folder (built "
        "with ArrayStoreWriter) or one of the authors' HDF5 feature files"
    )


def copy_store(
    src: ObservationStore,
    out_dir: str | os.PathLike,
    fields: Mapping[str, Any] | Sequence[str] | None = None,
    keys: Iterable[Key] | None = None,
    shard_size: int = 1024,
    progress: bool = True,
) -> ArrayStore:
    """Copies (a subset of) a store into a new array store, e.g. the authors' HDF5 files into
    fast memory-mapped shards. Resumes an interrupted copy of the same fields.

    Args:
      src: the source store.
      out_dir: the array-store folder to write.
      fields: field names (stored with their default dtypes: features float16), or
        ``{name: (shape, dtype)}``; default: every field of ``src``.
      keys: viewpoints to copy (default: all of ``src``).
      shard_size: viewpoints per shard.
      progress: show a progress bar.

    Returns:
      The new store, opened.
    """
    spec = src.fields
    if fields is None:
        fields = list(spec)
    if not isinstance(fields, Mapping):
        fields = {f: (spec[f][0], DEFAULT_DTYPES.get(f, spec[f][1])) for f in fields}
    todo = list(keys) if keys is not None else src.keys()
    out = Path(out_dir)
    mode = "a" if (out / MANIFEST).is_file() else "w"
    with ArrayStoreWriter(
        out, fields, shard_size=shard_size, mode=mode, attrs={"source": src.path}
    ) as w:
        rest = [k for k in todo if k not in w]
        it: Iterable[Key] = rest
        if progress:
            it = tqdm(rest, desc=f"copy to {out.name}", unit="vp")
        for scan, vp in it:
            w.add(scan, vp, **src.get(scan, vp, list(fields)))
    return ArrayStore(out)
