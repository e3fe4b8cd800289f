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

from bevbert_jax.models.layers import CrossModalLayer, Dtype, EmbedLN, key_bias, maybe_remat
from bevbert_jax.models.text import embed


def gasa_bias(node_dists: jax.Array, node_mask: jax.Array, sprel=None,
              max_dist: float = 30.0) -> jax.Array:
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
        self.step_embeddings = embed(self.max_action_steps, self.hidden, self.dtype,
                                     "step_embeddings")
        if self.use_gasa:
            self.gasa = nn.Dense(1, param_dtype=jnp.float32,
                                 kernel_init=nn.initializers.normal(0.02))
        layer = maybe_remat(CrossModalLayer, self.remat, 5, methods=["visn", "lang"])
        self.layers = [layer(self.hidden, self.num_heads, self.intermediate, self.dropout,
                             self.attention_dropout, self.eps, self.dtype, self.lang_side,
                             name=f"layer_{i}") for i in range(self.num_layers)]

    def embed(self, node_feats: jax.Array, node_step_ids: jax.Array,
              node_loc_fts: jax.Array) -> jax.Array:
        """Node inputs: features [B, N, D] + step [B, N] + location [B, N, 7] -> [B, N, D]."""
        return (node_feats.astype(self.dtype) + self.step_embeddings(node_step_ids)
                + self.pos_embed(node_loc_fts))

    def self_bias(self, node_mask: jax.Array, node_dists: jax.Array) -> jax.Array:
        """[B, 1, N, N] visual self-attention bias (mask + GASA)."""
        return gasa_bias(node_dists, node_mask, self.gasa if self.use_gasa else None,
                         self.gasa_max_dist)

    def __call__(self, txt: jax.Array, txt_bias: jax.Array, node_inputs: jax.Array,
                 node_mask: jax.Array, node_dists: jax.Array,
                 deterministic: bool = True) -> jax.Array:
        """Encodes node inputs [B, N, D] with the words [B, L, D] -> [B, N, D]."""
        bias = self.self_bias(node_mask, node_dists)
        x = node_inputs
        for layer in self.layers:
            x = layer.visn(txt, txt_bias, x, bias, deterministic)
        return x

    def lang(self, txt: jax.Array, txt_bias: jax.Array, node_inputs: jax.Array,
             node_mask: jax.Array, deterministic: bool = True) -> jax.Array:
        """MLM side: words [B, L, D] attend to the (unencoded) node inputs -> [B, L, D]."""
        bias = key_bias(node_mask)
        x = txt
        for layer in self.layers:
            x = layer.lang(x, txt_bias, node_inputs, bias, deterministic)
        return x
