"""Our sharded observation store: memory-mapped per-field ``.npy`` shards and a manifest."""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bevbert_jax import checksum, fileio
from bevbert_jax.errors import DataError
from bevbert_jax.world.observations.base import (
    FORMAT,
    MANIFEST,
    VERSION,
    FieldSpec,
    Key,
    ObservationStore,
    _cast,
    _describe,
    _normalise_fields,
)


def _shard_file(directory: Path, index: int, field: str) -> Path:
    return directory / f"shard-{index:05d}.{field}.npy"


def _row_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize


def viewpoint_bytes(fields) -> int:
    """The bytes one viewpoint of ``fields`` (``{name: (shape, dtype)}``) takes in a store."""
    return sum(_row_bytes(tuple(shape), np.dtype(dt)) for shape, dt in fields.values())


def _npy_header(shape: tuple[int, ...], dtype: np.dtype) -> bytes:
    """The ``.npy`` (version 1.0) header of a C-ordered array (what ``np.save`` writes)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf,
        {
            "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
            "fortran_order": False,
            "shape": tuple(int(x) for x in shape),
        },
    )
    return buf.getvalue()


def _rewrite_rows(fh, old_header: bytes, header: bytes, nbytes: int) -> None:
    """Moves ``nbytes`` of rows behind a header of another length."""
    fh.seek(len(old_header))
    data = fh.read(nbytes)
    fh.seek(0)
    fh.write(header)
    fh.write(data)
    fh.truncate(len(header) + nbytes)


def fix_hint(directory: Path) -> str:
    """How to repair a damaged store: a synthetic world's is regenerated with make-world."""
    world = Path(directory).parent
    if (world / "world.json").is_file():
        return (
            f"regenerate the world: bevbert-jax make-world --world {world} --overwrite "
            "(with the config it was made with)"
        )
    return "the store is damaged: copy it again or rebuild it"


def verify_store(
    directory: str | os.PathLike, manifest: dict | None = None, full: bool = True
) -> list[tuple[str, str]]:
    """``[(file name, problem)]`` of an array store folder (see :meth:`ArrayStore.verify`)."""
    directory = Path(directory)
    if manifest is None:
        try:
            manifest = _read_manifest(directory)
        except DataError as e:
            return [(MANIFEST, str(e))]
    out = []
    for s in manifest.get("shards", []):
        for f in manifest.get("fields", {}):
            p = _shard_file(directory, int(s["index"]), f)
            problem = checksum.check_file(
                p, s.get("bytes", {}).get(f), s.get("sha256", {}).get(f), full=full
            )
            if problem:
                out.append((p.name, problem))
    return out


def _read_manifest(directory: Path) -> dict:
    mpath = directory / MANIFEST
    try:
        m = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(
            f"{mpath} is corrupt (not valid JSON: {e}); {fix_hint(directory)}"
        ) from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DataError(
            f"{mpath} is not a bevbert-jax array store manifest (format "
            f"{m.get('format') if isinstance(m, dict) else None!r}); open the "
            "folder of a store written by ArrayStoreWriter"
        )
    if m.get("version") != VERSION:
        raise DataError(
            f"{mpath}: array store version {m.get('version')} is not supported "
            f"(this code reads version {VERSION}); rebuild the store"
        )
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

    def __init__(
        self,
        out_dir: str | os.PathLike,
        fields: Mapping[str, Any],
        shard_size: int = 1024,
        mode: str = "w",
        overwrite: bool = False,
        attrs: Mapping[str, Any] | None = None,
    ):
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
                raise DataError(
                    f"{mpath}: the store holds fields {_describe(have)}, the writer "
                    f"was given {_describe(self.fields)}; append with the same "
                    "fields or write a new store"
                )
            self._shards = list(m["shards"])
            self.attrs = {**m.get("attrs", {}), **(attrs or {})}
        else:
            if mpath.is_file() and not overwrite:
                raise DataError(
                    f"{self.directory} already holds an array store; pass "
                    "mode='a' to append, overwrite=True to replace it, or another "
                    "folder"
                )
            self.directory.mkdir(parents=True, exist_ok=True)
            if mpath.is_file():
                for p in self.directory.glob("shard-*.npy"):
                    p.unlink()
            self._shards = []
            self.attrs = dict(attrs or {})
        for p in self.directory.glob("*.partial"):  # leftovers of a crashed writer
            p.unlink()
        self._known = {(s, v) for shard in self._shards for s, v in shard["keys"]}
        self._buf: dict[str, Any] | None = None  # field -> open .partial file
        self._buf_keys: list[Key] = []
        self._closed = False
        self._write_manifest(complete=False)

    # -- manifest / shards
    def _write_manifest(self, complete: bool) -> None:
        fileio.write_json(
            self.directory / MANIFEST,
            {
                "format": FORMAT,
                "version": VERSION,
                "complete": complete,
                "shard_size": self.shard_size,
                "fields": {
                    f: {"shape": list(s), "dtype": d.str} for f, (s, d) in self.fields.items()
                },
                "num_keys": sum(s["count"] for s in self._shards),
                "shards": self._shards,
                "attrs": self.attrs,
            },
        )

    def _partial(self, field: str) -> Path:
        return _shard_file(self.directory, len(self._shards), field).with_suffix(".npy.partial")

    def _open_buffer(self) -> None:
        """Creates the shard in progress: one sparse ``.npy.partial`` per field, sized for
        ``shard_size`` rows. Rows are written with ordinary ``pwrite`` calls (not through a
        memory map), so a full disk is an ``OSError`` (ENOSPC), never a SIGBUS."""
        self._buf, self._header_len = {}, {}
        for f, (s, d) in self.fields.items():
            path = self._partial(f)
            header = _npy_header((self.shard_size, *s), d)
            self._header_len[f] = len(header)
            fh = open(path, "w+b")
            try:
                fh.write(header)
                fh.truncate(len(header) + self.shard_size * _row_bytes(s, d))
            except BaseException:
                fh.close()
                raise
            self._buf[f] = fh
        self._buf_keys = []

    def _write_row(self, field: str, i: int, row: np.ndarray) -> None:
        shape, dtype = self.fields[field]
        data = np.ascontiguousarray(row, dtype=dtype).tobytes()
        fh = self._buf[field]
        offset = self._header_len[field] + i * len(data)
        view = memoryview(data)
        while view:
            n = os.pwrite(fh.fileno(), view, offset)
            view, offset = view[n:], offset + n

    def _close_buffer(self) -> None:
        for fh in (self._buf or {}).values():
            fh.close()
        self._buf = None

    def _commit_shard(self) -> None:
        n = len(self._buf_keys)
        if self._buf is None or n == 0:
            return
        index = len(self._shards)
        sums, sizes = {}, {}
        for f, (s, d) in self.fields.items():
            fh = self._buf[f]
            if n < self.shard_size:  # the last shard: n rows, the header says so
                header = _npy_header((n, *s), d)
                old = _npy_header((self.shard_size, *s), d)
                if len(header) == len(old):
                    os.pwrite(fh.fileno(), header, 0)
                    fh.truncate(len(header) + n * _row_bytes(s, d))
                else:  # pragma: no cover - numpy pads headers so their length does not change
                    _rewrite_rows(fh, old, header, n * _row_bytes(s, d))
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            src = self._partial(f)
            sums[f], sizes[f] = checksum.file_sha256(src)
            os.replace(src, _shard_file(self.directory, index, f))
        fileio.fsync_dir(self.directory)
        self._buf = None
        self._shards.append(
            {
                "index": index,
                "count": n,
                "keys": [[s, v] for s, v in self._buf_keys],
                "bytes": sizes,
                "sha256": sums,
            }
        )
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
            raise DataError(
                f"{self.directory}: viewpoint {vp} of scan {scan} was already "
                "added; skip keys that are `in` the writer when resuming"
            )
        missing = [f for f in self.fields if f not in arrays]
        extra = [f for f in arrays if f not in self.fields]
        if missing or extra:
            raise DataError(
                f"{self.directory}: add({scan}, {vp}) got fields "
                f"{sorted(arrays)}, the store holds {sorted(self.fields)}"
                + (f" (missing {', '.join(missing)})" if missing else "")
                + (f" (unknown {', '.join(extra)})" if extra else "")
            )
        rows = {}
        for f, (shape, dtype) in self.fields.items():
            a = np.asarray(arrays[f])
            if a.shape != shape:
                raise DataError(
                    f"{self.directory}: field {f} of {scan}/{vp} has shape "
                    f"{a.shape}, the store holds {shape}"
                )
            rows[f] = _cast(a, dtype, f"{self.directory}: field {f} of {scan}/{vp}")
        if self._buf is None:
            self._open_buffer()
        i = len(self._buf_keys)
        for f, row in rows.items():
            self._write_row(f, i, row)
        self._buf_keys.append((scan, vp))
        self._known.add((scan, vp))
        if len(self._buf_keys) == self.shard_size:
            self._commit_shard()

    def absorb(self, other: str | os.PathLike) -> int:
        """Moves the shards of another store with the same fields into this one: renamed, their
        checksums kept, the other store's manifest removed (several hosts' parts, merged).

        Returns:
          the viewpoints moved.
        """
        other = Path(other)
        m = _read_manifest(other)
        have = {f: (tuple(v["shape"]), np.dtype(v["dtype"])) for f, v in m["fields"].items()}
        if have != self.fields:
            raise DataError(
                f"{other} holds fields {_describe(have)}, {self.directory} "
                f"{_describe(self.fields)}: only stores of the same fields merge"
            )
        self._commit_shard()
        keys = [(s, v) for shard in m["shards"] for s, v in shard["keys"]]
        dup = [k for k in keys if k in self._known]
        if dup:
            raise DataError(f"{other} and {self.directory} both hold {dup[0][0]}_{dup[0][1]}")
        moved = 0
        for shard in m["shards"]:
            index = len(self._shards)
            for f in self.fields:
                os.replace(
                    _shard_file(other, int(shard["index"]), f),
                    _shard_file(self.directory, index, f),
                )
            self._shards.append({**shard, "index": index})
            self._known.update((s, v) for s, v in shard["keys"])
            moved += int(shard["count"])
            self._write_manifest(complete=False)
        fileio.fsync_dir(self.directory)
        (other / MANIFEST).unlink()
        return moved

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
            except Exception:  # the original error matters more
                self._close_buffer()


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
            raise DataError(
                f"{self.directory} has no {MANIFEST}: not an array store (write "
                "one with ArrayStoreWriter, or pass an HDF5 file)"
            )
        m = _read_manifest(self.directory)
        if not m.get("complete") and not allow_incomplete:
            raise DataError(
                f"array store {self.directory} is incomplete (its writer did not "
                "close); finish it with ArrayStoreWriter(..., mode='a') or pass "
                "allow_incomplete=True"
            )
        self.manifest = m
        self._fields = {
            f: (tuple(v["shape"]), np.dtype(v["dtype"])) for f, v in m["fields"].items()
        }
        self._index: dict[Key, tuple[int, int]] = {}
        for shard in m["shards"]:
            for row, (scan, vp) in enumerate(shard["keys"]):
                self._index[(scan, vp)] = (int(shard["index"]), row)
        self._maps: dict[tuple[int, str], np.ndarray] = {}
        self._shard_meta = {int(s["index"]): s for s in m["shards"]}

    @property
    def fix(self) -> str:
        """How to repair this store (for messages)."""
        return fix_hint(self.directory)

    @property
    def fields(self) -> dict[str, FieldSpec]:
        return dict(self._fields)

    def fingerprint(self) -> str:
        """A hash of the store's content: fields, keys, attrs and every shard's checksum (or
        size, for stores written before checksums were recorded). Cheap: read from the
        manifest, not the shards; a regenerated world has another fingerprint."""
        m = self.manifest
        blob = dict(
            fields=m["fields"],
            attrs=m.get("attrs", {}),
            shards=[
                [s["index"], s["count"], s["keys"], s.get("sha256"), s.get("bytes")]
                for s in m["shards"]
            ],
        )
        return checksum.bytes_sha256(json.dumps(blob, sort_keys=True).encode())[:16]

    def verify(self, full: bool = True) -> list[tuple[str, str]]:
        """``[(file name, problem)]`` for every shard file that is missing, truncated or
        corrupt (``full=False``: sizes only). Empty when the store is intact."""
        return verify_store(self.directory, self.manifest, full=full)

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
            rec = self._shard_meta.get(shard, {})
            # the checksum once per shard file and process: a flipped byte is refused, not read
            problem = checksum.check_file(
                p, rec.get("bytes", {}).get(field), rec.get("sha256", {}).get(field)
            )
            if problem:
                raise DataError(
                    f"array store {self.directory}: shard file {p.name} is {problem}; {self.fix}"
                )
            try:
                mm = np.load(p, mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:
                raise DataError(
                    f"array store {self.directory}: shard file {p.name} cannot be "
                    f"read ({e}); {self.fix}"
                ) from None
            shape, dtype = self._fields[field]
            if mm.shape[1:] != shape or mm.dtype != dtype:
                raise DataError(
                    f"array store {self.directory}: {p.name} holds {mm.shape} "
                    f"{mm.dtype}, the manifest says [n, {shape}] {dtype}; "
                    "rebuild the store"
                )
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
