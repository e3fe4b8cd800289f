"""Prediction heads: MLM (tied to the word embeddings) and HSAP (paper Eq. 3-4: the global and
local scorers, the gate and the fusion, for every map variant).

HSAP lives here whole: :func:`hsap_scores` applies the two scorers, computes the gate
(dynamic: sigmoid FFN of [stop node ; centre cell]; fixed: 0.5; 1 for the topo-only and 0 for the
metric-only variant) and fuses with :func:`fuse_scores`, a pure function that can be checked by
hand. The scorer and gate modules are declared by :class:`~bevbert_jax.models.bevbert.BEVBert`
(as ``global_sap``, ``local_sap``, ``sap_fuse``) so their parameter names stay those the
checkpoint converters know. MSI, MRC and OG are plain ``ClsHead`` classifiers. Nodes are the topo
map's (index 0 = stop); the local action space is given per node by ``node_cell`` (>= 0: the
node's cell on the metric map; stop -> the centre cell).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models import ops
from bevbert_jax.models.layers import NEG_INF, Dtype, gelu, layer_norm


class MLMHead(nn.Module):
    """BERT's LM head: Dense -> GELU -> LN -> tied decoder (+ bias).

    Params: ``transform`` (dense), ``ln``, ``bias`` [vocab]. The decoder weight is the word
    embedding table, passed in as ``attend`` (no copy).
    """

    hidden: int
    vocab_size: int
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array, attend, vocab_ids: jax.Array | None = None) -> jax.Array:
        """Hidden states [..., D] at masked positions -> vocabulary logits [..., vocab] float32.

        ``vocab_ids`` [K]: the logits of those tokens only, [..., K] (``attend`` then maps to
        those K, e.g. the word embeddings' rows ``vocab_ids``): a corpus's word pieces.
        """
        h = gelu(ops.dense(self.hidden, self.dtype, name="transform")(h))
        h = layer_norm(self.eps, self.dtype, "ln")(h)
        bias = self.param("bias", nn.initializers.zeros, (self.vocab_size,), jnp.float32)
        if vocab_ids is not None:
            bias = bias[vocab_ids]
        return attend(h).astype(jnp.float32) + bias


def gather_cells(cell_values: jax.Array, node_cell: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-node values of the node's cell: ``[B, M, ...]`` at ``node_cell`` [B, N].

    Returns (values [B, N, ...] (arbitrary where node_cell < 0), in_local [B, N] bool).
    """
    in_local = node_cell >= 0
    idx = jnp.clip(node_cell, 0, cell_values.shape[1] - 1)
    idx = idx.reshape(idx.shape + (1,) * (cell_values.ndim - 2))
    return jnp.take_along_axis(cell_values, idx, axis=1), in_local


def fuse_scores(
    s_global: jax.Array,
    s_local: jax.Array,
    gate: jax.Array,
    node_mask: jax.Array,
    node_visited: jax.Array,
    in_local: jax.Array,
    rule: str = "paper",
):
    """Hybrid action scores over nodes (paper Eq. 4), visited and padded nodes masked.

    Args:
      s_global: [B, N] topo scores ``s^G`` (FFN of the node embeddings).
      s_local: [B, N] metric scores ``s^M`` of each node's cell (any value where not local).
      gate: [B] the fusion weight ``delta`` in (0, 1) (1 = topo only, 0 = metric only).
      node_mask: [B, N] real nodes (incl. the stop node 0).
      node_visited: [B, N] visited nodes (never chosen).
      in_local: [B, N] nodes in the local action space (node_cell >= 0; includes stop).
      rule: ``paper``: ``s = delta s^G + (1 - delta) s^M`` on the local action space and
        ``s^G`` elsewhere. ``reference``: the authors' code: ``delta s^G`` everywhere plus
        ``(1 - delta) s^M`` on the local nodes, and every non-local unvisited node receives
        the summed ``(1 - delta) s^M`` of the visited local nodes (their 'back-off' logits).

    Returns:
      dict(global_logits, local_logits, fused_logits) [B, N] float32 with NEG_INF where masked.
      global: ``s^G`` (paper) / ``delta s^G`` (reference) over unvisited real nodes; local:
      ``s^M`` / ``(1 - delta) s^M`` over the local action space (visited local nodes kept, as
      the reference's local loss sees them); fused: the scores to act on.
    """
    s_global = s_global.astype(jnp.float32)
    s_local = s_local.astype(jnp.float32)
    d = gate.astype(jnp.float32)[:, None]  # [B, 1]
    choosable = node_mask & ~node_visited
    local_ok = node_mask & in_local
    if rule == "paper":
        g, l_ = s_global, s_local
        fused = jnp.where(in_local, d * s_global + (1.0 - d) * s_local, s_global)
    elif rule == "reference":
        g, l_ = d * s_global, (1.0 - d) * s_local
        backoff = jnp.sum(jnp.where(local_ok & node_visited, l_, 0.0), axis=1, keepdims=True)
        fused = g + jnp.where(in_local, l_, backoff)
    else:
        raise ValueError(f"unknown HSAP fusion rule {rule!r}; use paper or reference")
    return dict(
        global_logits=jnp.where(choosable, g, NEG_INF),
        local_logits=jnp.where(local_ok, l_, NEG_INF),
        fused_logits=jnp.where(choosable, fused, NEG_INF),
    )


def hsap_scores(
    node_embeds,
    node_cell_embeds,
    centre_embed,
    node_cell,
    node_mask,
    node_visited,
    *,
    global_head,
    local_head,
    fuse_head,
    rule: str = "paper",
) -> dict:
    """Hybrid action scores of a map variant (paper Eq. 3-4).

    Args:
      node_embeds: [B, N, D] topo-encoder outputs, or None (metric-only variant).
      node_cell_embeds: [B, N, D] the metric-encoder output of each node's cell (any value
        where ``node_cell`` < 0; :func:`gather_cells`), or None (topo-only variant).
      centre_embed: [B, D] the centre cell's output (the gate's input), or None with
        ``node_cell_embeds``.
      node_cell: [B, N] each node's cell (-1 outside the local action space).
      node_mask, node_visited: [B, N] real and visited nodes.
      global_head, local_head: the scorers (``[.., D] -> [.., 1]``); None where the map is absent.
      fuse_head: the dynamic gate's FFN (``[B, 2D] -> [B, 1]``), or None for the fixed 0.5 gate
        (hybrid) / the variant's constant gate.
      rule: the fusion rule of :func:`fuse_scores`.

    Returns:
      dict(global_logits, local_logits, fused_logits [B, N] float32, gate [B]). The metric-only
      variant can choose only the local action space (global logits all NEG_INF).
    """
    b, n = node_mask.shape
    in_local = node_cell >= 0
    s_global = jnp.zeros((b, n), jnp.float32)
    s_local = jnp.zeros((b, n), jnp.float32)
    if node_embeds is not None:
        s_global = global_head(node_embeds)[..., 0]
    if node_cell_embeds is not None:
        s_local = local_head(node_cell_embeds)[..., 0]
    if node_embeds is not None and node_cell_embeds is not None:
        if fuse_head is not None:
            state = jnp.concatenate([node_embeds[:, 0], centre_embed], -1)
            gate = jax.nn.sigmoid(fuse_head(state)[..., 0])
        else:
            gate = jnp.full((b,), 0.5, jnp.float32)
    elif node_embeds is not None:  # topo only
        gate = jnp.ones((b,), jnp.float32)
        in_local = jnp.zeros_like(in_local)
    else:  # metric only
        gate = jnp.zeros((b,), jnp.float32)
    out = fuse_scores(s_global, s_local, gate, node_mask, node_visited, in_local, rule)
    if node_embeds is None:
        out["fused_logits"] = jnp.where(in_local, out["fused_logits"], NEG_INF)
        out["global_logits"] = jnp.full_like(out["global_logits"], NEG_INF)
    out["gate"] = gate
    return out
