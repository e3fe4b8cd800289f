"""REVERIE object observations: per (scan, viewpoint), the objects seen there.

One interface, :class:`ObjectStore` (``store.get(scan, vp) -> Objects``), two backends:

- :class:`H5ObjectStore`: an HDF5 file in the authors' layout (MarSaKi/VLN-BEVBert, as read by
  ``pretrain_src/data/dataset.py`` ``get_scanvp_feature`` / ``get_traj_pano_fts`` and
  ``map_nav_src/reverie/data_utils.py`` ``ObjectFeatureDB``; their REVERIE file is
  ``REVERIE/features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5``). One dataset per
  viewpoint under the key ``{scan}_{vp}`` (a viewpoint without objects has no dataset), shape
  ``[n, Fo + Cobj]``: the object's image feature (768-d ViT) followed by ``Cobj`` class
  logits (1000 ImageNet classes); the reference's MRC target is ``softmax`` of the logits.
  The dataset's attributes hold, per object, ``directions`` ``[n, 2]`` (heading, elevation in
  radians, absolute: the agent heading is subtracted when the angle feature is built),
  ``sizes`` ``[n, 2]`` (box width, height in pixels of a 640 x 480 image), ``bboxes``
  ``[n, 4]`` (read, not used) and ``obj_ids`` ``[n]`` (the REVERIE object ids, as strings).
  The box feature is ``[h / 480, w / 640, h * w / (640 * 480)]``. A root attribute
  ``image_size = [W, H]`` (ours; the synthetic world writes ``[224, 224]``) overrides the
  640 x 480 image. :func:`write_h5_objects` writes this layout (the synthetic world uses it, so
  real and synthetic objects go through the same reader).
- :class:`MemoryObjectStore`: a dict in memory (tests).

Order: :func:`select` keeps up to ``max_objects`` objects of a viewpoint, **largest box first**
(box area ``w * h`` in pixels, descending; equal areas keep the store's order). The reference
keeps the first ``max_objects`` in file order; the synthetic world writes its objects in this
order already, so for it both rules agree.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.world import layout

REFERENCE_IMAGE_SIZE = (640, 480)  # (W, H) of the authors' object boxes
REFERENCE_FILE = layout.OBJECTS_FILE
SYNTHETIC_FILE = layout.SYNTHETIC_OBJECTS  # what make-world writes


@dataclass(frozen=True)
class Objects:
    """The objects seen from one viewpoint (``n`` may be 0).

    Attributes:
      ids: int64 ``[n]`` object ids (REVERIE ``objId``).
      feats: float32 ``[n, Fo]`` image features.
      probs: float32 ``[n, Cobj]`` class distribution (rows sum to 1; the MRC targets).
      headings, elevations: float32 ``[n]`` absolute direction (radians, heading clockwise
        from +y, elevation up positive).
      sizes: float32 ``[n, 2]`` box ``(w, h)`` in pixels of an ``image_size`` image.
      image_size: ``(W, H)`` of that image.
    """

    ids: np.ndarray
    feats: np.ndarray
    probs: np.ndarray
    headings: np.ndarray
    elevations: np.ndarray
    sizes: np.ndarray
    image_size: tuple[int, int] = REFERENCE_IMAGE_SIZE

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def boxes(self) -> np.ndarray:
        """float32 ``[n, 3]`` box features ``[h / H, w / W, h * w / (H * W)]``."""
        w_img, h_img = self.image_size
        w, h = self.sizes[:, 0] / w_img, self.sizes[:, 1] / h_img
        return np.stack([h, w, h * w], -1).astype(np.float32).reshape(-1, 3)

    def take(self, idx) -> Objects:
        """The objects at positions ``idx`` (in that order)."""
        i = np.asarray(idx, np.int64)
        return Objects(
            self.ids[i],
            self.feats[i],
            self.probs[i],
            self.headings[i],
            self.elevations[i],
            self.sizes[i],
            self.image_size,
        )


def empty(feat_dim: int, prob_size: int, image_size=REFERENCE_IMAGE_SIZE) -> Objects:
    z = np.zeros(0, np.float32)
    return Objects(
        np.zeros(0, np.int64),
        np.zeros((0, feat_dim), np.float32),
        np.zeros((0, prob_size), np.float32),
        z,
        z,
        np.zeros((0, 2), np.float32),
        tuple(image_size),
    )


def select(objs: Objects, max_objects: int) -> np.ndarray:
    """Positions of the objects a step keeps: up to ``max_objects``, largest box area first,
    equal areas in the store's order (the module doc)."""
    area = objs.sizes[:, 0].astype(np.float64) * objs.sizes[:, 1]
    return np.argsort(-area, kind="stable")[: max(int(max_objects), 0)].astype(np.int64)


def softmax(logits: np.ndarray) -> np.ndarray:
    x = np.asarray(logits, np.float64)
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return (e / e.sum(-1, keepdims=True)).astype(np.float32)


class ObjectStore(abc.ABC):
    """Objects per ``(scan, viewpoint)``; every viewpoint has an answer (maybe no objects).

    Attributes:
      path: where the data lives (for messages).
      feat_dim: ``Fo``; prob_size: ``Cobj``.
    """

    path: str = ""
    feat_dim: int
    prob_size: int

    @abc.abstractmethod
    def get(self, scan: str, vp: str) -> Objects:
        """The objects seen from ``vp`` (an empty :class:`Objects` when there are none)."""

    def describe(self) -> dict:
        """What the maps manifest records of this store (its config hash includes it)."""
        return dict(objects=self.path, obj_feat_dim=self.feat_dim, obj_prob_size=self.prob_size)


class MemoryObjectStore(ObjectStore):
    """Objects held in a dict ``{(scan, vp): Objects}`` (tests)."""

    def __init__(
        self,
        data: Mapping[tuple[str, str], Objects],
        feat_dim: int,
        prob_size: int,
        path: str = "<memory objects>",
    ):
        self.path, self.feat_dim, self.prob_size = path, int(feat_dim), int(prob_size)
        self._data = dict(data)
        for k, o in self._data.items():
            if o.feats.shape[1:] != (self.feat_dim,) or o.probs.shape[1:] != (self.prob_size,):
                raise DataError(
                    f"{path}: {k} has features {o.feats.shape} and class "
                    f"distributions {o.probs.shape}, expected [n, {feat_dim}] and "
                    f"[n, {prob_size}]"
                )

    def get(self, scan: str, vp: str) -> Objects:
        o = self._data.get((scan, vp))
        return o if o is not None else empty(self.feat_dim, self.prob_size)


class H5ObjectStore(ObjectStore):
    """The authors' object-feature HDF5 file (the module doc gives the layout).

    Args:
      path: the ``.hdf5`` file.
      feat_dim: ``model.obj_feat_dim``: the leading feature columns.
      prob_size: ``model.obj_prob_size``: the trailing class-logit columns; a dataset must
        have exactly ``feat_dim + prob_size`` columns.

    The file is opened on first use and kept open (re-opened after a fork).
    """

    def __init__(self, path: str | os.PathLike, feat_dim: int, prob_size: int):
        self.file = Path(path)
        self.path = str(self.file)
        self.feat_dim, self.prob_size = int(feat_dim), int(prob_size)
        if not self.file.is_file():
            raise DataError(
                f"object features {self.file} do not exist; set "
                "--config.data.objects to the REVERIE object-feature file "
                f"({Path(REFERENCE_FILE).name}) or make the synthetic world"
            )
        self._handle = None
        self._pid = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_handle"] = None
        return state

    def _h5(self):
        if self._handle is None or self._pid != os.getpid():
            import h5py  # lazy: start-up (h5py only for HDF5 object files)

            try:
                self._handle = h5py.File(self.file, "r")
            except OSError as e:
                raise DataError(
                    f"{self.file} is not a readable HDF5 file ({e}); re-download it"
                ) from None
            self._pid = os.getpid()
        return self._handle

    @property
    def image_size(self) -> tuple[int, int]:
        size = self._h5().attrs.get("image_size")
        if size is None:
            return REFERENCE_IMAGE_SIZE
        return int(size[0]), int(size[1])

    def describe(self) -> dict:
        return {**super().describe(), "objects_bytes": self.file.stat().st_size}

    def keys(self) -> list[tuple[str, str]]:
        """``(scan, viewpoint)`` of every viewpoint with objects (a dataset in the file)."""
        return [tuple(k.split("_", 1)) for k in self._h5() if "_" in k]

    def get(self, scan: str, vp: str) -> Objects:
        h5 = self._h5()
        key = f"{scan}_{vp}"
        if key not in h5:
            return empty(self.feat_dim, self.prob_size, self.image_size)
        ds = h5[key]
        where = f"{self.file}: dataset {key}"
        data = np.asarray(ds[...], np.float32)
        want = self.feat_dim + self.prob_size
        if data.ndim != 2 or data.shape[1] != want:
            raise DataError(
                f"{where} has shape {data.shape}, expected [n, {want}] = "
                f"model.obj_feat_dim={self.feat_dim} feature columns + "
                f"model.obj_prob_size={self.prob_size} class logits; set those "
                "two keys to the file's layout"
            )
        n = data.shape[0]
        attrs = ds.attrs
        missing = [a for a in ("directions", "sizes", "obj_ids") if a not in attrs]
        if missing:
            raise DataError(
                f"{where} lacks the attribute(s) {', '.join(missing)}; is this a "
                "REVERIE object-feature file?"
            )
        dirs = np.asarray(attrs["directions"], np.float32).reshape(-1, 2)
        sizes = np.asarray(attrs["sizes"], np.float32).reshape(-1, 2)
        raw_ids = np.asarray(attrs["obj_ids"]).reshape(-1)
        if not len(dirs) == len(sizes) == len(raw_ids) == n:
            raise DataError(
                f"{where}: {n} objects but {len(dirs)} directions, {len(sizes)} "
                f"sizes and {len(raw_ids)} obj_ids"
            )
        try:
            ids = np.array(
                [int(x.decode() if isinstance(x, bytes) else x) for x in raw_ids], np.int64
            )
        except ValueError:
            raise DataError(f"{where}: obj_ids {raw_ids[:3].tolist()} are not integers") from None
        return Objects(
            ids,
            data[:, : self.feat_dim],
            softmax(data[:, self.feat_dim :]),
            dirs[:, 0].copy(),
            dirs[:, 1].copy(),
            sizes,
            self.image_size,
        )

    def close(self) -> None:
        if self._handle is not None and self._pid == os.getpid():
            self._handle.close()
        self._handle = None


def write_h5_objects(
    path: str | os.PathLike,
    entries: Iterable[tuple[str, str, dict[str, np.ndarray]]],
    image_size: tuple[int, int] = REFERENCE_IMAGE_SIZE,
    dtype: str = "float16",
    h5file=None,
) -> int:
    """Writes objects in the authors' layout (module doc); returns the number of datasets.

    Args:
      path: the ``.hdf5`` file (ignored when ``h5file`` is given).
      entries: ``(scan, vp, arrays)`` with ``feats [n, Fo]``, ``logits [n, Cobj]``,
        ``headings``, ``elevations`` ``[n]``, ``sizes [n, 2]`` (w, h) and ``ids [n]``; a
        viewpoint with no objects is skipped (no dataset, as in the authors' file).
      image_size: ``(W, H)`` of the boxes, written as the root attribute ``image_size``.
      dtype: of the feature + logit rows.
      h5file: an open, writable ``h5py.File`` to add to (make-world writes house by house).
    """
    import h5py  # lazy: start-up (h5py only for HDF5 object files)

    f = h5file if h5file is not None else h5py.File(path, "w")
    try:
        f.attrs["image_size"] = np.asarray(image_size, np.int32)
        count = 0
        for scan, vp, a in entries:
            n = len(a["ids"])
            if n == 0:
                continue
            data = np.concatenate([a["feats"], a["logits"]], 1).astype(dtype)
            ds = f.create_dataset(f"{scan}_{vp}", data=data)
            ds.attrs["directions"] = np.stack([a["headings"], a["elevations"]], 1).astype(
                np.float32
            )
            sizes = np.asarray(a["sizes"], np.float32).reshape(n, 2)
            ds.attrs["sizes"] = sizes
            ds.attrs["bboxes"] = np.asarray(
                a.get("bboxes", np.concatenate([np.zeros((n, 2), np.float32), sizes], 1)),
                np.float32,
            )
            ds.attrs.create("obj_ids", [str(int(i)) for i in a["ids"]], dtype=h5py.string_dtype())
            count += 1
        return count
    finally:
        if h5file is None:
            f.close()


def default_path(config) -> Path:
    """The object file of a config (:func:`bevbert_jax.world.layout.objects`): the one found,
    else the first name tried (for the message)."""
    inp = layout.objects(config)
    return inp.found or inp.candidates[0]


def open_objects(config, path: str | os.PathLike | None = None) -> H5ObjectStore:
    """The object store of a config (``model.obj_feat_dim`` / ``obj_prob_size`` columns)."""
    m = config.model
    return H5ObjectStore(
        path if path is not None else default_path(config),
        int(m.obj_feat_dim),
        int(m.obj_prob_size),
    )
