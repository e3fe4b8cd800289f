"""Our Flax params -> a PyTorch state dict with the reference's names (:func:`to_torch`)."""

from __future__ import annotations

import numpy as np
from flax import traverse_util

from bevbert_jax.convert import mapping


def to_torch(params, layout: str = "pretrain") -> dict[str, np.ndarray]:
    """Our params -> a state dict with the reference's names (numpy float32 arrays).

    Args:
      params: our parameter tree (arrays or numpy).
      layout: ``pretrain`` (encoders under ``bert.``, heads at top level, as
        GlocalTextPathCMTPreTraining), ``finetune`` (all under ``vln_bert.``, as the
        fine-tuning agent's VLNBert), ``canonical`` (no prefix).

    Returns:
      ``{name: array}``, including ``mlm_head.predictions.decoder.weight`` (= the word
      embeddings) when there is an MLM head, as torch's tied state dicts do.
    """
    if layout not in ("pretrain", "finetune", "canonical"):
        raise ValueError(f"unknown layout {layout!r}; use pretrain, finetune or canonical")
    flat = {k: np.asarray(v, np.float32) for k, v in traverse_util.flatten_dict(params).items()}
    mapping.permute_msi_rows(flat, to_ours=False)
    canon: dict[str, np.ndarray] = {}
    inproj: dict[str, dict[int, np.ndarray]] = {}
    for e in mapping.entries(flat):
        v = flat[e.path]
        if e.kind == "dense_w":
            canon[e.torch_name] = np.ascontiguousarray(v.T)
        elif e.kind == "inproj_w":
            inproj.setdefault(e.torch_name, {})[e.part] = v.T
        elif e.kind == "inproj_b":
            inproj.setdefault(e.torch_name, {})[e.part] = v
        else:
            canon[e.torch_name] = v
    for name, parts in inproj.items():
        canon[name] = np.concatenate([parts[0], parts[1], parts[2]], axis=0)
    if ("mlm_head", "bias") in flat:
        canon[mapping.TIED_DECODER] = flat[("text", "embeddings", "word_embeddings", "embedding")]
    if layout == "canonical":
        return canon
    if layout == "finetune":
        return {f"vln_bert.{k}": v for k, v in canon.items()}
    return {
        (k if k.startswith(mapping.HEAD_PREFIXES) else f"bert.{k}"): v for k, v in canon.items()
    }


__all__ = ["to_torch"]
