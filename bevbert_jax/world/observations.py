"""Per-viewpoint observation stores: one interface, ``store.get(scan, vp)``, several backends.

Fields (any subset may be present in a store)::

  view_feats  [36, F]          float16/32  one feature per panorama view (index 12*row + col)
  grid_feats  [12, 14, 14, D]  float16     patch features of the 12 horizon views (pano 12..23),
                                           row 0 at the top of the image
  depth       [12, 14, 14]     float32     planar depth in metres (0 = no depth)
  semantics   [12, 14, 14]     uint8       mpcat40 index (1..40 classes, 0 void, 41 unlabeled)

Backends:

- :class:`ArrayStore` / :class:`ArrayStoreWriter`: our own sharded store, a folder of
  memory-mapped per-field ``.npy`` shards ``shard-{i:05d}.{field}.npy`` (``[count, *shape]``)
  and a ``manifest.json`` (fields, shards, their keys). Shards are written to ``*.partial``
  files and renamed when full; the manifest is replaced atomically after each shard, so a crash
  leaves at most the shard in progress unrecorded. Features are stored as float16 by default.
- :class:`H5Store`: the authors' HDF5 files (one field per file, one dataset per viewpoint
  under the key ``{scan}_{vp}``), converted to the layout above on read.
- :class:`CompositeStore`: different fields from different stores.
- :class:`MemoryStore`: a dict in memory (synthetic worlds, tests).

Files are opened on first use and the handle is kept for the process (re-opened after a fork),
never at import.

The authors' HDF5 layouts (MarSaKi/VLN-BEVBert ``precompute_features/*.py`` writers and
``pretrain_src/data/dataset.py`` / ``map_nav_src`` readers), as implemented by
:class:`H5Store`:

- view features (DUET/HAMT ``pth_vit_base_patch16_224_{imagenet,clip}.hdf5``): ``[36, F]``
  float, sometimes followed by 1000 class logits (``[36, 768 + 1000]``); the readers keep the
  first ``image_feat_size`` columns -> ``feat_dim``.
- grid features (``vit_b16_224_clip_patch.hdf5``, from ``grid_mp3d_clip.py``): ``[12, 196, 768]``
  float16 (gzip), CLIP ViT-B/16 patch tokens (CLS dropped) of views 12..23 rendered at 224x224,
  90 degree FOV, heading 0, 30, ..., 330 degrees; patch ``p`` is row ``p // 14``, column
  ``p % 14`` -> reshaped to ``[12, 14, 14, 768]``.
- depth (``depth_14x14.hdf5``, from ``grid_depth.py``): ``[12, 14, 14]`` float32, Habitat depth
  normalised to 0..1 for 0..10 m, average-pooled over non-zero pixels to 14x14; the model
  multiplies by 10 -> ``depth_scale=10``.
- semantics (``semantic_14x14.hdf5``; the script writes ``semantic41_14x14.hdf5``, from
  ``grid_sem.py``): ``[12, 14, 14]`` uint8 (gzip) sampled at 14x14, value = mpcat40 index
  ``% 40`` after mapping every index outside 1..40 to 40 (misc), so 0 means misc (or void /
  unlabeled) and 1..39 are the classes; their MSI uses ``one_hot(value, 40)``. We map 0 back to
  40 (misc, ``semantic_zero_as=40``) so :func:`bevbert_jax.world.classes.msi_labels` gives the
  same 40-class targets up to the order of the labels (misc is our label 39, their label 0).
"""

from __future__ import annotations

import abc
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bevbert_jax.errors import DataError

FIELD_NAMES = ("view_feats", "grid_feats", "depth", "semantics")
DEFAULT_DTYPES = {"view_feats": np.float16, "grid_feats": np.float16, "depth": np.float32,
                  "semantics": np.uint8}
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
    def _get(self, scan: str, vp: str, fields: Sequence[str]) -> dict[str, np.ndarray]:
        ...

    @abc.abstractmethod
    def __contains__(self, key: object) -> bool: ...

    def get(self, scan: str, vp: str,
            fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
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

    def get_many(self, keys: Sequence[Key],
                 fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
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
            raise DataError(f"observation store {self.path} has no field "
                            f"{', '.join(unknown)} (it has {', '.join(have) or 'none'}); "
                            "open a store that holds it or combine stores with open_store({...})")
        return list(fields)

    def _missing(self, scan: str, vp: str) -> DataError:
        return DataError(f"observation store {self.path} has no viewpoint {vp} of scan {scan}; "
                         "build the store for this scan/viewpoint set (or check the scan and "
                         "viewpoint ids)")

    def __len__(self) -> int:
        return len(self.keys())

    def __iter__(self) -> Iterator[Key]:
        return iter(self.keys())

    def close(self) -> None:
        """Releases open files (they are re-opened on the next access)."""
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
        self._data = {tuple(k): {f: np.asarray(v) for f, v in d.items()}
                      for k, d in data.items()}
        self._fields: dict[str, FieldSpec] = {}
        for k, d in self._data.items():
            if not self._fields:
                self._fields = {f: (v.shape, v.dtype) for f, v in d.items()}
            if {f: (v.shape, v.dtype) for f, v in d.items()} != self._fields:
                raise DataError(f"memory store: entry {k} has fields "
                                f"{ {f: (v.shape, str(v.dtype)) for f, v in d.items()} }, "
                                f"expected {self._fields}")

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
        if (isinstance(spec, (tuple, list)) and len(spec) == 2
                and isinstance(spec[0], (tuple, list))):
            shape, dtype = spec
        else:
            shape, dtype = spec, DEFAULT_DTYPES.get(name, np.float32)
        if dtype is None:
            dtype = DEFAULT_DTYPES.get(name, np.float32)
        try:
            shape = tuple(int(s) for s in shape)
        except (TypeError, ValueError):
            raise DataError(f"field {name!r}: shape must be a tuple of ints, got {shape!r}; "
                            "pass fields={name: (shape, dtype)} or {name: shape}") from None
        out[name] = (shape, np.dtype(dtype))
    if not out:
        raise DataError("an array store needs at least one field, e.g. "
                        "fields={'depth': ((12, 14, 14), 'float32')}")
    return out


def _shard_file(directory: Path, index: int, field: str) -> Path:
    return directory / f"shard-{index:05d}.{field}.npy"


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_manifest(directory: Path) -> dict:
    mpath = directory / MANIFEST
    try:
        m = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{mpath} is not valid JSON ({e.msg}); rebuild the store") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DataError(f"{mpath} is not a bevbert-jax array store manifest (format "
                        f"{m.get('format') if isinstance(m, dict) else None!r}); open the "
                        "folder of a store written by ArrayStoreWriter")
    if m.get("version") != VERSION:
        raise DataError(f"{mpath}: array store version {m.get('version')} is not supported "
                        f"(this code reads version {VERSION}); rebuild the store")
    return m


class ArrayStoreWriter:
    """Writes a sharded, memory-mapped array store.

    Args:
      out_dir: the store folder (created).
      fields: ``{name: (shape, dtype)}`` or ``{name: shape}`` (dtype then defaults to float16
        for ``view_feats``/``grid_feats``, float32 for ``depth``, uint8 for ``semantics`` and
        float32 otherwise).
      shard_size: viewpoints per shard.
      mode: ``"w"`` new store (DataError if one exists unless ``overwrite``); ``"a"`` append to
        an existing store with the same fields (resuming an interrupted build).
      overwrite: with ``mode="w"``, replace an existing store.
      attrs: JSON-serialisable metadata kept in the manifest.

    Use as a context manager, or call :meth:`close`; only a closed store is marked complete.
    """

    def __init__(self, out_dir: str | os.PathLike, fields: Mapping[str, Any],
                 shard_size: int = 1024, mode: str = "w", overwrite: bool = False,
                 attrs: Mapping[str, Any] | None = None):
        if shard_size < 1:
            raise DataError(f"shard_size must be positive, got {shard_size}")
        if mode not in ("w", "a"):
            raise DataError(f"mode must be 'w' (new store) or 'a' (append), got {mode!r}")
        self.directory = Path(out_dir)
        self.fields = _normalise_fields(fields)
        self.shard_size = int(shard_size)
        mpath = self.directory / MANIFEST
        if mode == "a" and mpath.is_file():
            m = _read_manifest(self.directory)
            have = {f: (tuple(v["shape"]), np.dtype(v["dtype"])) for f, v in m["fields"].items()}
            if have != self.fields:
                raise DataError(f"{mpath}: the store holds fields {_describe(have)}, the writer "
                                f"was given {_describe(self.fields)}; append with the same "
                                "fields or write a new store")
            self._shards = list(m["shards"])
            self.attrs = {**m.get("attrs", {}), **(attrs or {})}
        else:
            if mpath.is_file() and not overwrite:
                raise DataError(f"{self.directory} already holds an array store; pass "
                                "mode='a' to append, overwrite=True to replace it, or another "
                                "folder")
            self.directory.mkdir(parents=True, exist_ok=True)
            if mpath.is_file():
                for p in self.directory.glob("shard-*.npy"):
                    p.unlink()
            self._shards = []
            self.attrs = dict(attrs or {})
        for p in self.directory.glob("*.partial"):  # leftovers of a crashed writer
            p.unlink()
        self._known = {(s, v) for shard in self._shards for s, v in shard["keys"]}
        self._buf: dict[str, np.ndarray] | None = None
        self._buf_keys: list[Key] = []
        self._closed = False
        self._write_manifest(complete=False)

    # -- manifest / shards
    def _write_manifest(self, complete: bool) -> None:
        _write_json_atomic(self.directory / MANIFEST, {
            "format": FORMAT, "version": VERSION, "complete": complete,
            "shard_size": self.shard_size,
            "fields": {f: {"shape": list(s), "dtype": d.str} for f, (s, d) in self.fields.items()},
            "num_keys": sum(s["count"] for s in self._shards),
            "shards": self._shards, "attrs": self.attrs})

    def _partial(self, field: str) -> Path:
        return _shard_file(self.directory, len(self._shards), field).with_suffix(".npy.partial")

    def _open_buffer(self) -> None:
        self._buf = {f: np.lib.format.open_memmap(self._partial(f), mode="w+", dtype=d,
                                                  shape=(self.shard_size, *s))
                     for f, (s, d) in self.fields.items()}
        self._buf_keys = []

    def _commit_shard(self) -> None:
        n = len(self._buf_keys)
        if self._buf is None or n == 0:
            return
        index = len(self._shards)
        for f, (s, d) in self.fields.items():
            big = self._buf[f]
            src = self._partial(f)
            if n < self.shard_size:  # the last shard: copy into an exactly sized file
                exact_tmp = src.with_suffix(".exact.partial")
                exact = np.lib.format.open_memmap(exact_tmp, mode="w+", dtype=d, shape=(n, *s))
                exact[:] = big[:n]
                exact.flush()
                del exact, big
                self._buf[f] = None
                src.unlink()
                src = exact_tmp
            else:
                big.flush()
                del big
                self._buf[f] = None
            os.replace(src, _shard_file(self.directory, index, f))
        self._shards.append({"index": index, "count": n,
                             "keys": [[s, v] for s, v in self._buf_keys]})
        self._buf = None
        self._buf_keys = []
        self._write_manifest(complete=False)

    # -- public
    def __contains__(self, key: object) -> bool:
        return key in self._known

    def __len__(self) -> int:
        return len(self._known)

    def add(self, scan: str, vp: str, **arrays: np.ndarray) -> None:
        """Adds one viewpoint; every field must be given with its shape.

        Raises:
          DataError: a missing/unknown field, a wrong shape, a value the dtype cannot hold
            (non-finite or out of range), or a duplicated viewpoint.
        """
        if self._closed:
            raise DataError(f"array store writer for {self.directory} is closed")
        if (scan, vp) in self._known:
            raise DataError(f"{self.directory}: viewpoint {vp} of scan {scan} was already "
                            "added; skip keys that are `in` the writer when resuming")
        missing = [f for f in self.fields if f not in arrays]
        extra = [f for f in arrays if f not in self.fields]
        if missing or extra:
            raise DataError(f"{self.directory}: add({scan}, {vp}) got fields "
                            f"{sorted(arrays)}, the store holds {sorted(self.fields)}"
                            + (f" (missing {', '.join(missing)})" if missing else "")
                            + (f" (unknown {', '.join(extra)})" if extra else ""))
        rows = {}
        for f, (shape, dtype) in self.fields.items():
            a = np.asarray(arrays[f])
            if a.shape != shape:
                raise DataError(f"{self.directory}: field {f} of {scan}/{vp} has shape "
                                f"{a.shape}, the store holds {shape}")
            rows[f] = _cast(a, dtype, f"{self.directory}: field {f} of {scan}/{vp}")
        if self._buf is None:
            self._open_buffer()
        i = len(self._buf_keys)
        for f, row in rows.items():
            self._buf[f][i] = row
        self._buf_keys.append((scan, vp))
        self._known.add((scan, vp))
        if len(self._buf_keys) == self.shard_size:
            self._commit_shard()

    def close(self) -> None:
        """Writes the last shard and marks the store complete."""
        if self._closed:
            return
        self._commit_shard()
        self._write_manifest(complete=True)
        self._closed = True

    def __enter__(self) -> ArrayStoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # keep what was fully written (resumable with mode="a"), never mark complete
            self._closed = True
            try:
                self._commit_shard()
            except Exception:  # noqa: BLE001 - the original error matters more
                pass


def _describe(fields: Mapping[str, FieldSpec]) -> str:
    return ", ".join(f"{f} {tuple(s)} {np.dtype(d).name}" for f, (s, d) in fields.items())


def _cast(a: np.ndarray, dtype: np.dtype, where: str) -> np.ndarray:
    if np.issubdtype(dtype, np.floating):
        with np.errstate(over="ignore", invalid="ignore"):
            out = a.astype(dtype)
        if not np.isfinite(out).all():
            why = ("has non-finite values" if not np.isfinite(a).all()
                   else f"exceeds the {dtype.name} range")
            raise DataError(f"{where} {why}; fix the input or store it as float32")
        return out
    if np.issubdtype(dtype, np.integer):
        if a.size and (np.issubdtype(a.dtype, np.floating) and not np.array_equal(a, np.round(a))):
            raise DataError(f"{where} holds non-integer values for an {dtype.name} field")
        info = np.iinfo(dtype)
        if a.size and (a.min() < info.min or a.max() > info.max):
            raise DataError(f"{where} has values outside {info.min}..{info.max} "
                            f"({dtype.name})")
    return a.astype(dtype)


class ArrayStore(ObservationStore):
    """Reads a store written by :class:`ArrayStoreWriter` (memory-mapped, lazily).

    Args:
      directory: the store folder.
      allow_incomplete: open a store whose writer did not close (a build still running or
        interrupted).
    """

    def __init__(self, directory: str | os.PathLike, allow_incomplete: bool = False):
        self.directory = Path(directory)
        self.path = str(self.directory)
        if not (self.directory / MANIFEST).is_file():
            raise DataError(f"{self.directory} has no {MANIFEST}: not an array store (write "
                            "one with ArrayStoreWriter, or pass an HDF5 file)")
        m = _read_manifest(self.directory)
        if not m.get("complete") and not allow_incomplete:
            raise DataError(f"array store {self.directory} is incomplete (its writer did not "
                            "close); finish it with ArrayStoreWriter(..., mode='a') or pass "
                            "allow_incomplete=True")
        self.manifest = m
        self._fields = {f: (tuple(v["shape"]), np.dtype(v["dtype"]))
                        for f, v in m["fields"].items()}
        self._index: dict[Key, tuple[int, int]] = {}
        for shard in m["shards"]:
            for row, (scan, vp) in enumerate(shard["keys"]):
                self._index[(scan, vp)] = (int(shard["index"]), row)
        self._maps: dict[tuple[int, str], np.ndarray] = {}

    @property
    def fields(self) -> dict[str, FieldSpec]:
        return dict(self._fields)

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.manifest.get("attrs", {}))

    def keys(self) -> list[Key]:
        return list(self._index)

    def __contains__(self, key: object) -> bool:
        return key in self._index

    def __len__(self) -> int:
        return len(self._index)

    def _map(self, shard: int, field: str) -> np.ndarray:
        mm = self._maps.get((shard, field))
        if mm is None:
            p = _shard_file(self.directory, shard, field)
            try:
                mm = np.load(p, mmap_mode="r")
            except FileNotFoundError:
                raise DataError(f"array store {self.directory}: shard file {p.name} is "
                                "missing; the store was moved partially: copy it whole or "
                                "rebuild it") from None
            shape, dtype = self._fields[field]
            if mm.shape[1:] != shape or mm.dtype != dtype:
                raise DataError(f"array store {self.directory}: {p.name} holds {mm.shape} "
                                f"{mm.dtype}, the manifest says [n, {shape}] {dtype}; "
                                "rebuild the store")
            self._maps[(shard, field)] = mm
        return mm

    def _get(self, scan, vp, fields):
        loc = self._index.get((scan, vp))
        if loc is None:
            raise self._missing(scan, vp)
        shard, row = loc
        return {f: np.array(self._map(shard, f)[row]) for f in fields}

    def close(self) -> None:
        self._maps = {}


# ---- the authors' HDF5 files -----------------------------------------------------------------

def _guess_field(path: Path) -> str | None:
    name = path.name.lower()
    if "depth" in name:
        return "depth"
    if "semantic" in name or name.startswith("sem_"):
        return "semantics"
    if name.startswith("pth_") or "view" in name:  # DUET/HAMT pth_vit_base_patch16_224_*.hdf5
        return "view_feats"
    if "patch" in name or "grid" in name:
        return "grid_feats"
    return None


class H5Store(ObservationStore):
    """One field read from one of the authors' HDF5 files (datasets keyed ``{scan}_{vp}``).

    Args:
      path: the ``.hdf5`` file.
      field: ``view_feats``, ``grid_feats``, ``depth`` or ``semantics`` (guessed from the file
        name when omitted: ``*depth*``, ``*semantic*``, ``pth_*``/``*view*``, then
        ``*patch*``/``*grid*``).
      feat_dim: view features: keep the first ``feat_dim`` columns (drops stored logits).
      depth_scale: depth: metres per stored unit (10: stored 0..1 for 0..10 m; 1: metres).
      semantic_zero_as: semantics: the index stored zeros become (40 = misc, the authors'
        meaning of 0; 0 keeps them void). Other values are kept.

    Conversions: grid ``[12, 196, D]`` -> ``[12, 14, 14, D]``; depth x ``depth_scale`` as
    float32. A file is opened on first access and kept open (re-opened after a fork).
    """

    def __init__(self, path: str | os.PathLike, field: str | None = None, *,
                 feat_dim: int | None = None, depth_scale: float = DEPTH_SCALE,
                 semantic_zero_as: int = 40):
        self.file = Path(path)
        self.path = str(self.file)
        if not self.file.is_file():
            raise DataError(f"HDF5 store {self.file} does not exist; download the authors' "
                            "feature file (e.g. img_features/depth_14x14.hdf5) or pass the "
                            "folder of an array store")
        field = field or _guess_field(self.file)
        if field not in FIELD_NAMES:
            raise DataError(f"HDF5 store {self.file}: field {field!r} unknown; pass "
                            f"field= one of {', '.join(FIELD_NAMES)}")
        self.field = field
        self.feat_dim = feat_dim
        self.depth_scale = float(depth_scale)
        self.semantic_zero_as = int(semantic_zero_as)
        self._handle = None
        self._pid = None
        self._keys: list[Key] | None = None
        self._spec: FieldSpec | None = None

    def _h5(self):
        if self._handle is None or self._pid != os.getpid():
            import h5py

            try:
                self._handle = h5py.File(self.file, "r")
            except OSError as e:
                raise DataError(f"{self.file} is not a readable HDF5 file ({e}); re-download "
                                "it") from None
            self._pid = os.getpid()
        return self._handle

    def _convert(self, raw: np.ndarray, key: str) -> np.ndarray:
        f = self.field
        where = f"HDF5 store {self.file}: dataset {key}"
        if f == "view_feats":
            if raw.ndim != 2 or raw.shape[0] != 36:
                raise DataError(f"{where} has shape {raw.shape}, expected [36, F] view "
                                "features; pass the right field=")
            if self.feat_dim is not None:
                if raw.shape[1] < self.feat_dim:
                    raise DataError(f"{where} has {raw.shape[1]} columns, feat_dim asks for "
                                    f"{self.feat_dim}; lower feat_dim")
                raw = raw[:, :self.feat_dim]
            return np.ascontiguousarray(raw)
        if f == "grid_feats":
            if raw.ndim == 3 and raw.shape[:2] == (12, 196):
                return raw.reshape(12, 14, 14, raw.shape[2])
            if raw.ndim == 4 and raw.shape[:3] == (12, 14, 14):
                return raw
            raise DataError(f"{where} has shape {raw.shape}, expected [12, 196, D] or "
                            "[12, 14, 14, D] grid features; pass the right field=")
        if raw.shape != (12, 14, 14):
            raise DataError(f"{where} has shape {raw.shape}, expected [12, 14, 14] {f}; pass "
                            "the right field=")
        if f == "depth":
            d = raw.astype(np.float32)
            if self.depth_scale != 1.0 and d.size and float(d.max()) > 1.0 + 1e-3:
                raise DataError(f"{where} holds depths up to {float(d.max()):.2f}, more than "
                                "the 0..1 of a normalised depth file: it stores metres, pass "
                                "depth_scale=1.0")
            return d * np.float32(self.depth_scale)
        s = raw.astype(np.uint8)
        if self.semantic_zero_as:
            s = np.where(s == 0, np.uint8(self.semantic_zero_as), s)
        return s

    def _read(self, key: str) -> np.ndarray:
        h5 = self._h5()
        if key not in h5:
            scan, vp = _split_key(key)
            raise self._missing(scan, vp)
        return self._convert(h5[key][...], key)

    @property
    def fields(self) -> dict[str, FieldSpec]:
        if self._spec is None:
            keys = self.keys()
            if not keys:
                raise DataError(f"HDF5 store {self.file} holds no datasets; re-download it")
            a = self._read(_key(*keys[0]))
            self._spec = (a.shape, a.dtype)
        return {self.field: self._spec}

    def keys(self) -> list[Key]:
        if self._keys is None:
            self._keys = [_split_key(k) for k in self._h5().keys()]
        return list(self._keys)

    def __contains__(self, key: object) -> bool:
        if not (isinstance(key, tuple) and len(key) == 2):
            return False
        return _key(*key) in self._h5()

    def __len__(self) -> int:
        return len(self._h5())

    def _get(self, scan, vp, fields):
        return {self.field: self._read(_key(scan, vp))}

    def close(self) -> None:
        if self._handle is not None and self._pid == os.getpid():
            self._handle.close()
        self._handle = None


# ---- composite -------------------------------------------------------------------------------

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
                    raise DataError(f"store {s.path} has no field {f} (it has "
                                    f"{', '.join(s.fields)}); map each field to a store that "
                                    "holds it")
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


# ---- opening and copying ---------------------------------------------------------------------

_H5_SUFFIXES = (".h5", ".hdf5", ".hdf")


def open_store(path: str | os.PathLike | ObservationStore | Mapping[str, Any],
               **kw: Any) -> ObservationStore:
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
        raise DataError(f"open_store: unknown option(s) {', '.join(sorted(unknown))}; valid: "
                        f"{', '.join(sorted(h5_opts | arr_opts))}")
    if isinstance(path, ObservationStore):
        return path
    if isinstance(path, Mapping):
        rest = {k: v for k, v in kw.items() if k != "field"}
        members = {}
        for f, p in path.items():
            s = open_store(p, **({"field": f} if not isinstance(p, ObservationStore)
                                 and Path(p).suffix in _H5_SUFFIXES else {}), **rest)
            members[f] = s
        return CompositeStore(members)
    p = Path(path)
    if p.is_dir():
        return ArrayStore(p, **{k: v for k, v in kw.items() if k in arr_opts})
    if p.is_file():
        if p.suffix.lower() in _H5_SUFFIXES:
            return H5Store(p, **{k: v for k, v in kw.items() if k in h5_opts})
        raise DataError(f"{p} is neither an HDF5 file (.h5/.hdf5) nor an array-store folder; "
                        "pass one of those")
    if p.suffix.lower() in _H5_SUFFIXES:
        raise DataError(f"HDF5 store {p} does not exist; download the authors' feature file "
                        "(e.g. img_features/depth_14x14.hdf5) or fix the path")
    raise DataError(f"observation store {p} does not exist; pass an array-store folder (built "
                    "with ArrayStoreWriter) or one of the authors' HDF5 feature files")


def copy_store(src: ObservationStore, out_dir: str | os.PathLike,
               fields: Mapping[str, Any] | Sequence[str] | None = None,
               keys: Iterable[Key] | None = None, shard_size: int = 1024,
               progress: bool = True) -> ArrayStore:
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
    with ArrayStoreWriter(out, fields, shard_size=shard_size, mode=mode,
                          attrs={"source": src.path}) as w:
        rest = [k for k in todo if k not in w]
        it: Iterable[Key] = rest
        if progress:
            from tqdm import tqdm

            it = tqdm(rest, desc=f"copy to {out.name}", unit="vp")
        for scan, vp in it:
            w.add(scan, vp, **src.get(scan, vp, list(fields)))
    return ArrayStore(out)
