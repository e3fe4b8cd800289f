"""Source-specific renaming of a PyTorch state dict onto the canonical names of ``mapping``.

Canonical names are the official BEVBert model's without its ``bert.`` / ``vln_bert.`` prefix
(see :mod:`bevbert_jax.convert.mapping`). Sources: ``bevbert`` (the authors' pre-training or
fine-tuning checkpoints), ``lxmert`` (``model_LXRT.pth``: language layers, cross-modal layers
copied into both map encoders, MLM head; the rest unused) and ``xlmr`` (Hugging Face XLM-R /
RoBERTa: text encoder and MLM head).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from bevbert_jax.convert import mapping
from bevbert_jax.convert.torch_io import to_numpy
from bevbert_jax.errors import DataError

SOURCES = ("auto", "bevbert", "lxmert", "xlmr")


def _strip(name: str, prefixes: tuple[str, ...]) -> str:
    changed = True
    while changed:
        changed = False
        for p in prefixes:
            if name.startswith(p):
                name, changed = name[len(p) :], True
    return name


def _ln_alias(name: str) -> str:
    if name.endswith(".gamma"):
        return name[: -len("gamma")] + "weight"
    if name.endswith(".beta"):
        return name[: -len("beta")] + "bias"
    return name


def detect_source(names) -> str:
    """Guesses the checkpoint family from its key names."""
    names = list(names)
    if any(
        "encoder.x_layers" in n and "global_encoder" not in n and "local_encoder" not in n
        for n in names
    ):
        return "lxmert"
    if any("lang_encoder." in n or "global_encoder." in n or "local_encoder." in n for n in names):
        return "bevbert"
    if any(n.startswith(("roberta.", "lm_head.")) for n in names) or any(
        n.startswith("encoder.layer.") for n in names
    ):
        return "xlmr"
    raise DataError(
        "cannot tell the checkpoint's source from its keys (e.g. "
        f"{names[:3]}); pass source='lxmert', 'bevbert' or 'xlmr'"
    )


def canonicalise(state: Mapping[str, Any], source: str, notes: list[str]):
    """Renames a state dict to canonical names.

    Returns:
      (canonical {name: array}, {canonical name: original key}, [unused original keys]).
    """
    canon: dict[str, np.ndarray] = {}
    origin: dict[str, str] = {}
    unused: list[str] = []

    def put(name, key, value):
        canon[name] = value
        origin[name] = key

    for key, value in state.items():
        value = to_numpy(value)
        name = _ln_alias(_strip(key, ("module.",)))
        if source == "bevbert":
            put(_strip(name, ("vln_bert.", "bert.", "module.")), key, value)
        elif source == "lxmert":
            if name.startswith("bert.embeddings."):
                put(name[len("bert.") :], key, value)
            elif name.startswith("bert.encoder.layer."):
                put("lang_encoder.layer." + name[len("bert.encoder.layer.") :], key, value)
            elif name.startswith("bert.encoder.x_layers."):
                rest = name[len("bert.encoder.x_layers.") :]
                put("global_encoder.encoder.x_layers." + rest, key, value)
                put("local_encoder.encoder.x_layers." + rest, key, value)
            elif name.startswith("cls.predictions."):
                put("mlm_head.predictions." + name[len("cls.predictions.") :], key, value)
            else:
                unused.append(key)
        elif source == "xlmr":
            name = _strip(name, ("roberta.",))
            if name.startswith("embeddings.") and not name.endswith("position_ids"):
                put(name, key, value)
            elif name.startswith("encoder.layer."):
                put("lang_encoder.layer." + name[len("encoder.layer.") :], key, value)
            elif name.startswith("lm_head.dense."):
                put("mlm_head.predictions.transform.dense." + name.split(".")[-1], key, value)
            elif name.startswith("lm_head.layer_norm."):
                put("mlm_head.predictions.transform.LayerNorm." + name.split(".")[-1], key, value)
            elif name == "lm_head.bias":
                put("mlm_head.predictions.bias", key, value)
            elif name == "lm_head.decoder.weight":
                put(mapping.TIED_DECODER, key, value)
            elif name == "lm_head.decoder.bias":
                notes.append(
                    f"{key}: the same tensor as lm_head.bias in HF models; not loaded separately"
                )
            else:
                unused.append(key)
        else:
            raise ValueError(f"unknown source {source!r}; use one of {SOURCES}")
    return canon, origin, unused


__all__ = ["SOURCES", "canonicalise", "detect_source"]
