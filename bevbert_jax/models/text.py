"""The text encoder: BERT embeddings (word + position + token type, LayerNorm) and L post-LN
transformer layers (paper Sec. 3.2 'Text Encoder'; the LXMERT/BERT language layers).

RxR's multilingual variant loads XLM-R weights into the same structure; its position ids start
at ``padding_idx + 1 = 2`` (``position_offset``).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models.init import dense_init
from bevbert_jax.models.layers import (
    Dropout,
    Dtype,
    TransformerLayer,
    key_bias,
    layer_norm,
    maybe_remat,
)


def embed(num: int, hidden: int, dtype: Dtype, name: str) -> nn.Embed:
    """An embedding table with BERT init (normal 0.02) and float32 params."""
    return nn.Embed(
        num, hidden, dtype=dtype, param_dtype=jnp.float32, embedding_init=dense_init(), name=name
    )


class TextEmbeddings(nn.Module):
    """Word + position + token-type embeddings, LayerNorm, dropout.

    Params: ``word_embeddings`` [vocab, D], ``position_embeddings`` [max_positions, D],
    ``token_type_embeddings`` [type_vocab, D], ``ln``. Row 1 of the token-type table is the
    panorama tokens' type embedding (:meth:`type_embedding`).
    """

    vocab_size: int
    hidden: int
    max_positions: int = 512
    type_vocab_size: int = 2
    position_offset: int = 0
    dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    def setup(self):
        self.word_embeddings = embed(self.vocab_size, self.hidden, self.dtype, "word_embeddings")
        self.position_embeddings = embed(
            self.max_positions, self.hidden, self.dtype, "position_embeddings"
        )
        self.token_type_embeddings = embed(
            self.type_vocab_size, self.hidden, self.dtype, "token_type_embeddings"
        )
        self.ln = layer_norm(self.eps, self.dtype, "ln")
        self.drop = Dropout(self.dropout)

    def __call__(self, ids: jax.Array, deterministic: bool = True) -> jax.Array:
        """Token ids [B, L] int32 -> embeddings [B, L, D] (token type 0, positions from 0)."""
        pos = self.position_offset + jnp.arange(ids.shape[1])
        x = (
            self.word_embeddings(ids)
            + self.position_embeddings(pos)[None]
            + self.token_type_embeddings(jnp.zeros_like(ids))
        )
        return self.drop(self.ln(x), deterministic=deterministic)

    def type_embedding(self, type_id: int) -> jax.Array:
        """Row ``type_id`` of the token-type table, [D]."""
        return self.token_type_embeddings(jnp.asarray(type_id, jnp.int32))

    def attend(self, h: jax.Array) -> jax.Array:
        """Tied output projection: ``h @ word_embeddings.T``, [..., D] -> [..., vocab]."""
        return self.word_embeddings.attend(h)


class TextEncoder(nn.Module):
    """Embeddings + ``num_layers`` BERT layers. Params: ``embeddings``, ``layer_{i}``."""

    vocab_size: int
    hidden: int
    num_heads: int
    intermediate: int
    num_layers: int
    max_positions: int = 512
    type_vocab_size: int = 2
    position_offset: int = 0
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    remat: bool = False

    def setup(self):
        self.embeddings = TextEmbeddings(
            self.vocab_size,
            self.hidden,
            self.max_positions,
            self.type_vocab_size,
            self.position_offset,
            self.dropout,
            self.eps,
            self.dtype,
        )
        layer = maybe_remat(TransformerLayer, self.remat, 3)
        self.layers = [
            layer(
                self.hidden,
                self.num_heads,
                self.intermediate,
                self.dropout,
                self.attention_dropout,
                self.eps,
                self.dtype,
                name=f"layer_{i}",
            )
            for i in range(self.num_layers)
        ]

    def __call__(self, ids: jax.Array, mask: jax.Array, deterministic: bool = True) -> jax.Array:
        """Token ids [B, L] and mask [B, L] -> contextual word embeddings [B, L, D]."""
        x = self.embeddings(ids, deterministic)
        bias = key_bias(mask)  # [B, 1, 1, L]
        for layer in self.layers:
            x = layer(x, bias, deterministic)
        return x
