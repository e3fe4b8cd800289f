"""The topo map encoder (paper Sec. 3.2 'Topo Map Encoder', the reference's GlobalMapEncoder).

Node embedding = node feature + E_step[last visit step] + LN(W_loc loc7); then ``num_layers``
cross-modal layers whose visual self-attention carries the graph-aware (GASA) bias
``w * d_ij / d_max + b`` (one learned affine map of the shortest-path distance, shared by all
heads and layers) on top of the padding mask.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models.layers import (
    Dtype,
    EmbedLN,
    cross_modal_stack,
    key_bias,
    run_lang,
    run_visn,
)
from bevbert_jax.models.text import embed


def gasa_bias(
    node_dists: jax.Array, node_mask: jax.Array, sprel=None, max_dist: float = 30.0
) -> jax.Array:
    """Self-attention bias over nodes: padding mask plus (optionally) GASA.

    Args:
      node_dists: [B, N, N] shortest-path metres.
      node_mask: [B, N] bool.
      sprel: the learned affine map ``x -> w x + b`` on ``[..., 1]`` arrays (None: no GASA).
      max_dist: distances are divided by this first.

    Returns:
      [B, 1, N, N] float32 additive bias: ``mask_bias[j] + w * d_ij / max_dist + b``.
    """
    bias = key_bias(node_mask)  # [B, 1, 1, N]
    n = node_mask.shape[1]
    if sprel is None:
        return jnp.broadcast_to(bias, (bias.shape[0], 1, n, n))
    d = (node_dists.astype(jnp.float32) / max_dist)[..., None]  # [B, N, N, 1]
    return bias + sprel(d)[..., 0].astype(jnp.float32)[:, None]


class TopoEncoder(nn.Module):
    """Params: ``pos_embed`` (dense 7 -> D, ln), ``step_embeddings`` [max_steps, D],
    ``gasa`` (kernel [1, 1], bias [1]) when ``use_gasa``, ``layer_{i}``."""

    hidden: int
    num_heads: int
    intermediate: int
    num_layers: int
    max_action_steps: int = 100
    use_gasa: bool = True
    gasa_max_dist: float = 30.0
    lang_side: bool = False
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    remat: bool = False

    def setup(self):
        self.pos_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        self.step_embeddings = embed(
            self.max_action_steps, self.hidden, self.dtype, "step_embeddings"
        )
        if self.use_gasa:
            self.gasa = nn.Dense(
                1, param_dtype=jnp.float32, kernel_init=nn.initializers.normal(0.02)
            )
        self.layers = cross_modal_stack(self)

    def embed(
        self, node_feats: jax.Array, node_step_ids: jax.Array, node_loc_fts: jax.Array
    ) -> jax.Array:
        """Node inputs: features [B, N, D] + step [B, N] + location [B, N, 7] -> [B, N, D]."""
        return (
            node_feats.astype(self.dtype)
            + self.step_embeddings(node_step_ids)
            + self.pos_embed(node_loc_fts)
        )

    def self_bias(self, node_mask: jax.Array, node_dists: jax.Array) -> jax.Array:
        """[B, 1, N, N] visual self-attention bias (mask + GASA)."""
        return gasa_bias(
            node_dists, node_mask, self.gasa if self.use_gasa else None, self.gasa_max_dist
        )

    def __call__(
        self,
        txt: jax.Array,
        txt_bias: jax.Array,
        node_inputs: jax.Array,
        node_mask: jax.Array,
        node_dists: jax.Array,
        deterministic: bool = True,
    ) -> jax.Array:
        """Encodes node inputs [B, N, D] with the words [B, L, D] -> [B, N, D]."""
        bias = self.self_bias(node_mask, node_dists)
        return run_visn(self.layers, txt, txt_bias, node_inputs, bias, deterministic)

    def lang(
        self,
        txt: jax.Array,
        txt_bias: jax.Array,
        node_inputs: jax.Array,
        node_mask: jax.Array,
        deterministic: bool = True,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """MLM side: words [B, L, D] attend to the (unencoded) node inputs -> [B, L, D]
        (``rows`` [B, K]: those words only, [B, K, D])."""
        return run_lang(self.layers, txt, txt_bias, node_inputs, node_mask, deterministic, rows)
