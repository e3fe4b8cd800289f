"""Validation metrics of the pre-training tasks: a jitted eval step returning SUMS, a host-side
accumulator and chance levels (the best-checkpoint rule is :mod:`bevbert_jax.train.best`'s).

The eval step (:func:`make_eval_step`) runs one task's deterministic forward (no dropout) and
turns it into numerators and denominators (``<metric>/num``, ``<metric>/den``, float32
scalars) instead of means, so that batches of any size, padded ones included, add up on the
host (:class:`Accumulator`) and are divided once at the end. A batch may carry ``valid`` [B]
bool: rows with ``valid=False`` (padding of the last batch) get weight 0 everywhere. The
counting is in pure functions (:func:`count_mlm`, ..., :func:`count_task`) of the forward's
outputs and the batch, testable on hand-made logits.

Metrics per task (``eval/<split>/<task>/<metric>``; the names are
:data:`bevbert_jax.config.checks.EVAL_METRICS`):

- ``mlm``: ``acc`` = argmax of ``mlm_logits`` == ``mlm_labels`` over the masked tokens
  (``mlm_weights``, label >= 0); ``loss`` = the mean cross-entropy.
- ``hsap``: ``global_acc`` (argmax of ``global_logits`` == ``hsap_target``, over samples with a
  target; topo map only), ``local_acc`` (``local_logits`` vs ``hsap_local_target`` over samples
  with a local target; metric map only), ``fused_acc`` (``fused_logits`` vs ``hsap_target``, or
  vs ``hsap_local_target`` for the metric-only variant, as in the loss); ``loss`` = the summed
  three cross-entropies per sample.
- ``msi``: ``acc`` = ``(msi_logits > 0) == msi_labels`` per (cell, class) over the masked
  observed cells (``msi_cells & map_mask``); ``auc`` = ROC AUC over the same (cell, class)
  pairs: the step returns ``auc/scores``, ``auc/labels``, ``auc/weights`` ``[B, S, S, C]`` and
  the host computes it with :func:`roc_auc` (Mann-Whitney, ties 1/2) over all batches at once.
- ``mrc``: ``acc`` = argmax of ``mrc_logits`` == argmax of ``mrc_probs`` on the masked objects
  (``mrc_mask``); ``loss`` = the mean KL.
- ``og``: ``acc`` = argmax of ``og_logits`` == ``og_target`` over samples with a target.

The losses come from :func:`bevbert_jax.pretrain.losses.task_losses` (the training loss over
the same weights, padding excluded). A metric whose denominator is 0 (no masked token, no
positive or no negative for AUC) is NaN in :meth:`Accumulator.result`.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax import parallel
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import names as registry
from bevbert_jax.models import bevbert
from bevbert_jax.pretrain.losses import task_losses

EVAL_METRICS = config_checks.EVAL_METRICS
AUC_KEYS = ("auc/scores", "auc/labels", "auc/weights")


# ---- counting (pure, jit-able) ------------------------------------------------------------------


def _valid(batch: Mapping, b: int) -> jax.Array:
    """The batch's ``valid`` [B] rows (all True when absent)."""
    v = batch.get("valid")
    return jnp.ones((b,), bool) if v is None else jnp.asarray(v).astype(bool)


def _rows(x: jax.Array, valid: jax.Array) -> jax.Array:
    """``valid`` [B] broadcast to ``x``'s shape (leading batch axis)."""
    return jnp.broadcast_to(valid.reshape(valid.shape + (1,) * (x.ndim - 1)), x.shape)


def _ratio(name: str, hits: jax.Array, weights: jax.Array) -> dict[str, jax.Array]:
    w = jnp.asarray(weights, jnp.float32)
    num = jnp.sum(jnp.where(w != 0, jnp.asarray(hits, jnp.float32) * w, 0.0))
    return {f"{name}/num": num, f"{name}/den": jnp.sum(w)}


def _argmax_acc(name: str, logits, target, valid) -> dict[str, jax.Array]:
    """Share of rows with ``target >= 0`` (and valid) where ``argmax(logits) == target``."""
    target = jnp.asarray(target)
    pred = jnp.argmax(jnp.asarray(logits, jnp.float32), axis=-1)
    ok = (target >= 0) & _rows(target, valid)
    return _ratio(name, pred == target, ok)


def _loss(task: str, outputs: Mapping, batch: Mapping, valid) -> dict[str, jax.Array]:
    values, weights = task_losses(task, dict(outputs), dict(batch))
    return _ratio("loss", values, weights * _rows(weights, valid))


def count_mlm(outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """``acc`` and ``loss`` sums of MLM (module doc)."""
    labels = jnp.asarray(batch["mlm_labels"])
    valid = _valid(batch, labels.shape[0])
    pred = jnp.argmax(jnp.asarray(outputs["mlm_logits"], jnp.float32), axis=-1)
    w = jnp.where(
        (labels >= 0) & _rows(labels, valid), jnp.asarray(batch["mlm_weights"], jnp.float32), 0.0
    )
    return {**_ratio("acc", pred == labels, w), **_loss("mlm", outputs, batch, valid)}


def count_hsap(outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """``global_acc`` (topo map), ``local_acc`` (metric map), ``fused_acc`` and ``loss`` sums.

    Which maps the model has is read from the outputs as the loss does: ``node_embeds`` (topo),
    ``node_cell_embeds`` (metric).
    """
    g_tgt, l_tgt = jnp.asarray(batch["hsap_target"]), jnp.asarray(batch["hsap_local_target"])
    valid = _valid(batch, g_tgt.shape[0])
    has_topo, has_metric = "node_embeds" in outputs, "node_cell_embeds" in outputs
    out = {}
    if has_topo:
        out.update(_argmax_acc("global_acc", outputs["global_logits"], g_tgt, valid))
    if has_metric:
        out.update(_argmax_acc("local_acc", outputs["local_logits"], l_tgt, valid))
    out.update(
        _argmax_acc("fused_acc", outputs["fused_logits"], g_tgt if has_topo else l_tgt, valid)
    )
    return {**out, **_loss("hsap", outputs, batch, valid)}


def count_msi(outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """``acc`` and ``loss`` sums of MSI plus the AUC's inputs (:data:`AUC_KEYS`, [B, S, S, C]:
    the logits and labels with their weights, 0 outside the masked observed cells)."""
    x = jnp.asarray(outputs["msi_logits"], jnp.float32)
    z = jnp.asarray(batch["msi_labels"], jnp.float32)
    valid = _valid(batch, x.shape[0])
    cells = jnp.asarray(batch["msi_cells"], bool) & jnp.asarray(batch["map_mask"], bool)
    w = jnp.broadcast_to((cells & _rows(cells, valid))[..., None], x.shape).astype(jnp.float32)
    out = _ratio("acc", (x > 0) == (z > 0.5), w)
    out.update(
        {
            "auc/scores": jnp.where(w != 0, x, 0.0),
            "auc/labels": jnp.where(w != 0, z, 0.0),
            "auc/weights": w,
        }
    )
    return {**out, **_loss("msi", outputs, batch, valid)}


def count_mrc(outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """``acc`` (argmax vs the target distribution's argmax on masked objects) and ``loss``
    (KL) sums of MRC."""
    mask = jnp.asarray(batch["mrc_mask"], bool)
    valid = _valid(batch, mask.shape[0])
    pred = jnp.argmax(jnp.asarray(outputs["mrc_logits"], jnp.float32), axis=-1)
    tgt = jnp.argmax(jnp.asarray(batch["mrc_probs"], jnp.float32), axis=-1)
    return {
        **_ratio("acc", pred == tgt, mask & _rows(mask, valid)),
        **_loss("mrc", outputs, batch, valid),
    }


def count_og(outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """``acc`` and ``loss`` sums of OG."""
    tgt = jnp.asarray(batch["og_target"])
    valid = _valid(batch, tgt.shape[0])
    return {
        **_argmax_acc("acc", outputs["og_logits"], tgt, valid),
        **_loss("og", outputs, batch, valid),
    }


COUNTS: dict[str, Callable[[Mapping, Mapping], dict]] = {
    "mlm": count_mlm,
    "hsap": count_hsap,
    "msi": count_msi,
    "mrc": count_mrc,
    "og": count_og,
}


def count_task(task: str, outputs: Mapping, batch: Mapping) -> dict[str, jax.Array]:
    """The sums of one task (aliases accepted): ``{<metric>/num, <metric>/den, ...}``."""
    name = registry.canonical_task(task)
    if name not in COUNTS:
        raise ValueError(f"unknown task {task!r}; use one of {registry.TASKS}")
    return COUNTS[name](outputs, batch)


# ---- the jitted step ----------------------------------------------------------------------------


def make_eval_step(
    cfg, model, mesh, task: str, param_shardings=None, on_trace: Callable[[str], None] | None = None
):
    """One task's jitted eval step ``(params, batch) -> sums`` (deterministic: no dropout).

    Args:
      cfg: the experiment config (``mesh.param_rules``).
      model: ``bevbert.from_config(cfg)``.
      mesh: :func:`bevbert_jax.parallel.make_mesh`.
      task: a task of the model (aliases accepted).
      param_shardings: the parameters' shardings (``state_shardings(...).params``); derived
        from ``jax.eval_shape`` of the init and the rules when None.
      on_trace: called with the task each time the step is traced.

    Returns:
      A jitted function of ``params`` (the train state's ``params`` tree, sharded by the rules)
      and ``batch`` ``{name: [B, ...]}`` over ``data`` (optionally with ``valid`` [B]); it
      returns :func:`count_task`'s dict, replicated (the AUC arrays are gathered so that every
      host can read them), for :meth:`Accumulator.add`.
    """
    task = registry.canonical_task(task)
    if param_shardings is None:
        param_shardings = parallel.tree_shardings(
            mesh, bevbert.param_shapes(model, cfg), parallel.rules_from_config(cfg)
        )

    def step(params, batch):
        if on_trace is not None:
            on_trace(task)
        out = model.apply({"params": params}, batch, task, True)
        return count_task(task, out, batch)

    return jax.jit(
        step,
        in_shardings=(param_shardings, parallel.batch_sharding(mesh)),
        out_shardings=parallel.replicated(mesh),
    )


# ---- the host side ------------------------------------------------------------------------------


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of ``x``, tied values sharing their average rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts).astype(np.float64)
    avg = ends - (counts - 1) / 2.0  # mean of start+1 .. end
    return avg[inverse.reshape(-1)]


def roc_auc(scores, labels, weights=None) -> float:
    """ROC AUC by the Mann-Whitney rank formula: the probability that a random positive scores
    above a random negative, ties counting 1/2.

    Args:
      scores: any shape; labels: same shape, positive where > 0.5; weights: same shape, an
        element counts where its weight is non-zero (a mask, not a multiplicity).

    Returns:
      The AUC in [0, 1], NaN without both a positive and a negative.
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1) > 0.5
    if weights is not None:
        keep = np.asarray(weights).reshape(-1) != 0
        s, y = s[keep], y[keep]
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = _average_ranks(s)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


class Accumulator:
    """Sums of eval steps over the batches of one split; :meth:`result` divides once.

    ``acc = Accumulator("val_unseen"); acc.add("hsap", step(params, batch)) ...;
    acc.result()`` -> ``{"eval/val_unseen/hsap/fused_acc": 0.41, ...}``. Several tasks may
    share one accumulator. Sums are added in float64 on the host; the AUC's scores and labels
    are kept (only their weighted elements) and ranked once at the end.
    """

    def __init__(self, split: str):
        self.split = str(split)
        self._num: dict[tuple[str, str], float] = collections.defaultdict(float)
        self._den: dict[tuple[str, str], float] = collections.defaultdict(float)
        self._auc: dict[str, list[tuple[np.ndarray, np.ndarray]]] = collections.defaultdict(list)
        self.batches: collections.Counter[str] = collections.Counter()

    def add(self, task: str, sums: Mapping) -> None:
        """Adds one batch's :func:`count_task` sums (device or numpy arrays) of ``task``."""
        task = registry.canonical_task(task)
        host = jax.device_get(dict(sums))
        for key, value in host.items():
            if key in AUC_KEYS:
                continue
            metric, part = key.rsplit("/", 1)
            if part == "num":
                self._num[(task, metric)] += float(value)
            elif part == "den":
                self._den[(task, metric)] += float(value)
            else:
                raise ValueError(f"unknown sum {key!r} of task {task!r}")
        if all(k in host for k in AUC_KEYS):
            keep = np.asarray(host["auc/weights"]) != 0
            self._auc[task].append(
                (
                    np.asarray(host["auc/scores"], np.float64)[keep],
                    np.asarray(host["auc/labels"])[keep] > 0.5,
                )
            )
        self.batches[task] += 1

    def name(self, task: str, metric: str) -> str:
        return f"eval/{self.split}/{registry.canonical_task(task)}/{metric}"

    def counts(self) -> dict[str, float]:
        """The denominators (masked tokens, samples with a target, ...) by metric name."""
        return {self.name(t, m): d for (t, m), d in self._den.items()}

    def result(self) -> dict[str, float]:
        """``{"eval/<split>/<task>/<metric>": float}``; NaN where a denominator is 0."""
        out = {}
        for (task, metric), den in self._den.items():
            out[self.name(task, metric)] = self._num[(task, metric)] / den if den > 0 else math.nan
        for task, parts in self._auc.items():
            scores = np.concatenate([p[0] for p in parts])
            labels = np.concatenate([p[1] for p in parts])
            out[self.name(task, "auc")] = roc_auc(scores, labels)
        return dict(sorted(out.items()))


def chance(
    task: str, batch: Mapping, *, vocab_words: int | None = None, map_variant: str = "hybrid"
) -> dict[str, float]:
    """Chance levels of a task's metrics on a (host) batch, for the note: ``{metric: value}``.

    - mlm ``acc``: ``1 / vocab_words`` (the number of real word ids, e.g. ``hi - lo`` of
      :func:`bevbert_jax.pretrain.tasks.word_id_range`); required for MLM.
    - hsap: the mean over samples with a target of ``1 / #choosable nodes``: unvisited real
      nodes for ``global_acc`` (and ``fused_acc`` with the topo map), real nodes of the local
      action space (``node_cell >= 0``) for ``local_acc`` (and ``fused_acc`` of the metric-only
      variant).
    - msi: ``acc`` = the share of negatives among the scored (cell, class) pairs (the always-0
      predictor); ``auc`` = 0.5.
    - mrc ``acc``: ``1 / #classes``; og ``acc``: the mean ``1 / #objects of the current step``.

    Rows with ``valid=False`` are left out, like in the metrics.
    """
    task = registry.canonical_task(task)
    b = np.asarray(next(iter(batch.values()))).shape[0]
    valid = np.ones(b, bool) if batch.get("valid") is None else np.asarray(batch["valid"], bool)
    if task == "mlm":
        if not vocab_words or vocab_words < 1:
            raise ValueError("MLM's chance level needs vocab_words (the number of real words)")
        return {"acc": 1.0 / int(vocab_words)}
    if task == "hsap":
        node_mask = np.asarray(batch["node_mask"], bool)
        g_ok = valid & (np.asarray(batch["hsap_target"]) >= 0)
        l_ok = valid & (np.asarray(batch["hsap_local_target"]) >= 0)
        n_global = (node_mask & ~np.asarray(batch["node_visited"], bool)).sum(-1)
        n_local = (node_mask & (np.asarray(batch["node_cell"]) >= 0)).sum(-1)

        def mean_inv(n, ok):
            return float(np.mean(1.0 / np.maximum(n[ok], 1))) if ok.any() else math.nan

        out = {}
        if map_variant in registry.HAS_TOPO:
            out["global_acc"] = out["fused_acc"] = mean_inv(n_global, g_ok)
        if map_variant in registry.HAS_METRIC:
            out["local_acc"] = mean_inv(n_local, l_ok)
            if map_variant not in registry.HAS_TOPO:
                out["fused_acc"] = out["local_acc"]
        return dict(sorted(out.items()))
    if task == "msi":
        cells = np.asarray(batch["msi_cells"], bool) & np.asarray(batch["map_mask"], bool)
        cells &= valid[:, None, None]
        labels = np.asarray(batch["msi_labels"])[cells] > 0.5  # [n_cells, C]
        return {"acc": float(1.0 - labels.mean()) if labels.size else math.nan, "auc": 0.5}
    if task == "mrc":
        return {"acc": 1.0 / np.asarray(batch["mrc_probs"]).shape[-1]}
    if task == "og":
        steps = np.asarray(batch["node_step_ids"])
        cur = np.maximum(steps.max(axis=1) - 1, 0)
        objs = np.asarray(batch["obj_mask"], bool)[np.arange(b), cur].sum(-1)
        ok = valid & (np.asarray(batch["og_target"]) >= 0)
        return {"acc": float(np.mean(1.0 / np.maximum(objs[ok], 1))) if ok.any() else math.nan}
    raise ValueError(f"unknown task {task!r}; use one of {registry.TASKS}")
