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
  40 (misc, ``semantic_zero_as=40``) so :func:`bevbert_jax.maps.metric.semantic_labels` gives the
  same 40-class targets up to the order of the labels (misc is our label 39, their label 0).
"""

from bevbert_jax.world.observations.array_store import (
    ArrayStore,
    ArrayStoreWriter,
    viewpoint_bytes,
)
from bevbert_jax.world.observations.base import (
    DEFAULT_DTYPES,
    DEPTH_SCALE,
    FIELD_NAMES,
    MemoryStore,
    ObservationStore,
)
from bevbert_jax.world.observations.composite import CompositeStore, copy_store, open_store
from bevbert_jax.world.observations.hdf5 import H5Store, write_authors_files

__all__ = [
    "DEFAULT_DTYPES",
    "DEPTH_SCALE",
    "FIELD_NAMES",
    "ArrayStore",
    "ArrayStoreWriter",
    "CompositeStore",
    "H5Store",
    "MemoryStore",
    "ObservationStore",
    "copy_store",
    "open_store",
    "viewpoint_bytes",
    "write_authors_files",
]
