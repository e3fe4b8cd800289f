"""The on-disk format of a maps folder: names, version, and the record codec.

A record is a dict of numpy arrays and python values, msgpack-encoded (arrays as dtype, shape
and raw bytes), one per ArrayRecord entry. :mod:`bevbert_jax.maps.build` writes them,
:mod:`bevbert_jax.maps.dataset` reads them.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

FORMAT = "bevbert-jax-maps"


VERSION = 1


MANIFEST = "manifest.json"


SHARD_PATTERN = "records-{:05d}.array_record"


# ---- record codec: msgpack with numpy arrays ------------------------------------------------
def _pack_default(o):
    if isinstance(o, np.ndarray):
        return {"__nd__": [o.dtype.str, list(o.shape), np.ascontiguousarray(o).tobytes()]}
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot encode {type(o).__name__}")


def _unpack_hook(d):
    nd = d.get("__nd__") if len(d) == 1 else None
    if nd is not None:
        dtype, shape, buf = nd
        return np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape)
    return d


def encode_record(record: dict[str, Any]) -> bytes:
    """Serialises a dict of numpy arrays / python values (msgpack)."""
    return msgpack.packb(record, default=_pack_default, use_bin_type=True)


def decode_record(data: bytes) -> dict[str, Any]:
    """Inverse of :func:`encode_record` (arrays are read-only views of ``data``)."""
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)
