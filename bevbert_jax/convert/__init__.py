"""PyTorch checkpoints <-> our Flax params: LXMERT init, official BEVBert, HF XLM-R / RoBERTa.

``from_torch(state_dict, config, source=...)`` takes a mapping of names to numpy arrays (or torch
tensors) — no torch needed — and returns ``(params, report)``. The report names every key it
could not use, every parameter it could not fill and every shape mismatch; a mismatch, or a
missing parameter without ``init_params`` to fall back on, raises
:class:`~bevbert_jax.errors.DataError`. Nothing is loaded silently: when anything was left
unmatched the report is logged as a warning.

Sources:

- ``lxmert``: ``model_LXRT.pth``: language layers -> text encoder, ``x_layers.i`` -> layer i of
  BOTH map encoders, ``cls.predictions`` -> MLM head; the rest (visual ``r_layers``, ``visn_fc``,
  pooler, QA heads) is reported unused. Everything LXMERT lacks (panorama encoder, map
  embeddings, HSAP/MSI heads) must come from ``init_params``.
- ``bevbert``: an official pre-training (``bert.*`` + heads) or fine-tuning checkpoint
  (``{'vln_bert': {'state_dict': {'vln_bert.*'}}}``, possibly ``module.``-prefixed).
- ``xlmr`` (also RoBERTa): Hugging Face PyTorch weights (``roberta.*`` or bare) -> text encoder
  (first ``text_layers`` layers) and the MLM head. XLM-R's single token-type row is tiled to
  ``type_vocab_size`` rows (as the authors do); its position ids start at ``padding_idx + 1 = 2``,
  so set ``model.text_position_offset=2`` (checked, reported) and ``model.pad_token_id=1``.

The MSI head's 40 output rows are permuted on the way in and out: the authors' semantic files
store ``mpcat40 index % 40`` (misc -> 0), so their row ``j`` is mpcat40 class ``j`` (``j`` >= 1)
or misc (``j = 0``), while our label ``l`` is mpcat40 class ``l + 1`` (misc = 39,
:mod:`bevbert_jax.world.classes`): our row ``l`` = their row ``(l + 1) % 40``.

``to_torch(params, layout=...)`` writes the reference's names back (``pretrain``: ``bert.*`` +
heads, ``finetune``: ``vln_bert.*``, ``canonical``: no prefix). ``load_torch_file(path)`` is the
only place torch is imported (lazily).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from flax import traverse_util

from bevbert_jax.convert import mapping
from bevbert_jax.errors import DataError

log = logging.getLogger(__name__)
SOURCES = ("auto", "bevbert", "lxmert", "xlmr")


@dataclasses.dataclass
class ConversionReport:
    """What a conversion did, key by key."""

    source: str
    loaded: list[str] = dataclasses.field(default_factory=list)  # our param paths filled
    missing: list[str] = dataclasses.field(default_factory=list)  # ours not in the checkpoint
    unused: list[str] = dataclasses.field(default_factory=list)  # checkpoint keys not used
    mismatched: list[str] = dataclasses.field(default_factory=list)  # 'name: theirs vs ours'
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No mismatch and nothing missing or unused."""
        return not (self.missing or self.unused or self.mismatched)

    def __str__(self) -> str:
        lines = [f"conversion from {self.source}: {len(self.loaded)} params loaded, "
                 f"{len(self.missing)} missing, {len(self.unused)} unused checkpoint keys, "
                 f"{len(self.mismatched)} shape mismatches"]
        for title, items in (("shape mismatch", self.mismatched), ("missing (kept at init)",
                             self.missing), ("unused", self.unused), ("note", self.notes)):
            lines.extend(f"  {title}: {x}" for x in items)
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# reading


def _to_numpy(v: Any) -> np.ndarray:
    if hasattr(v, "detach"):  # a torch tensor, without importing torch
        v = v.detach().cpu()
        if str(v.dtype) in ("torch.bfloat16", "torch.float16"):
            v = v.float()
        return v.numpy()
    return np.asarray(v)


def _tensor_dict(obj: Any, path: str, notes: list[str]) -> dict[str, Any]:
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
    raise DataError(f"{path}: not a PyTorch state dict (got {type(obj).__name__}); pass a .pth/"
                    ".pt file saved with torch.save(model.state_dict())")


def load_torch_file(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], list[str]]:
    """Reads a ``.pth``/``.pt`` checkpoint into ``{name: numpy array}`` (imports torch here).

    Returns:
      (state dict, notes about what wrapper entries were skipped).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: checkpoint file not found; give the path of a .pth/.pt file")
    try:
        import torch  # noqa: PLC0415 - torch is optional and only needed here
    except ImportError as e:
        raise DataError(f"{path}: reading PyTorch files needs torch (pip install -e '.[torch]'),"
                        " or pass a dict of numpy arrays to from_torch") from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        raise DataError(f"{path}: torch.load failed ({type(e).__name__}: {e}); is it a "
                        "PyTorch checkpoint?") from e
    notes: list[str] = []
    sd = _tensor_dict(obj, path, notes)
    out = {}
    for k, v in sd.items():
        if hasattr(v, "detach") or isinstance(v, np.ndarray):
            out[k] = _to_numpy(v)
        else:
            notes.append(f"{path}: skipped non-tensor entry {k!r}")
    return out, notes


# ---------------------------------------------------------------------------------------------
# source-specific renaming onto the canonical names


def _strip(name: str, prefixes: tuple[str, ...]) -> str:
    changed = True
    while changed:
        changed = False
        for p in prefixes:
            if name.startswith(p):
                name, changed = name[len(p):], True
    return name


def _ln_alias(name: str) -> str:
    if name.endswith(".gamma"):
        return name[:-len("gamma")] + "weight"
    if name.endswith(".beta"):
        return name[:-len("beta")] + "bias"
    return name


def detect_source(names) -> str:
    """Guesses the checkpoint family from its key names."""
    names = list(names)
    if any("encoder.x_layers" in n and "global_encoder" not in n and "local_encoder" not in n
           for n in names):
        return "lxmert"
    if any("lang_encoder." in n or "global_encoder." in n or "local_encoder." in n
           for n in names):
        return "bevbert"
    if any(n.startswith(("roberta.", "lm_head.")) for n in names) or any(
            n.startswith("encoder.layer.") for n in names):
        return "xlmr"
    raise DataError("cannot tell the checkpoint's source from its keys (e.g. "
                    f"{names[:3]}); pass source='lxmert', 'bevbert' or 'xlmr'")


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
        value = _to_numpy(value)
        name = _ln_alias(_strip(key, ("module.",)))
        if source == "bevbert":
            put(_strip(name, ("vln_bert.", "bert.", "module.")), key, value)
        elif source == "lxmert":
            if name.startswith("bert.embeddings."):
                put(name[len("bert."):], key, value)
            elif name.startswith("bert.encoder.layer."):
                put("lang_encoder.layer." + name[len("bert.encoder.layer."):], key, value)
            elif name.startswith("bert.encoder.x_layers."):
                rest = name[len("bert.encoder.x_layers."):]
                put("global_encoder.encoder.x_layers." + rest, key, value)
                put("local_encoder.encoder.x_layers." + rest, key, value)
            elif name.startswith("cls.predictions."):
                put("mlm_head.predictions." + name[len("cls.predictions."):], key, value)
            else:
                unused.append(key)
        elif source == "xlmr":
            name = _strip(name, ("roberta.",))
            if name.startswith("embeddings.") and not name.endswith("position_ids"):
                put(name, key, value)
            elif name.startswith("encoder.layer."):
                put("lang_encoder.layer." + name[len("encoder.layer."):], key, value)
            elif name.startswith("lm_head.dense."):
                put("mlm_head.predictions.transform.dense." + name.split(".")[-1], key, value)
            elif name.startswith("lm_head.layer_norm."):
                put("mlm_head.predictions.transform.LayerNorm." + name.split(".")[-1], key,
                    value)
            elif name == "lm_head.bias":
                put("mlm_head.predictions.bias", key, value)
            elif name == "lm_head.decoder.weight":
                put(mapping.TIED_DECODER, key, value)
            elif name == "lm_head.decoder.bias":
                notes.append(f"{key}: the same tensor as lm_head.bias in HF models; not loaded "
                             "separately")
            else:
                unused.append(key)
        else:
            raise ValueError(f"unknown source {source!r}; use one of {SOURCES}")
    return canon, origin, unused


# ---------------------------------------------------------------------------------------------
# conversion


def _param_shapes(config, tasks):
    from bevbert_jax.models import bevbert  # noqa: PLC0415 - keep convert import light

    model = bevbert.from_config(config, tasks=tasks)
    return model, bevbert.param_shapes(model, config)


def from_torch(state_dict: Mapping[str, Any], config, source: str = "auto",
               init_params=None, tasks=None, strict: bool = True):
    """Maps a PyTorch state dict onto our parameters.

    Args:
      state_dict: ``{name: numpy array or torch tensor}`` (e.g. from :func:`load_torch_file`).
      config: the experiment config the params are for (layer counts, heads, sizes).
      source: ``lxmert``, ``bevbert``, ``xlmr`` or ``auto`` (guessed from the key names).
      init_params: params to take every parameter the checkpoint lacks from (e.g. a fresh
        init); without them a missing parameter is an error.
      tasks: override ``config.tasks.names`` (decides which heads exist).
      strict: raise DataError on shape mismatches and (without init_params) missing params.

    Returns:
      (params: nested dict of float32 numpy arrays, report: ConversionReport).
    """
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; use one of {SOURCES}")
    if source == "auto":
        source = detect_source(state_dict.keys())
    report = ConversionReport(source=source)
    canon, origin, unused = canonicalise(state_dict, source, report.notes)
    model, shapes = _param_shapes(config, tasks)
    flat_shapes = traverse_util.flatten_dict(shapes)
    flat_init = traverse_util.flatten_dict(init_params) if init_params is not None else None
    used: set[str] = set()
    out: dict[tuple, np.ndarray] = {}
    if source == "xlmr":
        _xlmr_fixups(canon, config, report)
    for e in mapping.entries(flat_shapes):
        ours = tuple(flat_shapes[e.path].shape)
        pname = "/".join(e.path)
        hidden = ours[-1]
        if e.torch_name not in canon:
            report.missing.append(f"{pname} (PyTorch name {e.torch_name})")
            if flat_init is not None:
                out[e.path] = np.asarray(flat_init[e.path], np.float32)
            continue
        theirs = canon[e.torch_name]
        want = mapping.torch_shape(e, ours, hidden)
        if tuple(theirs.shape) != want:
            report.mismatched.append(f"{origin[e.torch_name]}: checkpoint {tuple(theirs.shape)}"
                                     f" vs expected {want} for {pname}")
            if flat_init is not None:
                out[e.path] = np.asarray(flat_init[e.path], np.float32)
            used.add(e.torch_name)
            continue
        out[e.path] = np.ascontiguousarray(mapping.to_ours(e, theirs, hidden), np.float32)
        used.add(e.torch_name)
        report.loaded.append(pname)
    _check_tied(canon, out, used, report)
    _msi_rows(out, report, to_ours=True)
    copies: dict[str, int] = {}
    for name in canon:
        copies[origin[name]] = copies.get(origin[name], 0) + 1
    for name in sorted(set(canon) - used):  # a key copied to several places names its copy
        report.unused.append(origin[name] if copies[origin[name]] == 1
                             else f"{origin[name]} (as {name})")
    report.unused = sorted(set(report.unused) | set(unused))
    _position_note(source, config, report)
    if strict and (report.mismatched or (report.missing and flat_init is None)):
        raise DataError(f"cannot load the {source} checkpoint into this config (pass "
                        "init_params to keep missing params at init, or fix the config):\n"
                        + str(report))
    if not report.ok:
        log.warning("%s", report)
    if len(out) != len(flat_shapes):
        missing = [p for p in flat_shapes if p not in out]
        raise DataError(f"parameters left unfilled: {['/'.join(p) for p in missing][:10]}; "
                        "pass init_params")
    return traverse_util.unflatten_dict(out), report


MSI_OUT = (("msi_head", "out", "kernel"), ("msi_head", "out", "bias"))


def _msi_rows(flat, report, to_ours: bool) -> None:
    """Permutes the MSI head's output rows between the authors' label order and ours (in place).

    Theirs: row ``j`` = mpcat40 class ``j`` for ``j`` >= 1 and misc (40) for ``j = 0``. Ours:
    row ``l`` = class ``l + 1``. So ours[l] = theirs[(l + 1) % C] and back.
    """
    for path in MSI_OUT:
        if path not in flat:
            continue
        c = flat[path].shape[-1]
        shift = 1 if to_ours else -1
        flat[path] = np.ascontiguousarray(flat[path][..., (np.arange(c) + shift) % c])
    if report is not None and MSI_OUT[1] in flat and "msi_head/out/bias" in report.loaded:
        report.notes.append("local_sem_head: output rows permuted from the authors' label order "
                            "(mpcat40 % 40, misc first) to ours (mpcat40 - 1, misc last)")


def _xlmr_fixups(canon, config, report):
    name = "embeddings.token_type_embeddings.weight"
    want = int(config.model.type_vocab_size)
    if name in canon and canon[name].shape[0] == 1 and want > 1:
        canon[name] = np.repeat(canon[name], want, axis=0)
        report.notes.append(f"{name}: XLM-R has 1 token type; tiled to {want} rows (text uses "
                            "row 0, panorama tokens row 1)")


def _check_tied(canon, out, used, report):
    if mapping.TIED_DECODER not in canon:
        return
    word = out.get(("text", "embeddings", "word_embeddings", "embedding"))
    if ("mlm_head", "bias") not in out:  # no MLM head here: the decoder is simply unused
        return
    dec = canon[mapping.TIED_DECODER]
    if word is not None and dec.shape == word.shape and np.array_equal(dec, word):
        used.add(mapping.TIED_DECODER)
        report.notes.append(f"{mapping.TIED_DECODER}: tied to the word embeddings (equal)")
    elif word is not None:
        report.notes.append(f"{mapping.TIED_DECODER}: differs from the word embeddings; our "
                            "decoder is tied, so it is not used")


def _position_note(source, config, report):
    off = int(config.model.text_position_offset)
    if source == "xlmr" and off != 2:
        report.notes.append(f"model.text_position_offset={off}: XLM-R/RoBERTa were trained "
                            "with positions starting at padding_idx + 1 = 2; set "
                            "--config.model.text_position_offset=2 unless reproducing the "
                            "authors (who used 0)")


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
    _msi_rows(flat, None, to_ours=False)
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
        canon[mapping.TIED_DECODER] = flat[("text", "embeddings", "word_embeddings",
                                            "embedding")]
    if layout == "canonical":
        return canon
    if layout == "finetune":
        return {f"vln_bert.{k}": v for k, v in canon.items()}
    return {(k if k.startswith(mapping.HEAD_PREFIXES) else f"bert.{k}"): v
            for k, v in canon.items()}


__all__ = ["ConversionReport", "detect_source", "from_torch", "load_torch_file", "to_torch"]
