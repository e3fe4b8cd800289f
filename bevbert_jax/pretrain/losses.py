"""Per-task pre-training losses (paper Sec. 3.3 and the appendix; the reference's ``forward_*``).

One function, :func:`task_losses`, turns a task's forward output (``model(batch, task)``, see
:class:`bevbert_jax.models.bevbert.BEVBert`) and the batch (:mod:`bevbert_jax.batch`) into
per-element ``values`` and ``weights`` of the same shape; the task loss is
:func:`reduce_loss`: ``sum(values * weights) / max(sum(weights), 1)``. Keeping the two apart
lets a data-parallel step sum numerators and denominators over devices before dividing, and
lets logging count the loss units.

Per task (everything in float32, static shapes, jit-able):

- ``mlm`` ``[B, P]``: cross-entropy of ``mlm_logits`` against ``mlm_labels``, weighted by
  ``mlm_weights`` (0 for padding; a negative label also gets weight 0). The reference averages
  over the masked tokens.
- ``hsap`` ``[B]``: per sample ``CE(global_logits, hsap_target) + CE(local_logits,
  hsap_local_target) + CE(fused_logits, hsap_target)``, as the reference sums its three
  ``reduction='none'`` losses. A target of -1 makes its terms 0 (the reference's
  ``ignore_index``); the sample's weight is 1 if any of its targets is set, else 0. Map variants:
  the global term needs the topo map and the local term the metric map (a term whose branch the
  model lacks is left out: its logits are all masked); with the metric map alone the fused scores
  live on the local action space, so their target is ``hsap_local_target``.
- ``msi`` ``[B, S, S, C]``: binary cross-entropy with logits of ``msi_logits`` against
  ``msi_labels``, weight 1 on every class of the masked observed cells (``msi_cells &
  map_mask``); the reference averages over those (cell, class) elements.
- ``mrc`` ``[B, O]``: ``KL(p || softmax(mrc_logits))`` summed over classes, ``p`` =
  ``mrc_probs``, weighted by ``mrc_mask`` (the masked objects of the current step); the
  reference's ``F.kl_div(log_softmax, p).sum(1)`` averaged over the masked objects.
- ``og`` ``[B]``: cross-entropy of ``og_logits`` over the current step's objects against
  ``og_target``; weight 0 where the target is -1.

A target pointing at a masked logit (``NEG_INF`` = -1e9) gives a loss of about 1e9, where the
reference's ``-inf`` would give ``inf``: the builders must only emit choosable targets.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bevbert_jax.config.names import TASKS, canonical_task


def reduce_loss(values: jax.Array, weights: jax.Array) -> jax.Array:
    """``sum(values * weights) / max(sum(weights), 1)`` in float32 (0 when all weights are 0).

    Elements of weight 0 are excluded even where their value is not finite.
    """
    v = jnp.asarray(values, jnp.float32)
    w = jnp.asarray(weights, jnp.float32)
    num = jnp.sum(jnp.where(w != 0, v * w, 0.0))
    return num / jnp.maximum(jnp.sum(w), 1.0)


def task_losses(task: str, outputs: dict, batch: dict) -> tuple[jax.Array, jax.Array]:
    """Per-element losses and weights of one task (module doc).

    Args:
      task: a task name of the model (``mlm``, ``hsap``, ``msi``, ``mrc``, ``og``) or an alias
        the model accepts (``sap``, ``nav``, ``masksem``).
      outputs: ``model.apply(params, batch, task)``'s dict.
      batch: the batch the outputs were computed from (targets included).

    Returns:
      ``(values, weights)``, float32 arrays of the task's shape: mlm ``[B, P]``, hsap ``[B]``,
      msi ``[B, S, S, C]``, mrc ``[B, O]``, og ``[B]``.
    """
    name = canonical_task(task)
    if name == "mlm":
        return _mlm(outputs, batch)
    if name == "hsap":
        return _hsap(outputs, batch)
    if name == "msi":
        return _msi(outputs, batch)
    if name == "mrc":
        return _mrc(outputs, batch)
    if name == "og":
        return _og(outputs, batch)
    raise ValueError(f"unknown task {task!r}; use one of {TASKS}")


# ---- the formulas -----------------------------------------------------------------------------


def _cross_entropy(logits: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(-log softmax(logits)[target] [...], valid [...]) over the last axis; 0 where target < 0."""
    logits = logits.astype(jnp.float32)
    valid = target >= 0
    t = jnp.clip(target, 0, logits.shape[-1] - 1).astype(jnp.int32)
    picked = jnp.take_along_axis(logits, t[..., None], axis=-1)[..., 0]
    nll = jax.nn.logsumexp(logits, axis=-1) - picked
    return jnp.where(valid, nll, 0.0), valid


def _mlm(out, batch):
    values, valid = _cross_entropy(out["mlm_logits"], batch["mlm_labels"])
    weights = jnp.where(valid, batch["mlm_weights"].astype(jnp.float32), 0.0)
    return values, weights


def _hsap(out, batch):
    has_topo = "node_embeds" in out
    has_metric = "node_cell_embeds" in out
    g_tgt, l_tgt = batch["hsap_target"], batch["hsap_local_target"]
    fused_tgt = g_tgt if has_topo else l_tgt
    values, fused_ok = _cross_entropy(out["fused_logits"], fused_tgt)
    any_ok = fused_ok
    if has_topo:
        ce, ok = _cross_entropy(out["global_logits"], g_tgt)
        values, any_ok = values + ce, any_ok | ok
    if has_metric:
        ce, ok = _cross_entropy(out["local_logits"], l_tgt)
        values, any_ok = values + ce, any_ok | ok
    return values, any_ok.astype(jnp.float32)


def _msi(out, batch):
    x = out["msi_logits"].astype(jnp.float32)
    z = batch["msi_labels"].astype(jnp.float32)
    values = -(z * jax.nn.log_sigmoid(x) + (1.0 - z) * jax.nn.log_sigmoid(-x))
    cells = (batch["msi_cells"] & batch["map_mask"]).astype(jnp.float32)
    return values, jnp.broadcast_to(cells[..., None], values.shape)


def _mrc(out, batch):
    logq = jax.nn.log_softmax(out["mrc_logits"].astype(jnp.float32), axis=-1)
    p = batch["mrc_probs"].astype(jnp.float32)
    values = jnp.sum(jax.scipy.special.xlogy(p, p) - p * logq, axis=-1)
    return values, batch["mrc_mask"].astype(jnp.float32)


def _og(out, batch):
    values, valid = _cross_entropy(out["og_logits"], batch["og_target"])
    return values, valid.astype(jnp.float32)
