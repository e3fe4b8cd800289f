"""The metric map encoder (paper Sec. 3.2 'Metric Map Encoder', the reference's LocalBEVEncoder).

Cell embedding = LN(W_f m_uv) + LN(W_p [start_loc7 ; p_uv]) + E_nav[navigable], with the polar
position p_uv of each cell centre (:func:`bevbert_jax.geometry.polar_cell_features`) and, as in
the reference, the 7-d location of the episode start node concatenated to it. Then
``num_layers`` cross-modal layers with plain self-attention (no GASA). REVERIE objects of the
current step are appended after the S * S cells.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax import geometry
from bevbert_jax.models.layers import (
    Dtype,
    EmbedLN,
    cross_modal_stack,
    key_bias,
    run_lang,
    run_visn,
)
from bevbert_jax.models.text import embed


class MetricEncoder(nn.Module):
    """Params: ``fts_embed`` (dense Dg -> D, ln), ``pos_embed`` (dense 10 -> D, ln),
    ``nav_embeddings`` [2, D], ``layer_{i}``."""

    hidden: int
    num_heads: int
    intermediate: int
    num_layers: int
    map_scale: int = 21
    lang_side: bool = False
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    remat: bool = False

    def setup(self):
        self.fts_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        self.pos_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        self.nav_embeddings = embed(2, self.hidden, self.dtype, "nav_embeddings")
        self.layers = cross_modal_stack(self)

    def embed(
        self, map_feats: jax.Array, map_nav: jax.Array, start_loc_fts: jax.Array
    ) -> jax.Array:
        """Cell inputs: features [B, S, S, Dg], navigability [B, S, S], start loc [B, 7]
        -> [B, S * S, D]."""
        b, s = map_feats.shape[:2]
        polar = jnp.asarray(geometry.polar_cell_features(s))  # [S*S, 3]
        pos = jnp.concatenate(
            [
                jnp.broadcast_to(start_loc_fts[:, None, :], (b, s * s, 7)),
                jnp.broadcast_to(polar[None], (b, s * s, 3)),
            ],
            -1,
        )
        return (
            self.fts_embed(map_feats.reshape(b, s * s, -1))
            + self.pos_embed(pos)
            + self.nav_embeddings(map_nav.reshape(b, s * s).astype(jnp.int32))
        )

    def __call__(
        self,
        txt: jax.Array,
        txt_bias: jax.Array,
        tokens: jax.Array,
        token_mask: jax.Array,
        deterministic: bool = True,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """Encodes cell (+ object) tokens [B, M, D] with the words [B, L, D] -> [B, M, D]
        (``rows`` [B, K]: the outputs of those tokens only, [B, K, D])."""
        bias = key_bias(token_mask)
        return run_visn(self.layers, txt, txt_bias, tokens, bias, deterministic, rows)

    def lang(
        self,
        txt: jax.Array,
        txt_bias: jax.Array,
        tokens: jax.Array,
        token_mask: jax.Array,
        deterministic: bool = True,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """MLM side: words [B, L, D] attend to the (unencoded) cell tokens -> [B, L, D]
        (``rows`` [B, K]: those words only, [B, K, D])."""
        return run_lang(self.layers, txt, txt_bias, tokens, token_mask, deterministic, rows)
