"""Reading PyTorch checkpoint files into ``{name: numpy array}``; the only place torch is imported.

:func:`load_torch_file` unwraps the containers the reference saves (the fine-tuning agent's
``{'vln_bert': {'state_dict': ...}, 'critic': ...}``, or a ``state_dict`` / ``model`` /
``module`` entry) and notes what it skipped. :func:`to_numpy` turns a tensor or array into numpy
without importing torch.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from bevbert_jax.errors import DataError


def to_numpy(v: Any) -> np.ndarray:
    """A torch tensor (half precision widened to float32) or array-like -> numpy."""
    if hasattr(v, "detach"):  # a torch tensor, without importing torch
        v = v.detach().cpu()
        if str(v.dtype) in ("torch.bfloat16", "torch.float16"):
            v = v.float()
        return v.numpy()
    return np.asarray(v)


def tensor_dict(obj: Any, path: str, notes: list[str]) -> dict[str, Any]:
    """Finds the state dict inside a loaded checkpoint object."""
    if isinstance(obj, Mapping) and "vln_bert" in obj and isinstance(obj["vln_bert"], Mapping):
        inner = obj["vln_bert"].get("state_dict", obj["vln_bert"])
        others = sorted(k for k in obj if k != "vln_bert")
        if others:
            notes.append(f"{path}: took 'vln_bert' state_dict; ignored {others}")
        return dict(inner)
    for key in ("state_dict", "model", "module"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            notes.append(f"{path}: took the '{key}' entry")
            return dict(obj[key])
    if isinstance(obj, Mapping):
        return dict(obj)
    raise DataError(
        f"{path}: not a PyTorch state dict (got {type(obj).__name__}); pass a .pth/"
        ".pt file saved with torch.save(model.state_dict())"
    )


def load_torch_file(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], list[str]]:
    """Reads a ``.pth``/``.pt`` checkpoint into ``{name: numpy array}`` (imports torch here).

    Returns:
      (state dict, notes about what wrapper entries were skipped).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: checkpoint file not found; give the path of a .pth/.pt file")
    try:
        import torch  # optional: torch
    except ImportError as e:
        raise DataError(
            f"{path}: reading PyTorch files needs torch (pip install -e '.[torch]'),"
            " or pass a dict of numpy arrays to from_torch"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # re-raised with the file named
        raise DataError(
            f"{path}: torch.load failed ({type(e).__name__}: {e}); is it a PyTorch checkpoint?"
        ) from e
    notes: list[str] = []
    sd = tensor_dict(obj, path, notes)
    out = {}
    for k, v in sd.items():
        if hasattr(v, "detach") or isinstance(v, np.ndarray):
            out[k] = to_numpy(v)
        else:
            notes.append(f"{path}: skipped non-tensor entry {k!r}")
    return out, notes


__all__ = ["load_torch_file", "tensor_dict", "to_numpy"]
