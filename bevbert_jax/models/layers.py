"""Transformer building blocks shared by every encoder (Flax linen).

BERT/LXMERT conventions: post-LN sub-layers (``LN(x + Dropout(Sublayer(x)))``) with exact
(erf) GELU, separate query/key/value projections, additive attention biases. The panorama
encoder uses pre-LN layers instead (:class:`PreLNLayer`). Parameters are kept in float32; the
compute dtype (``dtype``) is float32 or bfloat16, with softmax and LayerNorm statistics in
float32. Parameter names are stable: the PyTorch converters depend on them.

Attention biases are float32 arrays broadcastable to ``[B, H, Lq, Lk]``; masked keys get
:data:`NEG_INF`, a large finite negative (a fully padded query row then gives a harmless
uniform average instead of NaN).

The products, dense layers, dropout and attention are :mod:`bevbert_jax.models.ops`'s (one
namespace; its kernel set is chosen once per process).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models import ops
from bevbert_jax.models.init import Dtype

NEG_INF = -1e9  # additive bias of masked keys / masked logits (finite: no NaN rows)


def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as BERT/LXMERT."""
    return jax.nn.gelu(x, approximate=False)


def key_bias(mask: jax.Array) -> jax.Array:
    """Additive attention bias from a key mask: ``[B, Lk] bool -> [B, 1, 1, Lk] float32``."""
    return jnp.where(mask, 0.0, NEG_INF).astype(jnp.float32)[:, None, None, :]


class Dropout(nn.Module):
    """``nn.Dropout`` with the kernel set's mask (:func:`ops.dropout`); 'dropout' RNG."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        if deterministic or self.rate <= 0.0:
            return x
        return ops.dropout(x, self.rate, self.make_rng("dropout"))


def layer_norm(eps: float, dtype: Dtype, name: str) -> nn.LayerNorm:
    """A LayerNorm with float32 params and statistics."""
    return nn.LayerNorm(epsilon=eps, dtype=dtype, param_dtype=jnp.float32, name=name)


class AttentionBlock(nn.Module):
    """Post-LN (cross-)attention sub-layer: ``LN(x + Dropout(W_o Attn(x, ctx)))``.

    Params: ``query``, ``key``, ``value``, ``out`` (Dense), ``ln`` (LayerNorm).
    """

    hidden: int
    num_heads: int
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        ctx: jax.Array | None = None,
        bias: jax.Array | None = None,
        deterministic: bool = True,
    ) -> jax.Array:
        ctx = x if ctx is None else ctx
        q = ops.dense(self.hidden, self.dtype, name="query")(x)
        k = ops.dense(self.hidden, self.dtype, name="key")(ctx)
        v = ops.dense(self.hidden, self.dtype, name="value")(ctx)
        h = ops.attention(
            q, k, v, bias, self.num_heads, self.attention_dropout, deterministic, self
        )
        h = ops.dense(self.hidden, self.dtype, name="out")(h)
        h = Dropout(self.dropout)(h, deterministic=deterministic)
        return layer_norm(self.eps, self.dtype, "ln")(h + x.astype(h.dtype))


class FFNBlock(nn.Module):
    """Post-LN feed-forward sub-layer: ``LN(x + Dropout(W_2 GELU(W_1 x)))``.

    Params: ``inter``, ``out`` (Dense), ``ln`` (LayerNorm).
    """

    hidden: int
    intermediate: int
    dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        h = gelu(ops.dense(self.intermediate, self.dtype, name="inter")(x))
        h = ops.dense(self.hidden, self.dtype, name="out")(h)
        h = Dropout(self.dropout)(h, deterministic=deterministic)
        return layer_norm(self.eps, self.dtype, "ln")(h + x.astype(h.dtype))


class TransformerLayer(nn.Module):
    """A BERT layer: post-LN self-attention then FFN. Params: ``attn``, ``ffn``."""

    hidden: int
    num_heads: int
    intermediate: int
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool = True) -> jax.Array:
        x = AttentionBlock(
            self.hidden,
            self.num_heads,
            self.dropout,
            self.attention_dropout,
            self.eps,
            self.dtype,
            name="attn",
        )(x, None, bias, deterministic)
        return FFNBlock(
            self.hidden,
            self.intermediate,
            self.dropout,
            self.eps,
            self.dtype,
            name="ffn",
        )(x, deterministic)


class PreLNLayer(nn.Module):
    """A pre-LN transformer layer (the panorama encoder's, DETR/PyTorch style).

    ``x + Drop(MHA(LN1(x)))`` then ``x + Drop(W_2 Drop(GELU(W_1 LN2(x))))``. Params:
    ``ln1``, ``query``, ``key``, ``value``, ``out``, ``ln2``, ``inter``, ``ffn_out``.
    Its LayerNorms use ``ln_eps`` (PyTorch's default 1e-5 in the reference).
    """

    hidden: int
    num_heads: int
    intermediate: int
    dropout: float = 0.1
    ln_eps: float = 1e-5
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool = True) -> jax.Array:
        h = layer_norm(self.ln_eps, self.dtype, "ln1")(x)
        q = ops.dense(self.hidden, self.dtype, name="query")(h)
        k = ops.dense(self.hidden, self.dtype, name="key")(h)
        v = ops.dense(self.hidden, self.dtype, name="value")(h)
        # torch's nn.MultiheadAttention applies its dropout to the attention probabilities
        h = ops.attention(q, k, v, bias, self.num_heads, self.dropout, deterministic, self)
        h = ops.dense(self.hidden, self.dtype, name="out")(h)
        x = x + Dropout(self.dropout)(h, deterministic=deterministic)
        h = layer_norm(self.ln_eps, self.dtype, "ln2")(x)
        h = gelu(ops.dense(self.intermediate, self.dtype, name="inter")(h))
        h = Dropout(self.dropout)(h, deterministic=deterministic)
        h = ops.dense(self.hidden, self.dtype, name="ffn_out")(h)
        return x + Dropout(self.dropout)(h, deterministic=deterministic)


class CrossModalLayer(nn.Module):
    """An LXMERT-style cross-modal layer as BEVBert uses it (the reference's GraphLXRTXLayer).

    Visual direction (:meth:`visn`, every map encoder layer): cross-attention from the map
    tokens to the words, then self-attention over the map tokens (with an optional extra bias:
    GASA), then FFN. Language direction (:meth:`lang`, MLM only): cross-attention from the words
    to the map tokens (the same ``cross`` weights), word self-attention, FFN. Params:
    ``cross``, ``visn_attn``, ``visn_ffn`` and, with ``lang_side``, ``lang_attn``,
    ``lang_ffn``.
    """

    hidden: int
    num_heads: int
    intermediate: int
    dropout: float = 0.1
    attention_dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    lang_side: bool = False

    def setup(self):
        att = dict(
            hidden=self.hidden,
            num_heads=self.num_heads,
            dropout=self.dropout,
            attention_dropout=self.attention_dropout,
            eps=self.eps,
            dtype=self.dtype,
        )
        ffn = dict(
            hidden=self.hidden,
            intermediate=self.intermediate,
            dropout=self.dropout,
            eps=self.eps,
            dtype=self.dtype,
        )
        self.cross = AttentionBlock(**att)
        self.visn_attn = AttentionBlock(**att)
        self.visn_ffn = FFNBlock(**ffn)
        if self.lang_side:
            self.lang_attn = AttentionBlock(**att)
            self.lang_ffn = FFNBlock(**ffn)

    def __call__(self, lang, lang_bias, visn, visn_bias, deterministic: bool = True):
        """Same as :meth:`visn` (the direction every map encoder layer runs)."""
        return self.visn(lang, lang_bias, visn, visn_bias, deterministic)

    def visn(
        self,
        lang: jax.Array,
        lang_bias: jax.Array,
        visn: jax.Array,
        visn_bias: jax.Array,
        deterministic: bool = True,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """Map tokens [B, M, D] attend to words [B, L, D], then to each other; -> [B, M, D].

        ``lang_bias`` [B, 1, 1, L] masks padded words; ``visn_bias`` (broadcastable to
        [B, H, M, M]) masks padded map tokens and carries GASA when used. ``rows`` [B, K]:
        only those tokens' outputs, [B, K, D] (every token still serves as a key).
        """
        x = self.cross(visn, lang, lang_bias, deterministic)
        if rows is None:
            x = self.visn_attn(x, None, visn_bias, deterministic)
        else:
            x = self.visn_attn(take_rows(x, rows), x, query_rows(visn_bias, rows), deterministic)
        return self.visn_ffn(x, deterministic)

    def lang(
        self,
        lang: jax.Array,
        lang_bias: jax.Array,
        visn: jax.Array,
        visn_bias: jax.Array,
        deterministic: bool = True,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """Words [B, L, D] attend to map tokens [B, M, D], then to each other; -> [B, L, D].

        ``visn_bias`` [B, 1, 1, M] masks padded map tokens (no GASA on this side). ``rows``
        [B, K]: only those words' outputs, [B, K, D].
        """
        x = self.cross(lang, visn, visn_bias, deterministic)
        if rows is None:
            x = self.lang_attn(x, None, lang_bias, deterministic)
        else:
            x = self.lang_attn(take_rows(x, rows), x, query_rows(lang_bias, rows), deterministic)
        return self.lang_ffn(x, deterministic)


def cross_modal_stack(enc: nn.Module) -> list[CrossModalLayer]:
    """``enc.num_layers`` cross-modal layers ``layer_{i}`` from a map encoder's fields (for its
    ``setup``), rematerialised per layer when ``enc.remat``."""
    layer = maybe_remat(CrossModalLayer, enc.remat, 5, methods=["visn", "lang"])
    return [
        layer(
            enc.hidden,
            enc.num_heads,
            enc.intermediate,
            enc.dropout,
            enc.attention_dropout,
            enc.eps,
            enc.dtype,
            enc.lang_side,
            name=f"layer_{i}",
        )
        for i in range(enc.num_layers)
    ]


def take_rows(x: jax.Array, rows: jax.Array) -> jax.Array:
    """``x`` [B, M, ...] at ``rows`` [B, K] (int, in range) -> [B, K, ...]."""
    idx = rows.reshape(rows.shape + (1,) * (x.ndim - 2))
    return jnp.take_along_axis(x, idx, axis=1)


def query_rows(bias: jax.Array, rows: jax.Array) -> jax.Array:
    """An attention bias [B|1, H|1, M|1, M] restricted to the query ``rows`` [B, K]."""
    if bias.shape[-2] == 1:
        return bias
    idx = rows[:, None, :, None]  # [B, 1, K, 1] over [B, H, M, M]
    return jnp.take_along_axis(jnp.broadcast_to(bias, (rows.shape[0],) + bias.shape[1:]), idx, 2)


def run_visn(layers, txt, txt_bias, x, bias, deterministic: bool, rows=None) -> jax.Array:
    """Map tokens ``x`` [B, M, D] through every layer's visual direction -> [B, M, D], or
    with ``rows`` [B, K] the last layer on those tokens only -> [B, K, D]."""
    for i, layer in enumerate(layers):
        last = rows if i == len(layers) - 1 else None
        x = layer.visn(txt, txt_bias, x, bias, deterministic, last)
    return x


def run_lang(
    layers, txt, txt_bias, tokens, token_mask, deterministic: bool, rows=None
) -> jax.Array:
    """MLM side: words [B, L, D] through every layer's language direction, attending to the
    (unencoded) map ``tokens`` [B, M, D] with ``token_mask`` [B, M] -> [B, L, D], or with
    ``rows`` [B, K] the last layer on those words only -> [B, K, D]."""
    bias = key_bias(token_mask)
    x = txt
    for i, layer in enumerate(layers):
        last = rows if i == len(layers) - 1 else None
        x = layer.lang(x, txt_bias, tokens, bias, deterministic, last)
    return x


class ClsHead(nn.Module):
    """The reference's prediction FFN: ops.dense(D) -> ReLU -> LN -> ops.dense(out).

    Params: ``dense``, ``ln``, ``out``.
    """

    hidden: int
    out_features: int = 1
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(ops.dense(self.hidden, self.dtype, name="dense")(x))
        h = layer_norm(1e-12, self.dtype, "ln")(h)
        return ops.dense(self.out_features, self.dtype, name="out")(h).astype(jnp.float32)


class EmbedLN(nn.Module):
    """Dense projection followed by LayerNorm (the reference's ``Sequential(Linear, LN)``).

    Params: ``dense``, ``ln``.
    """

    hidden: int
    eps: float = 1e-12
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return layer_norm(self.eps, self.dtype, "ln")(
            ops.dense(self.hidden, self.dtype, name="dense")(x)
        )


def maybe_remat(cls, remat: bool, deterministic_argnum: int, methods=None):
    """``nn.remat(cls)`` when ``remat`` (else ``cls``), with the ``deterministic`` flag static.

    ``deterministic_argnum`` is the flag's position in the call signature, ``self`` being 0.
    """
    if not remat:
        return cls
    return nn.remat(cls, static_argnums=(deterministic_argnum,), methods=methods)
