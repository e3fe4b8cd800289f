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

The official BEVBert weights were trained with the authors' HSAP fusion (``reference``), not
paper Eq. 4: ``from_torch(source='bevbert')`` refuses a config whose
``model.hsap_fusion_rule`` is not ``reference`` (the error names the switch), unless
``checkpoint_fusion_rule='paper'`` says the weights were trained here with the paper rule.

``to_torch(params, layout=...)`` writes the reference's names back (``pretrain``: ``bert.*`` +
heads, ``finetune``: ``vln_bert.*``, ``canonical``: no prefix). ``load_torch_file(path)`` is the
only place torch is imported (lazily).

Modules: ``torch_io`` (reading files), ``sources`` (per-source renaming, detection),
``mapping`` (the name table), ``importer`` (:func:`from_torch`), ``exporter`` (:func:`to_torch`).
"""

from bevbert_jax.convert.exporter import to_torch
from bevbert_jax.convert.importer import CHECKPOINT_FUSION_RULE, ConversionReport, from_torch
from bevbert_jax.convert.sources import SOURCES, canonicalise, detect_source
from bevbert_jax.convert.torch_io import load_torch_file

__all__ = [
    "CHECKPOINT_FUSION_RULE",
    "SOURCES",
    "ConversionReport",
    "canonicalise",
    "detect_source",
    "from_torch",
    "load_torch_file",
    "to_torch",
]
