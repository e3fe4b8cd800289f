"""A PyTorch state dict -> our Flax params, with a report of every key (:func:`from_torch`).

The checkpoint is renamed onto canonical names (:mod:`~bevbert_jax.convert.sources`), each of
our parameter leaves is looked up through the name table (:mod:`~bevbert_jax.convert.mapping`)
and reshaped, and what is left over on either side is reported. The official BEVBert weights
are refused unless the config fuses HSAP scores the way they were trained
(:data:`CHECKPOINT_FUSION_RULE`).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from flax import traverse_util

from bevbert_jax.config.names import FUSION_RULES
from bevbert_jax.convert import mapping
from bevbert_jax.convert.sources import SOURCES, canonicalise, detect_source
from bevbert_jax.errors import DataError
from bevbert_jax.models import bevbert

log = logging.getLogger(__name__)

# The HSAP fusion rule each source's released weights were trained with: the authors' code adds
# the gated local scores onto gated global ones, with back-off logits for non-local nodes
# (``reference``), not paper Eq. 4 (``paper``). Sources without HSAP heads are absent.
CHECKPOINT_FUSION_RULE = {"bevbert": "reference"}
HSAP_HEADS = ("global_sap", "local_sap", "sap_fuse")  # our param roots of the HSAP scorers/gate


@dataclasses.dataclass
class ConversionReport:
    """What a conversion did, key by key."""

    source: str
    loaded: list[str] = dataclasses.field(default_factory=list)  # our param paths filled
    missing: list[str] = dataclasses.field(default_factory=list)  # ours not in the checkpoint
    unused: list[str] = dataclasses.field(default_factory=list)  # checkpoint keys not used
    mismatched: list[str] = dataclasses.field(default_factory=list)  # 'name: theirs vs ours'
    # (checkpoint shape, expected shape) of each mismatch, for the size hint
    mismatch_shapes: list[tuple[tuple, tuple]] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No mismatch and nothing missing or unused."""
        return not (self.missing or self.unused or self.mismatched)

    def __str__(self) -> str:
        lines = [
            f"conversion from {self.source}: {len(self.loaded)} params loaded, "
            f"{len(self.missing)} missing, {len(self.unused)} unused checkpoint keys, "
            f"{len(self.mismatched)} shape mismatches"
        ]
        for title, items in (
            ("shape mismatch", self.mismatched),
            ("missing (kept at init)", self.missing),
            ("unused", self.unused),
            ("note", self.notes),
        ):
            lines.extend(f"  {title}: {x}" for x in items)
        return "\n".join(lines)


def _param_shapes(config, tasks):
    model = bevbert.from_config(config, tasks=tasks)
    return model, bevbert.param_shapes(model, config)


def from_torch(
    state_dict: Mapping[str, Any],
    config,
    source: str = "auto",
    init_params=None,
    tasks=None,
    strict: bool = True,
    checkpoint_fusion_rule: str | None = None,
    what: str = "the checkpoint",
):
    """Maps a PyTorch state dict onto our parameters.

    Args:
      state_dict: ``{name: numpy array or torch tensor}`` (e.g. from :func:`load_torch_file`).
      config: the experiment config the params are for (layer counts, heads, sizes).
      source: ``lxmert``, ``bevbert``, ``xlmr`` or ``auto`` (guessed from the key names).
      init_params: params to take every parameter the checkpoint lacks from (e.g. a fresh
        init); without them a missing parameter is an error.
      tasks: override ``config.tasks.names`` (decides which heads exist).
      strict: raise DataError on shape mismatches and (without init_params) missing params.
      checkpoint_fusion_rule: the HSAP fusion rule (``paper`` | ``reference``) the checkpoint's
        HSAP heads were trained with; default: the source's (``bevbert``: ``reference``, the
        authors' code). When the checkpoint fills our HSAP heads and
        ``config.model.hsap_fusion_rule`` differs, a DataError names the switch to set (the
        fused logits would not be the ones the weights were trained for). Pass ``paper`` for
        weights trained here with the paper rule and exported with :func:`to_torch`.
      what: the checkpoint as the messages name it (e.g. its file).

    Returns:
      (params: nested dict of float32 numpy arrays, report: ConversionReport).

    Raises:
      DataError: shape mismatches or missing params (see ``strict``), or an HSAP fusion rule
        in the config other than the checkpoint's.
    """
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; use one of {SOURCES}")
    if checkpoint_fusion_rule not in (None,) + FUSION_RULES:
        raise ValueError(
            f"unknown checkpoint_fusion_rule {checkpoint_fusion_rule!r}; use one "
            f"of {FUSION_RULES} or None"
        )
    if source == "auto":
        source = detect_source(state_dict.keys())
    report = ConversionReport(source=source)
    canon, origin, unused = canonicalise(state_dict, source, report.notes)
    model, shapes = _param_shapes(config, tasks)
    flat_shapes = traverse_util.flatten_dict(shapes)
    flat_init = traverse_util.flatten_dict(init_params) if init_params is not None else None
    if source == "xlmr":
        _xlmr_fixups(canon, config, report)
    out, used = _fill(canon, origin, flat_shapes, flat_init, report)
    _check_tied(canon, out, used, report)
    _permute_msi(out, report)
    _report_unused(canon, origin, used, unused, report)
    _position_note(source, config, report)
    _check_fusion_rule(source, config, report, checkpoint_fusion_rule)
    if strict and report.missing and flat_init is None:
        raise DataError(
            f"cannot load {what} ({source}) into this config (pass init_params to keep "
            "missing params at init, or fix the config):\n" + str(report)
        )
    if report.mismatched and (strict or flat_init is None):  # nothing to fill them from
        raise DataError(_mismatch_message(what, source, report, config))
    if not report.ok:
        log.warning("%s", report)
    if len(out) != len(flat_shapes):
        missing = [p for p in flat_shapes if p not in out]
        raise DataError(
            f"parameters left unfilled: {['/'.join(p) for p in missing][:10]}; pass init_params"
        )
    return traverse_util.unflatten_dict(out), report


# the config sizes a mismatched dimension is most often one of, named in the hint
_SIZE_KEYS = ("hidden_size", "intermediate_size", "vocab_size", "view_feat_dim", "grid_feat_dim")


def _mismatch_message(what: str, source: str, report: ConversionReport, config) -> str:
    """One line: which file, how many tensors, the size the checkpoint has where the config
    has another (the most common differing dimension, and the config key it is), examples."""
    pairs = collections.Counter(
        (a, b)
        for theirs, want in report.mismatch_shapes
        if len(theirs) == len(want)
        for a, b in zip(theirs, want)
        if a != b
    )
    hint = ""
    if pairs:
        (a, b), _ = pairs.most_common(1)[0]
        keys = [f"model.{k}" for k in _SIZE_KEYS if config.model.get(k) == b]
        hint = (
            f"; the checkpoint has size {a} where this config has {b}"
            f"{' (' + ' / '.join(keys) + ')' if keys else ''}"
        )
    n = len(report.mismatched)
    total = n + len(report.loaded) + len(report.missing)
    shown = "; ".join(report.mismatched[:3]) + (f" (+{n - 3} more)" if n > 3 else "")
    unused = (
        f"; unused checkpoint keys: {', '.join(report.unused[:3])}"
        f"{f' (+{len(report.unused) - 3} more)' if len(report.unused) > 3 else ''}"
        if report.unused
        else ""
    )
    return (
        f"cannot load {what} ({source}) into this config: {n} of {total} tensors have "
        f"other shapes{hint}; give the config the checkpoint's sizes (or the checkpoint "
        f"of this config's model). {shown}{unused}"
    )


def _fill(canon, origin, flat_shapes, flat_init, report: ConversionReport):
    """Each of our leaves from its checkpoint tensor (else from ``flat_init``, if given);
    returns (flat params, the checkpoint names used) and reports loaded / missing / mismatched."""
    used: set[str] = set()
    out: dict[tuple, np.ndarray] = {}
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
            report.mismatched.append(
                f"{origin[e.torch_name]}: checkpoint {tuple(theirs.shape)}"
                f" vs expected {want} for {pname}"
            )
            report.mismatch_shapes.append((tuple(theirs.shape), tuple(want)))
            if flat_init is not None:
                out[e.path] = np.asarray(flat_init[e.path], np.float32)
            used.add(e.torch_name)
            continue
        out[e.path] = np.ascontiguousarray(mapping.to_ours(e, theirs, hidden), np.float32)
        used.add(e.torch_name)
        report.loaded.append(pname)
    return out, used


def _permute_msi(out, report: ConversionReport) -> None:
    """MSI output rows from the authors' label order to ours (only rows the checkpoint gave)."""
    loaded = set(report.loaded)  # only rows that came from the checkpoint are in its order
    for path in mapping.MSI_OUT:
        if path in out and "/".join(path) in loaded:
            one = {path: out[path]}
            mapping.permute_msi_rows(one, to_ours=True)
            out[path] = one[path]
    if mapping.MSI_OUT[1] in out and "msi_head/out/bias" in report.loaded:
        report.notes.append(
            "local_sem_head: output rows permuted from the authors' label order "
            "(mpcat40 % 40, misc first) to ours (mpcat40 - 1, misc last)"
        )


def _report_unused(canon, origin, used, unused, report: ConversionReport) -> None:
    copies: dict[str, int] = {}
    for name in canon:
        copies[origin[name]] = copies.get(origin[name], 0) + 1
    for name in sorted(set(canon) - used):  # a key copied to several places names its copy
        report.unused.append(
            origin[name] if copies[origin[name]] == 1 else f"{origin[name]} (as {name})"
        )
    report.unused = sorted(set(report.unused) | set(unused))


def _xlmr_fixups(canon, config, report):
    name = "embeddings.token_type_embeddings.weight"
    want = int(config.model.type_vocab_size)
    if name in canon and canon[name].shape[0] == 1 and want > 1:
        canon[name] = np.repeat(canon[name], want, axis=0)
        report.notes.append(
            f"{name}: XLM-R has 1 token type; tiled to {want} rows (text uses "
            "row 0, panorama tokens row 1)"
        )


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
        report.notes.append(
            f"{mapping.TIED_DECODER}: differs from the word embeddings; our "
            "decoder is tied, so it is not used"
        )


def _position_note(source, config, report):
    off = int(config.model.text_position_offset)
    if source == "xlmr" and off != 2:
        report.notes.append(
            f"model.text_position_offset={off}: XLM-R/RoBERTa were trained "
            "with positions starting at padding_idx + 1 = 2; set "
            "--config.model.text_position_offset=2 unless reproducing the "
            "authors (who used 0)"
        )


def _check_fusion_rule(source, config, report, checkpoint_rule):
    """Refuses HSAP heads trained under one fusion rule for a config that fuses by the other."""
    trained = checkpoint_rule or CHECKPOINT_FUSION_RULE.get(source)
    if trained is None or not any(p.split("/")[0] in HSAP_HEADS for p in report.loaded):
        return
    ours = str(config.model.hsap_fusion_rule)
    if ours != trained:
        default = checkpoint_rule is None
        raise DataError(
            f"the {source} checkpoint's HSAP heads were trained with the '{trained}' fusion "
            + (
                "rule (the authors' code: gated global plus gated local scores, back-off logits "
                "for nodes outside the local action space)"
                if trained == "reference"
                else "rule"
            )
            + f", but the config has model.hsap_fusion_rule='{ours}', so the fused logits "
            f"would not be the ones these weights were trained for. Set "
            f"--config.model.hsap_fusion_rule={trained}"
            + (
                " (or pass checkpoint_fusion_rule='paper' for weights trained here with the "
                "paper rule)"
                if default and trained == "reference"
                else ""
            )
        )
    report.notes.append(f"HSAP heads: trained with fusion rule '{trained}', the config's")
