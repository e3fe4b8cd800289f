"""Pre-training example builders: one finished map sample -> one task's fixed-shape example.

Pure numpy (no jax), so grain workers run them. A *sample* is ``MapsDataset[i]`` (or any dict in
that layout): every model input of :mod:`bevbert_jax.batch` plus the stored targets
(``msi_labels``, ``hsap_target``, ``hsap_local_target``; for REVERIE ``mrc_probs`` and
``og_target``), without the random masks. A builder ``(sample, rng) -> example`` adds a task's
random masks and returns exactly the fields ``batch.field_names(config, tasks=(task,))``, with
the layout's shapes and dtypes; the example of a step's batch is :func:`collate` of such dicts.

Per task (paper Sec. 3.3 and its appendix; the reference's ``pretrain_src`` datasets):

- ``mlm``: every word token (real, not ``[CLS]``/``[SEP]``/padding) is chosen with
  probability ``tasks.mlm_mask_prob``; a chosen token becomes ``[MASK]`` (80%), a random word
  (10%, uniform over :func:`word_id_range` of the tokenizer) or stays (10%). At least one token
  is chosen when the instruction has a word (the reference forces its first word; here a uniform
  random word, and it takes the same 80/10/10 draw). At most ``model.max_mlm_predictions``
  are kept (a uniform random subset; the rest stay unchanged). Targets ``mlm_positions`` (in
  ascending order), ``mlm_labels``, ``mlm_weights``. MLM reads the full path sample
  (``t == L - 1``; :func:`eligible_indices`).
- ``msi``: each observed cell (``map_mask``) is chosen with probability ``tasks.msi_mask_prob``
  (at least one when the map saw anything, at most ``Q`` of :func:`bevbert_jax.batch.msi_slots`,
  a bound met about once in 10^9 maps) -> ``msi_cells``; their ``map_feats`` are zeroed
  (the model zeroes them too, from ``msi_cells``); the targets are the stored multi-hot
  ``msi_labels``. A dataset whose observation store has no ``semantics`` is a
  :class:`~bevbert_jax.errors.DataError` (``eligible_indices(ds, "msi")``), as is a sample
  without ``msi_labels``.
- ``hsap``: the record's global and local teacher actions, already in the sample; checked to be
  choosable (a real, unvisited node; the local one also in the local action space), since a
  target on a masked logit would cost ~1e9 (see :mod:`bevbert_jax.pretrain.losses`).
- ``mrc`` (REVERIE): each of the current step's objects is masked with probability
  ``tasks.mrc_mask_prob`` (0.15 when the config has no such key; at least one when the step has
  objects) -> ``mrc_mask``; their ``obj_feats`` at the current step are zeroed (as the model
  does); the target is the stored ``mrc_probs``.
- ``og`` (REVERIE): the stored ``og_target``, checked to be one of the current step's objects.

The current step is the one of the current node: ``max(node_step_ids) - 1``, as the model reads
it. The map builder does not write the object fields yet; the object builders only consume them.

Determinism: :func:`example_rng` seeds a numpy Generator from (seed, epoch, index, task), so
any host rebuilds any example; :func:`task_for_step` draws the task of a step from (seed,
step) with the configured ratios, so every host agrees without talking.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from bevbert_jax import batch as batch_lib
from bevbert_jax.config import names as registry
from bevbert_jax.errors import DataError
from bevbert_jax.world.tokenizers import tokenizer_from_config

Sample = dict[str, np.ndarray]
Builder = Callable[[Sample, np.random.Generator], Sample]

MRC_MASK_PROB = 0.15  # paper appendix; used when the config has no tasks.mrc_mask_prob
MASK_SHARE, RANDOM_SHARE = 0.8, 0.1  # BERT: of the chosen tokens, 80% [MASK], 10% random

# Domain separators of the seed sequences, so that the task stream and the example streams
# never coincide ("EXMP", "TASK").
_EXAMPLE_SALT = 0x45584D50
_TASK_SALT = 0x5441534B

# Which dataset samples a task reads: the full path only, or every prefix.
FULL_PATH_TASKS = frozenset({"mlm", "mrc", "og"})


# ---- determinism ------------------------------------------------------------------------------


def _task_code(task: str) -> int:
    name = registry.canonical_task(task)
    if name not in registry.TASKS:
        raise ValueError(f"unknown task {task!r}; use one of {registry.TASKS}")
    return registry.TASKS.index(name)


def _nonneg(**kw: Any) -> list[int]:
    out = []
    for k, v in kw.items():
        if int(v) != v or int(v) < 0:
            raise ValueError(f"{k} must be a non-negative integer, got {v!r}")
        out.append(int(v))
    return out


def example_rng(seed: int, epoch: int, index: int, task: str) -> np.random.Generator:
    """The Generator of one example: a function of (seed, epoch, dataset index, task) only.

    Args:
      seed: the run's seed (``config.seed``), >= 0.
      epoch: the pass over the data, >= 0.
      index: the sample's index in its dataset, >= 0.
      task: a task name or alias (aliases give the canonical task's stream).
    """
    key = _nonneg(seed=seed, epoch=epoch, index=index) + [_task_code(task), _EXAMPLE_SALT]
    return np.random.default_rng(np.random.SeedSequence(key))


def _probs(names: Sequence[str], ratios: Sequence[float]) -> np.ndarray:
    r = np.asarray(ratios, np.float64)
    if len(names) == 0 or r.shape != (len(names),):
        raise ValueError(f"need one ratio per task: names {tuple(names)}, ratios {tuple(ratios)}")
    if np.any(r < 0) or not np.all(np.isfinite(r)) or r.sum() <= 0:
        raise ValueError(f"ratios {tuple(ratios)} must be >= 0 with a positive sum")
    return r / r.sum()


def task_for_step(seed: int, step: int, names: Sequence[str], ratios: Sequence[float]) -> str:
    """The task of training step ``step``: drawn from (seed, step) with ``ratios``.

    Args:
      seed: the run's seed, >= 0.
      step: the global step, >= 0.
      names: task names (``config.tasks.names``).
      ratios: one weight per name (``config.tasks.ratios``, e.g. 5:5:1); a 0 is never drawn.

    Returns:
      One of ``names``, as spelled there.
    """
    p = _probs(names, ratios)
    u = np.random.default_rng(
        np.random.SeedSequence(_nonneg(seed=seed, step=step) + [_TASK_SALT])
    ).random()
    k = int(np.searchsorted(np.cumsum(p), u, side="right"))
    k = min(k, len(names) - 1)  # u < 1 but the cumulative sum may round below 1
    while p[k] == 0:  # rounding at the top edge must not pick a zero-ratio task
        k -= 1
    return names[k]


# ---- which samples a task reads ---------------------------------------------------------------


def eligible_indices(ds, task: str) -> np.ndarray:
    """Indices of the dataset samples a task trains on (int64, ascending).

    ``mlm``, ``mrc`` and ``og`` read the full path (``t == L - 1``: the reference's 'pos'
    end viewpoint; OG's target is seen at the endpoint), ``hsap`` and ``msi`` every prefix.

    Args:
      ds: a :class:`~bevbert_jax.maps.dataset.MapsDataset` (or anything with its ``samples``
        table: int ``[M, 4]`` rows (instruction, record, t, L)).
      task: a task name or alias.

    Raises:
      DataError: ``msi`` on a dataset whose observation store has no ``semantics``.
    """
    name = registry.canonical_task(task)
    _task_code(name)
    table = np.asarray(ds.samples)
    if table.ndim != 2 or table.shape[1] != 4:
        raise DataError(
            f"samples table of shape {table.shape}; expected [M, 4] rows "
            "(instruction, record, t, L)"
        )
    if name == "msi":
        require_semantics(ds)
    if name in FULL_PATH_TASKS:
        return np.flatnonzero(table[:, 2] == table[:, 3] - 1).astype(np.int64)
    return np.arange(len(table), dtype=np.int64)


def require_semantics(ds) -> None:
    """Raises DataError unless the dataset's observation store holds ``semantics`` (MSI)."""
    fields = getattr(getattr(ds, "store", None), "fields", None)
    if fields is None or "semantics" not in fields:
        where = getattr(ds, "directory", ds)
        raise DataError(
            f"{where}: MSI is a task but the observation store has no 'semantics' "
            "field (the MSI targets); add semantics to the store or drop 'msi' from "
            "tasks.names"
        )


# ---- the tokenizer's real words ---------------------------------------------------------------


def word_id_range(tokenizer) -> tuple[int, int]:
    """``[lo, hi)``: the ids MLM may draw as random replacements (real words of the vocab).

    WordPiece (a tokenizer with ``id_to_token``): the vocabulary minus its leading block of
    special, ``[unused*]`` and single-character rows and its trailing block of ``##`` + one
    character rows; BERT-uncased gives ``[1996, 29612)`` ('the' .. 'necessitated'), the range the
    reference hard-codes. Sentencepiece (no ``id_to_token``): the ids after the start, end,
    padding and unknown ids and before the mask id (XLM-R: ``[4, 250001)``).

    Raises:
      DataError: the range is empty or holds a special id.
    """
    special = {
        int(tokenizer.cls_id),
        int(tokenizer.sep_id),
        int(tokenizer.pad_id),
        int(tokenizer.unk_id),
        int(tokenizer.mask_id),
    }
    n = int(tokenizer.vocab_size)
    if hasattr(tokenizer, "id_to_token"):
        toks = [tokenizer.id_to_token(i) or "" for i in range(n)]
        lo = 0
        while lo < n and (
            len(toks[lo]) <= 1 or (toks[lo].startswith("[") and toks[lo].endswith("]"))
        ):
            lo += 1
        hi = n
        while hi > lo and toks[hi - 1].startswith("##") and len(toks[hi - 1]) == 3:
            hi -= 1
    else:
        lo = max(special - {int(tokenizer.mask_id)}) + 1
        hi = int(tokenizer.mask_id) if int(tokenizer.mask_id) >= lo else n
        hi = min(hi, n)
    bad = sorted(i for i in special if lo <= i < hi)
    if hi <= lo or bad:
        raise DataError(
            f"{tokenizer!r}: no clean range of word ids for MLM's random "
            f"replacements (found [{lo}, {hi}) with special ids {bad}); use a BERT "
            "vocab.txt or a sentencepiece model"
        )
    return lo, hi


# ---- the masking, on plain arrays -------------------------------------------------------------


def mask_tokens(
    ids: np.ndarray,
    txt_mask: np.ndarray,
    rng: np.random.Generator,
    *,
    prob: float,
    mask_id: int,
    word_range: tuple[int, int],
    special_ids: Sequence[int],
    max_predictions: int,
):
    """BERT masking of one instruction (module doc, ``mlm``).

    Args:
      ids: int ``[L]`` token ids; txt_mask: bool ``[L]`` real tokens.
      rng: the example's Generator.
      prob: the probability that a word token is chosen.
      mask_id: the ``[MASK]`` id; word_range: ``[lo, hi)`` of random replacements.
      special_ids: ids never chosen (``[CLS]``, ``[SEP]``, padding).
      max_predictions: ``P``, the most tokens chosen.

    Returns:
      ``(new_ids [L] int32, positions [P] int32, labels [P] int32, weights [P] float32)``;
      unused prediction slots have position 0, label 0, weight 0.
    """
    ids = np.asarray(ids, np.int32)
    L = ids.shape[0]  # the layout's axis letter
    cand = np.asarray(txt_mask, bool) & ~np.isin(ids, np.asarray(list(special_ids), np.int32))
    chosen = cand & (rng.random(L) < prob)
    where = np.flatnonzero(cand)
    if where.size and not chosen.any():
        chosen[rng.choice(where)] = True
    pos = np.flatnonzero(chosen)
    if pos.size > max_predictions:
        pos = np.sort(rng.choice(pos, max_predictions, replace=False))
    k = pos.size
    r = rng.random(k)
    random_words = rng.integers(word_range[0], word_range[1], k)
    new = ids.copy()
    new[pos] = np.where(
        r < MASK_SHARE, mask_id, np.where(r < MASK_SHARE + RANDOM_SHARE, random_words, ids[pos])
    )
    positions = np.zeros(max_predictions, np.int32)
    labels = np.zeros(max_predictions, np.int32)
    weights = np.zeros(max_predictions, np.float32)
    positions[:k], labels[:k], weights[:k] = pos, ids[pos], 1.0
    return new, positions, labels, weights


def choose_masked(
    valid: np.ndarray, rng: np.random.Generator, prob: float, most: int | None = None
) -> np.ndarray:
    """Each ``valid`` element chosen with probability ``prob``; at least one if any is valid;
    at most ``most`` (a uniform random subset of the chosen is kept)."""
    valid = np.asarray(valid, bool)
    chosen = valid & (rng.random(valid.shape) < prob)
    if valid.any() and not chosen.any():
        flat = np.flatnonzero(valid)
        chosen.flat[rng.choice(flat)] = True
    if most is not None and chosen.sum() > most:
        keep = rng.choice(np.flatnonzero(chosen), most, replace=False)
        chosen = np.zeros_like(chosen)
        chosen.flat[keep] = True
    return chosen


# ---- builders ---------------------------------------------------------------------------------


class ExampleBuilder:
    """The example builders of a config (module doc).

    Args:
      config: the experiment config (``model``, ``maps``, ``tasks``).
      tokenizer: the instruction tokenizer (MLM only; default
        :func:`~bevbert_jax.world.tokenizers.tokenizer_from_config`, loaded on first use).

    ``builder(task, sample, rng)`` or ``builder.for_task(task)(sample, rng)`` gives one example;
    :meth:`example` builds dataset sample ``index`` with its :func:`example_rng`.
    """

    def __init__(self, config, tokenizer=None):
        self.config = config
        self.sizes = batch_lib.sizes(config)
        self.has_objects = int(config.model.obj_feat_dim) > 0
        self._tokenizer = tokenizer
        t = config.tasks
        self.mlm_prob = float(t.mlm_mask_prob)
        self.msi_prob = float(t.msi_mask_prob)
        self.mrc_prob = float(t.get("mrc_mask_prob", MRC_MASK_PROB))

    @property
    def tokenizer(self):
        if self._tokenizer is None:
            self._tokenizer = tokenizer_from_config(self.config)
        return self._tokenizer

    @functools.cached_property
    def word_range(self) -> tuple[int, int]:
        return word_id_range(self.tokenizer)

    def for_task(self, task: str) -> Builder:
        """The ``(sample, rng) -> example`` function of one task."""
        return functools.partial(self.__call__, task)

    def __call__(self, task: str, sample: Sample, rng: np.random.Generator) -> Sample:
        name = registry.canonical_task(task)
        fn = {
            "mlm": self._mlm,
            "msi": self._msi,
            "hsap": self._hsap,
            "mrc": self._mrc,
            "og": self._og,
        }.get(name)
        if fn is None:
            raise ValueError(f"unknown task {task!r}; use one of {registry.TASKS}")
        if name in ("mrc", "og") and not self.has_objects:
            raise DataError(f"{name} needs object tokens: set model.obj_feat_dim > 0 (REVERIE)")
        return self._conform(name, fn(self._conform(name, sample, partial=True), rng))

    def example(self, ds, index: int, task: str, seed: int, epoch: int = 0) -> Sample:
        """Dataset sample ``index`` as a ``task`` example, with :func:`example_rng`."""
        return self(task, ds[int(index)], example_rng(seed, epoch, int(index), task))

    # ---- per task ---------------------------------------------------------------------------
    def _mlm(self, x: Sample, rng) -> Sample:
        tok = self.tokenizer
        ids, pos, labels, weights = mask_tokens(
            _need(x, "txt_ids", "mlm"),
            _need(x, "txt_mask", "mlm"),
            rng,
            prob=self.mlm_prob,
            mask_id=int(tok.mask_id),
            word_range=self.word_range,
            special_ids=(int(tok.cls_id), int(tok.sep_id), int(tok.pad_id)),
            max_predictions=self.sizes["P"],
        )
        x.update(txt_ids=ids, mlm_positions=pos, mlm_labels=labels, mlm_weights=weights)
        return x

    def _msi(self, x: Sample, rng) -> Sample:
        _need(x, "msi_labels", "msi", "the stored semantics of the observation store")
        cells = choose_masked(_need(x, "map_mask", "msi"), rng, self.msi_prob, self.sizes["Q"])
        feats = np.array(_need(x, "map_feats", "msi"), np.float32)
        feats[cells] = 0.0
        x.update(msi_cells=cells, map_feats=feats)
        return x

    def _hsap(self, x: Sample, rng) -> Sample:
        mask = np.asarray(_need(x, "node_mask", "hsap"), bool)
        free = mask & ~np.asarray(_need(x, "node_visited", "hsap"), bool)
        local = free & (np.asarray(_need(x, "node_cell", "hsap")) >= 0)
        for key, ok, what in (
            ("hsap_target", free, "a real unvisited node"),
            ("hsap_local_target", local, "a real unvisited node of the local action space"),
        ):
            t = int(_need(x, key, "hsap"))
            if t != -1 and not (0 <= t < ok.size and ok[t]):
                raise DataError(
                    f"{key}={t} is not {what}; the HSAP head could never choose it "
                    "(rebuild the maps)"
                )
        return x

    def _cur_objects(self, x: Sample, task: str) -> tuple[int, np.ndarray]:
        cur = max(int(np.max(_need(x, "node_step_ids", task))) - 1, 0)
        return cur, np.asarray(_need(x, "obj_mask", task), bool)[cur]

    def _mrc(self, x: Sample, rng) -> Sample:
        _need(x, "mrc_probs", "mrc", "the stored class distribution of each current object")
        cur, objs = self._cur_objects(x, "mrc")
        masked = choose_masked(objs, rng, self.mrc_prob)
        feats = np.array(_need(x, "obj_feats", "mrc"), np.float32)
        feats[cur, masked] = 0.0
        x.update(mrc_mask=masked, obj_feats=feats)
        return x

    def _og(self, x: Sample, rng) -> Sample:
        _, objs = self._cur_objects(x, "og")
        t = int(_need(x, "og_target", "og", "the target object's index"))
        if t != -1 and not (0 <= t < objs.size and objs[t]):
            raise DataError(
                f"og_target={t} is not one of the current step's objects "
                f"({np.flatnonzero(objs).tolist()})"
            )
        return x

    # ---- layout -----------------------------------------------------------------------------
    def _conform(self, task: str, x: Sample, partial: bool = False) -> Sample:
        """The task's fields of ``x`` in the layout's dtypes, shapes checked (DataError).

        ``partial``: the builder's input: fields it adds may be absent, others pass through.
        """
        out = dict(x) if partial else {}
        for name in batch_lib.field_names(self.config, tasks=(task,)):
            if partial and name not in x:
                continue
            f = batch_lib.FIELD_BY_NAME[name]
            a = np.asarray(_need(x, name, task)).astype(f.dtype, copy=False)
            if a.shape != f.shape(self.sizes):
                raise DataError(
                    f"{task} example: {name} has shape {a.shape}, the batch layout "
                    f"expects {f.shape(self.sizes)} (rebuild the maps with this "
                    "config)"
                )
            out[name] = a
        return out


def _need(x: Sample, key: str, task: str, what: str = "") -> np.ndarray:
    if key not in x:
        more = f" ({what})" if what else ""
        raise DataError(
            f"the {task} example needs the sample field {key!r}{more}, which this "
            "sample does not have"
        )
    return x[key]


def collate(examples: Sequence[Sample]) -> Sample:
    """Stacks examples of one task into a batch ``{name: [B, ...]}``."""
    if not examples:
        raise ValueError("collate needs at least one example")
    keys = set(examples[0])
    for e in examples[1:]:
        if set(e) != keys:
            raise ValueError(f"examples of different layouts: {sorted(keys ^ set(e))}")
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}
