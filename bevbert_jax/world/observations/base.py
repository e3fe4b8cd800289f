"""The observation-store interface, its constants and the in-memory store.

See :mod:`bevbert_jax.world.observations` for the fields and the backends.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from bevbert_jax.errors import DataError

FIELD_NAMES = ("view_feats", "grid_feats", "depth", "semantics")
DEFAULT_DTYPES = {
    "view_feats": np.float16,
    "grid_feats": np.float16,
    "depth": np.float32,
    "semantics": np.uint8,
}
MANIFEST = "manifest.json"
FORMAT = "bevbert-jax/array-store"
VERSION = 1
DEPTH_SCALE = 10.0  # the authors' depth files store depth / 10 m

Key = tuple[str, str]
FieldSpec = tuple[tuple[int, ...], np.dtype]


def _key(scan: str, vp: str) -> str:
    return f"{scan}_{vp}"


def _split_key(key: str) -> Key:
    scan, _, vp = key.partition("_")
    return scan, vp


class ObservationStore(abc.ABC):
    """Per-viewpoint arrays keyed by ``(scan, viewpoint)``.

    Attributes:
      path: where the data lives (for messages).
    """

    path: str = ""

    @property
    @abc.abstractmethod
    def fields(self) -> dict[str, FieldSpec]:
        """Field name -> (shape, dtype) of the arrays :meth:`get` returns."""

    @abc.abstractmethod
    def keys(self) -> list[Key]:
        """Every ``(scan, viewpoint)`` held."""

    @abc.abstractmethod
    def _get(self, scan: str, vp: str, fields: Sequence[str]) -> dict[str, np.ndarray]: ...

    @abc.abstractmethod
    def __contains__(self, key: object) -> bool: ...

    def get(self, scan: str, vp: str, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The arrays of one viewpoint.

        Args:
          scan: scan id.
          vp: viewpoint id.
          fields: which fields (default: all of :attr:`fields`).

        Returns:
          ``{field: array}`` with the shapes and dtypes of :attr:`fields` (fresh arrays).

        Raises:
          DataError: unknown field, or the viewpoint is not in the store.
        """
        return self._get(scan, vp, self._check_fields(fields))

    def get_many(
        self, keys: Sequence[Key], fields: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Stacked arrays ``{field: [K, *shape]}`` of several viewpoints."""
        names = self._check_fields(fields)
        spec = self.fields
        out = {f: np.empty((len(keys), *spec[f][0]), spec[f][1]) for f in names}
        for i, (scan, vp) in enumerate(keys):
            got = self._get(scan, vp, names)
            for f in names:
                out[f][i] = got[f]
        return out

    def _check_fields(self, fields: Sequence[str] | None) -> list[str]:
        have = self.fields
        if fields is None:
            return list(have)
        if isinstance(fields, str):
            fields = (fields,)
        unknown = [f for f in fields if f not in have]
        if unknown:
            raise DataError(
                f"observation store {self.path} has no field "
                f"{', '.join(unknown)} (it has {', '.join(have) or 'none'}); "
                "open a store that holds it or combine stores with open_store({...})"
            )
        return list(fields)

    def _missing(self, scan: str, vp: str) -> DataError:
        return DataError(
            f"observation store {self.path} has no viewpoint {vp} of scan {scan}; "
            "build the store for this scan/viewpoint set (or check the scan and "
            "viewpoint ids)"
        )

    def __len__(self) -> int:
        return len(self.keys())

    def __iter__(self) -> Iterator[Key]:
        return iter(self.keys())

    def close(self) -> None:
        """Releases open files (they are re-opened on the next access)."""
        return None

    def fingerprint(self) -> str | None:
        """A cheap hash of the store's content, or None where the backend has none (then
        maps built from it cannot be checked against it)."""
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self):  # handles never travel to other processes
        state = self.__dict__.copy()
        for k in ("_handle", "_maps"):
            if k in state:
                state[k] = None if k == "_handle" else {}
        return state


# ---- in memory -------------------------------------------------------------------------------


class MemoryStore(ObservationStore):
    """A store held in a dict ``{(scan, vp): {field: array}}`` (synthetic worlds, tests).

    Every entry must hold every field with one shape and dtype per field.
    """

    def __init__(self, data: Mapping[Key, Mapping[str, np.ndarray]], path: str = "<memory>"):
        self.path = path
        self._data = {tuple(k): {f: np.asarray(v) for f, v in d.items()} for k, d in data.items()}
        self._fields: dict[str, FieldSpec] = {}
        for k, d in self._data.items():
            if not self._fields:
                self._fields = {f: (v.shape, v.dtype) for f, v in d.items()}
            if {f: (v.shape, v.dtype) for f, v in d.items()} != self._fields:
                raise DataError(
                    f"memory store: entry {k} has fields "
                    f"{ {f: (v.shape, str(v.dtype)) for f, v in d.items()} }, "
                    f"expected {self._fields}"
                )

    @property
    def fields(self) -> dict[str, FieldSpec]:
        return dict(self._fields)

    def keys(self) -> list[Key]:
        return list(self._data)

    def __contains__(self, key: object) -> bool:
        return key in self._data

    def _get(self, scan, vp, fields):
        d = self._data.get((scan, vp))
        if d is None:
            raise self._missing(scan, vp)
        return {f: d[f].copy() for f in fields}


# ---- our sharded array store -----------------------------------------------------------------


def _normalise_fields(fields: Mapping[str, Any]) -> dict[str, FieldSpec]:
    out = {}
    for name, spec in fields.items():
        if (
            isinstance(spec, (tuple, list))
            and len(spec) == 2
            and isinstance(spec[0], (tuple, list))
        ):
            shape, dtype = spec
        else:
            shape, dtype = spec, DEFAULT_DTYPES.get(name, np.float32)
        if dtype is None:
            dtype = DEFAULT_DTYPES.get(name, np.float32)
        try:
            shape = tuple(int(s) for s in shape)
        except (TypeError, ValueError):
            raise DataError(
                f"field {name!r}: shape must be a tuple of ints, got {shape!r}; "
                "pass fields={name: (shape, dtype)} or {name: shape}"
            ) from None
        out[name] = (shape, np.dtype(dtype))
    if not out:
        raise DataError(
            "an array store needs at least one field, e.g. "
            "fields={'depth': ((12, 14, 14), 'float32')}"
        )
    return out


def _describe(fields: Mapping[str, FieldSpec]) -> str:
    return ", ".join(f"{f} {tuple(s)} {np.dtype(d).name}" for f, (s, d) in fields.items())


def _cast(a: np.ndarray, dtype: np.dtype, where: str) -> np.ndarray:
    if np.issubdtype(dtype, np.floating):
        with np.errstate(over="ignore", invalid="ignore"):
            out = a.astype(dtype)
        if not np.isfinite(out).all():
            why = (
                "has non-finite values"
                if not np.isfinite(a).all()
                else f"exceeds the {dtype.name} range"
            )
            raise DataError(f"{where} {why}; fix the input or store it as float32")
        return out
    if np.issubdtype(dtype, np.integer):
        if a.size and (np.issubdtype(a.dtype, np.floating) and not np.array_equal(a, np.round(a))):
            raise DataError(f"{where} holds non-integer values for an {dtype.name} field")
        info = np.iinfo(dtype)
        if a.size and (a.min() < info.min or a.max() > info.max):
            raise DataError(f"{where} has values outside {info.min}..{info.max} ({dtype.name})")
    return a.astype(dtype)


# ---- the authors' HDF5 files -----------------------------------------------------------------


# ---- composite -------------------------------------------------------------------------------


# ---- opening and copying ---------------------------------------------------------------------

_H5_SUFFIXES = (".h5", ".hdf5", ".hdf")
