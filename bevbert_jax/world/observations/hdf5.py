"""The authors' HDF5 feature files as an observation store (converted to our layout on read)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.world.observations.base import (
    DEPTH_SCALE,
    FIELD_NAMES,
    FieldSpec,
    Key,
    ObservationStore,
    _key,
    _split_key,
)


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

    def __init__(
        self,
        path: str | os.PathLike,
        field: str | None = None,
        *,
        feat_dim: int | None = None,
        depth_scale: float = DEPTH_SCALE,
        semantic_zero_as: int = 40,
    ):
        self.file = Path(path)
        self.path = str(self.file)
        if not self.file.is_file():
            raise DataError(
                f"HDF5 store {self.file} does not exist; download the authors' "
                "feature file (e.g. img_features/depth_14x14.hdf5) or pass the "
                "folder of an array store"
            )
        field = field or _guess_field(self.file)
        if field not in FIELD_NAMES:
            raise DataError(
                f"HDF5 store {self.file}: field {field!r} unknown; pass "
                f"field= one of {', '.join(FIELD_NAMES)}"
            )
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
            import h5py  # lazy: start-up (h5py only when an HDF5 store is opened)

            try:
                self._handle = h5py.File(self.file, "r")
            except OSError as e:
                raise DataError(
                    f"{self.file} is not a readable HDF5 file ({e}); re-download it"
                ) from None
            self._pid = os.getpid()
        return self._handle

    def _convert(self, raw: np.ndarray, key: str) -> np.ndarray:
        f = self.field
        where = f"HDF5 store {self.file}: dataset {key}"
        if raw.dtype.kind not in "fiub":  # byte strings or objects parse later, deep in a loader
            raise DataError(
                f"{where} holds {raw.dtype} values, not numbers; write the features as "
                "float arrays (e.g. h5py create_dataset(key, data=np.float32 array))"
            )
        if f == "view_feats":
            if raw.ndim != 2 or raw.shape[0] != 36:
                raise DataError(
                    f"{where} has shape {raw.shape}, expected [36, F] view "
                    "features; pass the right field="
                )
            if self.feat_dim is not None:
                if raw.shape[1] < self.feat_dim:
                    raise DataError(
                        f"{where} has {raw.shape[1]} columns, feat_dim asks for "
                        f"{self.feat_dim}; lower feat_dim"
                    )
                raw = raw[:, : self.feat_dim]
            return np.ascontiguousarray(raw)
        if f == "grid_feats":
            if raw.ndim == 3 and raw.shape[:2] == (12, 196):
                return raw.reshape(12, 14, 14, raw.shape[2])
            if raw.ndim == 4 and raw.shape[:3] == (12, 14, 14):
                return raw
            raise DataError(
                f"{where} has shape {raw.shape}, expected [12, 196, D] or "
                "[12, 14, 14, D] grid features; pass the right field="
            )
        if raw.shape != (12, 14, 14):
            raise DataError(
                f"{where} has shape {raw.shape}, expected [12, 14, 14] {f}; pass the right field="
            )
        if f == "depth":
            d = raw.astype(np.float32)
            if self.depth_scale != 1.0 and d.size and float(d.max()) > 1.0 + 1e-3:
                raise DataError(
                    f"{where} holds depths up to {float(d.max()):.2f}, more than "
                    "the 0..1 of a normalised depth file: it stores metres, pass "
                    "depth_scale=1.0"
                )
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


def write_authors_files(
    store: ObservationStore,
    out_dir: str | os.PathLike,
    names: dict[str, str],
    progress: bool = True,
) -> list[Path]:
    """Writes ``store``'s fields in the authors' HDF5 layout (what :class:`H5Store` reads).

    Args:
      names: ``{field: file name}`` of the fields to write, e.g. ``{"depth": "depth_14x14.hdf5"}``.

    Layouts: views ``[36, F]`` float32; grid ``[12, 196, D]`` float16, gzip; depth ``[12, 14,
    14]`` float32 divided by :data:`DEPTH_SCALE` and clipped to 1 (their Habitat depth stops at
    10 m); semantics ``[12, 14, 14]`` uint8, gzip, ``index % 40`` with every index outside 1..40
    taken as 40 (misc). Existing files are refused, never overwritten; a file is written under a
    temporary name and renamed when complete.

    Returns:
      the files written.
    """
    import h5py
    from tqdm import tqdm

    out = Path(out_dir)
    targets = {f: out / n for f, n in names.items()}
    for f, p in targets.items():
        if f not in store.fields:
            raise DataError(f"{store.path} has no {f} to write to {p}")
        if p.exists():
            raise DataError(f"{p} exists; remove it or write the HDF5 files elsewhere")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    keys = store.keys()
    for f, p in targets.items():
        tmp = p.with_name(p.name + ".partial")
        with h5py.File(tmp, "w") as h5:
            for scan, vp in tqdm(keys, desc=p.name, unit="viewpoint", disable=not progress):
                a = store.get(scan, vp, [f])[f]
                opts: dict = {}
                if f == "view_feats":
                    a = a.astype(np.float32)
                elif f == "grid_feats":
                    a, opts = a.reshape(12, 196, -1).astype(np.float16), {"compression": "gzip"}
                elif f == "depth":
                    a = np.clip(a.astype(np.float32) / np.float32(DEPTH_SCALE), 0.0, 1.0)
                else:
                    s = a.astype(np.int64)
                    a = (np.where((s < 1) | (s > 40), 40, s) % 40).astype(np.uint8)
                    opts = {"compression": "gzip"}
                h5.create_dataset(_key(scan, vp), data=a, **opts)
        tmp.replace(p)
        written.append(p)
    return written
