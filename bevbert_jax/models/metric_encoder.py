"""The metric map encoder (paper Sec. 3.2 'Metric Map Encoder', the reference's LocalBEVEncoder).

Cell embedding = LN(W_f m_uv) + LN(W_p [start_loc7 ; p_uv]) + E_nav[navigable], with the polar
position p_uv of each cell centre (:func:`polar_cell_features`) and, as in the reference, the
7-d location of the episode start node concatenated to it. Then ``num_layers`` cross-modal
layers with plain self-attention (no GASA). REVERIE objects of the current step are appended
after the S * S cells.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax.models.layers import (
    Dtype,
    EmbedLN,
    cross_modal_stack,
    key_bias,
    run_lang,
    run_visn,
)
from bevbert_jax.models.text import embed


@functools.lru_cache(maxsize=16)
def polar_cell_features(map_scale: int) -> np.ndarray:
    """Egocentric polar position of every cell centre, ``[S * S, 3]`` float32, row-major.

    For the cell (row, col) with centre offsets ``fwd = S/2 - (row + 0.5)`` (forward = up =
    smaller row) and ``right = (col + 0.5) - S/2`` in cells, ``d = hypot(fwd, right)``:
    ``[right / d, fwd / d, d / (S / 2)]``, and ``[0, 0, 0]`` for the centre cell. In terms of
    the paper's ``[cos theta, sin theta, dis]``, theta is measured counter-clockwise from the
    agent's right; equivalently the first two entries are ``[sin h, cos h]`` of the cell's
    heading ``h`` clockwise from forward (Matterport convention, like the angle features).
    This is exactly the reference's ``bevpos_polar``, so official checkpoints see the inputs
    they were trained with.
    """
    s = int(map_scale)
    c = (np.arange(s, dtype=np.float64) + 0.5) - s / 2.0
    fwd = -c[:, None] * np.ones((1, s))
    right = np.ones((s, 1)) * c[None, :]
    d = np.hypot(fwd, right)
    safe = np.where(d > 0, d, 1.0)
    out = np.stack([np.where(d > 0, right / safe, 0.0), np.where(d > 0, fwd / safe, 0.0),
                    d / (s / 2.0)], axis=-1)
    return out.reshape(s * s, 3).astype(np.float32)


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

    def embed(self, map_feats: jax.Array, map_nav: jax.Array,
              start_loc_fts: jax.Array) -> jax.Array:
        """Cell inputs: features [B, S, S, Dg], navigability [B, S, S], start loc [B, 7]
        -> [B, S * S, D]."""
        b, s = map_feats.shape[:2]
        polar = jnp.asarray(polar_cell_features(s))  # [S*S, 3]
        pos = jnp.concatenate([jnp.broadcast_to(start_loc_fts[:, None, :], (b, s * s, 7)),
                               jnp.broadcast_to(polar[None], (b, s * s, 3))], -1)
        return (self.fts_embed(map_feats.reshape(b, s * s, -1)) + self.pos_embed(pos)
                + self.nav_embeddings(map_nav.reshape(b, s * s).astype(jnp.int32)))

    def __call__(self, txt: jax.Array, txt_bias: jax.Array, tokens: jax.Array,
                 token_mask: jax.Array, deterministic: bool = True) -> jax.Array:
        """Encodes cell (+ object) tokens [B, M, D] with the words [B, L, D] -> [B, M, D]."""
        bias = key_bias(token_mask)
        return run_visn(self.layers, txt, txt_bias, tokens, bias, deterministic)

    def lang(self, txt: jax.Array, txt_bias: jax.Array, tokens: jax.Array,
             token_mask: jax.Array, deterministic: bool = True) -> jax.Array:
        """MLM side: words [B, L, D] attend to the (unencoded) cell tokens -> [B, L, D]."""
        return run_lang(self.layers, txt, txt_bias, tokens, token_mask, deterministic)
