"""Transformer building blocks shared by every encoder (Flax linen).

BERT/LXMERT conventions: post-LN sub-layers (``LN(x + Dropout(Sublayer(x)))``) with exact
(erf) GELU, separate query/key/value projections, additive attention biases. The panorama
encoder uses pre-LN layers instead (:class:`PreLNLayer`). Parameters are kept in float32; the
compute dtype (``dtype``) is float32 or bfloat16, with softmax and LayerNorm statistics in
float32. Parameter names are stable: the PyTorch converters depend on them.

Attention biases are float32 arrays broadcastable to ``[B, H, Lq, Lk]``; masked keys get
:data:`NEG_INF`, a large finite negative (a fully padded query row then gives a harmless
uniform average instead of NaN).

Kernels (``kernels`` field, :data:`KERNELS`; ``model.kernels`` in the config, resolved by
:func:`resolve_kernels`): ``'cpu'`` uses the tricks that make XLA:CPU fast (:func:`mixed_einsum`
for bfloat16 products, the counter-hash dropout :func:`keep_mask`); ``'accelerator'`` leaves
the choice to XLA's GPU/TPU backends: plain ``dot_general`` in the compute dtype,
``jax.random.bernoulli`` dropout, and ``jax.nn.dot_product_attention`` (XLA or cuDNN picks the
kernel) wherever no attention-probability dropout is applied. Both compute the same function
(with dropout off: the same outputs and gradients up to float rounding); dropout masks differ.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

NEG_INF = -1e9  # additive bias of masked keys / masked logits (finite: no NaN rows)
Dtype = Any
KERNELS = ("cpu", "accelerator")  # resolved kernel sets (registry.KERNELS adds 'auto')


def resolve_kernels(kernels: str, backend: str | None = None) -> str:
    """``model.kernels`` -> one of :data:`KERNELS`: ``'auto'`` is ``'cpu'`` on the CPU backend
    (``jax.default_backend()`` unless ``backend`` is given) and ``'accelerator'`` elsewhere."""
    if kernels == "auto":
        return "cpu" if (backend or jax.default_backend()) == "cpu" else "accelerator"
    if kernels not in KERNELS:
        raise ValueError(f"model.kernels={kernels!r}; use one of auto, {', '.join(KERNELS)}")
    return kernels


def dense_init(stddev: float = 0.02):
    """BERT's initialiser: truncated-free normal with the given std (biases zero)."""
    return nn.initializers.normal(stddev)


def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as BERT/LXMERT."""
    return jax.nn.gelu(x, approximate=False)


def key_bias(mask: jax.Array) -> jax.Array:
    """Additive attention bias from a key mask: ``[B, Lk] bool -> [B, 1, 1, Lk] float32``."""
    return jnp.where(mask, 0.0, NEG_INF).astype(jnp.float32)[:, None, None, :]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def mixed_einsum(spec: str, a: jax.Array, b: jax.Array) -> jax.Array:
    """``einsum(spec, a, b)`` accumulated and returned in float32, also in the backward pass.

    For bfloat16 operands. XLA's CPU backend runs a bf16 x bf16 product on its fast matrix
    units (AMX / oneDNN) only when the product accumulates in float32
    (``preferred_element_type``); a plain bf16 einsum, and the transposed products autodiff
    derives from one, take a much slower path (docs/performance.md). The backward
    pass here is written out so that its two products are bf16 x bf16 -> f32 as well.
    ``spec`` is a two-operand spec without ellipsis in which every index appears in at least
    two of the three terms (true for dense layers and attention). Keep batch axes leading in
    every term: XLA:CPU has no bf16 x bf16 -> f32 kernel for some interleaved-batch products
    (e.g. ``'bqhd,bhqk->bkhd'`` fails at run time; ``'bhqk,bhqd->bhkd'`` runs fast).
    """
    return jnp.einsum(spec, a, b, preferred_element_type=jnp.float32)


def _mixed_einsum_fwd(spec, a, b):
    return mixed_einsum(spec, a, b), (a, b)


def _mixed_einsum_bwd(spec, res, g):
    a, b = res
    ins, out = spec.split("->")
    sa, sb = ins.split(",")
    g = g.astype(a.dtype)
    da = jnp.einsum(f"{out},{sb}->{sa}", g, b, preferred_element_type=jnp.float32)
    db = jnp.einsum(f"{out},{sa}->{sb}", g, a, preferred_element_type=jnp.float32)
    return da.astype(a.dtype), db.astype(b.dtype)


mixed_einsum.defvjp(_mixed_einsum_fwd, _mixed_einsum_bwd)


def contract(
    spec: str, a: jax.Array, b: jax.Array, out_dtype: Dtype | None = None, kernels: str = "cpu"
) -> jax.Array:
    """``einsum`` for the compute dtype: with ``kernels='cpu'``, :func:`mixed_einsum` for bf16
    operands, else plain ``jnp.einsum``.

    Float32 operands give exactly ``jnp.einsum``. The result is cast to ``out_dtype``
    (default: ``a``'s dtype), so bf16 attention logits can stay float32.
    """
    out_dtype = a.dtype if out_dtype is None else out_dtype
    if kernels == "cpu" and a.dtype == jnp.bfloat16 and b.dtype == jnp.bfloat16:
        return mixed_einsum(spec, a, b).astype(out_dtype)
    return jnp.einsum(spec, a, b).astype(out_dtype)


def dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """The ``dot_general`` our Dense layers use: :func:`contract` over the last input axis.

    Same signature as ``lax.dot_general``; anything but the dense pattern (contract the last
    axis of ``lhs`` with axis 0 of a 2-D ``rhs``, no batch axes) goes to ``lax.dot_general``.
    """
    dense = (((lhs.ndim - 1,), (0,)), ((), ()))
    if (
        rhs.ndim != 2
        or tuple(map(tuple, dimension_numbers[0])) != dense[0]
        or tuple(map(tuple, dimension_numbers[1])) != dense[1]
        or preferred_element_type is not None
    ):
        return jax.lax.dot_general(
            lhs,
            rhs,
            dimension_numbers,
            precision=precision,
            preferred_element_type=preferred_element_type,
        )
    y = contract("md,df->mf", lhs.reshape(-1, lhs.shape[-1]), rhs)
    return y.reshape(lhs.shape[:-1] + (rhs.shape[1],))


@jax.custom_vjp
def add_bias(y: jax.Array, bias: jax.Array) -> jax.Array:
    """``y + bias`` over the last axis, whose bias gradient is a matrix-vector product.

    Autodiff would take the bias gradient as a sum over every leading axis, which XLA:CPU
    rewrites into a slow reduce-window fused with its producer; here it is ``ones @ g``, a dot
    (float32 accumulation; bf16 gradients are widened first; the timings:
    docs/performance.md). The forward is exactly ``y + bias``.
    """
    return y + bias


def _add_bias_fwd(y, bias):
    return y + bias, bias


def _add_bias_bwd(bias, g):
    g2 = g.reshape(-1, g.shape[-1]).astype(jnp.float32)
    db = jnp.dot(jnp.ones((g2.shape[0],), jnp.float32), g2, preferred_element_type=jnp.float32)
    return g, db.astype(bias.dtype)


add_bias.defvjp(_add_bias_fwd, _add_bias_bwd)


class CpuDense(nn.Module):
    """``nn.Dense`` for the 'cpu' kernels: the same params (``kernel`` [in, F], ``bias`` [F],
    float32) and forward (inputs, kernel and bias cast to ``dtype``; ``x @ kernel + bias``), with
    the product in :func:`dense_dot_general` and the bias in :func:`add_bias`."""

    features: int
    use_bias: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", dense_init(), (x.shape[-1], self.features), jnp.float32)
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        y = dense_dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
            y = add_bias(y, bias.astype(self.dtype))
        return y


def Dense(
    features: int,
    dtype: Dtype = jnp.float32,
    name: str | None = None,
    use_bias: bool = True,
    kernels: str = "cpu",
) -> nn.Module:  # reads like the module it builds
    """A dense layer with BERT init (normal 0.02, zero bias), float32 params, a compute dtype.

    ``kernels='cpu'``: :class:`CpuDense` (products in :func:`dense_dot_general`, fast bf16 on
    CPU and unchanged in float32; bias gradients as dots); ``'accelerator'``: flax's
    ``nn.Dense``. Both have the params ``kernel`` and ``bias``.
    """
    if kernels == "cpu":
        return CpuDense(features, use_bias=use_bias, dtype=dtype, name=name)
    return nn.Dense(
        features,
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=dense_init(),
        name=name,
    )


def _fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser (a bijection with full avalanche) on uint32 arrays."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def keep_mask(key: jax.Array, shape: tuple[int, ...], keep_prob: float) -> jax.Array:
    """Dropout keep-mask ``[shape] bool``, True with probability ``keep_prob``, from ``key``.

    A counter-based hash: element ``i`` (row-major index) keeps when
    ``fmix32(fmix32(i * 0x9E3779B1 + s0) ^ s1) < keep_prob * 2**32``, where ``s0``/``s1``
    fold the key's words. XLA fuses this into a dozen integer ops per element, far cheaper on
    CPU than ``jax.random.bernoulli`` (threefry or RngBitGenerator), which costs a large share
    of a full-size training step (docs/performance.md; ``benchmarks/bench_model.py`` prints
    the comparison). Masks
    are a pure function of (key, shape): bit-identical on every backend and under any sharding
    (the counter is the global index), so resumed runs repeat them exactly. Statistical quality
    is ample for dropout (tests check rates, pair independence and key independence); it is not
    a general-purpose RNG.
    """
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"dropout over {n} elements; at most 2**32 - 1 per call")
    words = jax.random.key_data(key).reshape(-1).astype(jnp.uint32)
    s0 = functools.reduce(jnp.bitwise_xor, [words[i] for i in range(0, words.shape[0], 2)])
    s1 = functools.reduce(
        jnp.bitwise_xor, [words[i] for i in range(1, words.shape[0], 2)], jnp.uint32(0x27D4EB2F)
    )
    idx = jnp.zeros(shape, jnp.uint32)
    stride = 1
    for axis in range(len(shape) - 1, -1, -1):
        idx = idx + jax.lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride)
        stride *= shape[axis]
    h = _fmix32(_fmix32(idx * jnp.uint32(0x9E3779B1) + s0) ^ s1)
    threshold = min(int(round(keep_prob * 2.0**32)), 2**32 - 1)
    return h < jnp.uint32(threshold)


def dropout(x: jax.Array, rate: float, key: jax.Array, kernels: str = "cpu") -> jax.Array:
    """Inverted dropout of ``x`` (training only; callers decide): the keep-mask is
    :func:`keep_mask` with ``kernels='cpu'``, ``jax.random.bernoulli`` (as ``nn.Dropout``)
    with ``'accelerator'``."""
    if rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    if kernels == "cpu":
        keep = keep_mask(key, x.shape, 1.0 - rate)
    else:
        keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x * (1.0 / (1.0 - rate)), 0.0).astype(x.dtype)


class Dropout(nn.Module):
    """``nn.Dropout`` with the kernel set's mask (:func:`dropout`); 'dropout' RNG."""

    rate: float
    kernels: str = "cpu"

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        if deterministic or self.rate <= 0.0:
            return x
        return dropout(x, self.rate, self.make_rng("dropout"), self.kernels)


def layer_norm(eps: float, dtype: Dtype, name: str) -> nn.LayerNorm:
    """A LayerNorm with float32 params and statistics."""
    return nn.LayerNorm(epsilon=eps, dtype=dtype, param_dtype=jnp.float32, name=name)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    bias: jax.Array | None,
    num_heads: int,
    dropout_rate: float,
    deterministic: bool,
    module: nn.Module,
    kernels: str = "cpu",
) -> jax.Array:
    """Scaled dot-product attention over projected q [B, Lq, D], k/v [B, Lk, D] -> [B, Lq, D].

    ``bias`` (float32, broadcastable to [B, H, Lq, Lk]) is added to the logits before the
    softmax, which runs in float32. Dropout on the probabilities (as BERT) uses ``module``'s
    'dropout' RNG stream. With ``kernels='accelerator'`` and no probability dropout this is
    ``jax.nn.dot_product_attention`` (the backend picks the implementation: XLA or cuDNN);
    that API has no dropout, so training with attention dropout takes the explicit path below.
    """
    b, lq, d = q.shape
    lk = k.shape[1]
    dh = d // num_heads
    drop = dropout_rate > 0.0 and not deterministic
    if kernels == "accelerator" and not drop:
        q4 = q.reshape(b, lq, num_heads, dh)  # [B, L, H, dh], the API's layout
        k4 = k.reshape(b, lk, num_heads, dh)
        v4 = v.reshape(b, lk, num_heads, dh)
        if bias is not None:  # the API wants a rank-4 bias in the operands' dtype
            bias = jnp.broadcast_to(bias, (bias.shape[0], bias.shape[1], lq, lk))
            bias = bias.astype(q.dtype)
        out = jax.nn.dot_product_attention(q4, k4, v4, bias=bias)
        return out.reshape(b, lq, d)
    # heads-major [B, H, L, dh]: batch axes leading in every product, forward and backward
    # (XLA:CPU lacks a bf16 x bf16 -> f32 kernel for some interleaved-batch products)
    q = q.reshape(b, lq, num_heads, dh).transpose(0, 2, 1, 3)
    k = k.reshape(b, lk, num_heads, dh).transpose(0, 2, 1, 3)
    v = v.reshape(b, lk, num_heads, dh).transpose(0, 2, 1, 3)
    logits = contract("bhqd,bhkd->bhqk", q, k, jnp.float32, kernels)
    logits = logits * (1.0 / math.sqrt(dh))  # [B, H, Lq, Lk]
    if bias is not None:
        logits = logits + bias
    probs = jax.nn.softmax(logits, axis=-1)
    if drop:
        probs = dropout(probs, dropout_rate, module.make_rng("dropout"), kernels)
    out = contract("bhqk,bhkd->bhqd", probs.astype(v.dtype), v, None, kernels)
    return out.transpose(0, 2, 1, 3).reshape(b, lq, d)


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
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        ctx: jax.Array | None = None,
        bias: jax.Array | None = None,
        deterministic: bool = True,
    ) -> jax.Array:
        ctx = x if ctx is None else ctx
        q = Dense(self.hidden, self.dtype, name="query", kernels=self.kernels)(x)
        k = Dense(self.hidden, self.dtype, name="key", kernels=self.kernels)(ctx)
        v = Dense(self.hidden, self.dtype, name="value", kernels=self.kernels)(ctx)
        h = attention(
            q, k, v, bias, self.num_heads, self.attention_dropout, deterministic, self, self.kernels
        )
        h = Dense(self.hidden, self.dtype, name="out", kernels=self.kernels)(h)
        h = Dropout(self.dropout, self.kernels)(h, deterministic=deterministic)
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
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        h = gelu(Dense(self.intermediate, self.dtype, name="inter", kernels=self.kernels)(x))
        h = Dense(self.hidden, self.dtype, name="out", kernels=self.kernels)(h)
        h = Dropout(self.dropout, self.kernels)(h, deterministic=deterministic)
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
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool = True) -> jax.Array:
        x = AttentionBlock(
            self.hidden,
            self.num_heads,
            self.dropout,
            self.attention_dropout,
            self.eps,
            self.dtype,
            self.kernels,
            name="attn",
        )(x, None, bias, deterministic)
        return FFNBlock(
            self.hidden,
            self.intermediate,
            self.dropout,
            self.eps,
            self.dtype,
            self.kernels,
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
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool = True) -> jax.Array:
        h = layer_norm(self.ln_eps, self.dtype, "ln1")(x)
        q = Dense(self.hidden, self.dtype, name="query", kernels=self.kernels)(h)
        k = Dense(self.hidden, self.dtype, name="key", kernels=self.kernels)(h)
        v = Dense(self.hidden, self.dtype, name="value", kernels=self.kernels)(h)
        # torch's nn.MultiheadAttention applies its dropout to the attention probabilities
        h = attention(
            q, k, v, bias, self.num_heads, self.dropout, deterministic, self, self.kernels
        )
        h = Dense(self.hidden, self.dtype, name="out", kernels=self.kernels)(h)
        x = x + Dropout(self.dropout, self.kernels)(h, deterministic=deterministic)
        h = layer_norm(self.ln_eps, self.dtype, "ln2")(x)
        h = gelu(Dense(self.intermediate, self.dtype, name="inter", kernels=self.kernels)(h))
        h = Dropout(self.dropout, self.kernels)(h, deterministic=deterministic)
        h = Dense(self.hidden, self.dtype, name="ffn_out", kernels=self.kernels)(h)
        return x + Dropout(self.dropout, self.kernels)(h, deterministic=deterministic)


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
    kernels: str = "cpu"  # see the module doc

    def setup(self):
        att = dict(
            hidden=self.hidden,
            num_heads=self.num_heads,
            dropout=self.dropout,
            attention_dropout=self.attention_dropout,
            eps=self.eps,
            dtype=self.dtype,
            kernels=self.kernels,
        )
        ffn = dict(
            hidden=self.hidden,
            intermediate=self.intermediate,
            dropout=self.dropout,
            eps=self.eps,
            dtype=self.dtype,
            kernels=self.kernels,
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
            kernels=enc.kernels,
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
    """The reference's prediction FFN: Dense(D) -> ReLU -> LN -> Dense(out).

    Params: ``dense``, ``ln``, ``out``.
    """

    hidden: int
    out_features: int = 1
    dtype: Dtype = jnp.float32
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(Dense(self.hidden, self.dtype, name="dense", kernels=self.kernels)(x))
        h = layer_norm(1e-12, self.dtype, "ln")(h)
        return Dense(self.out_features, self.dtype, name="out", kernels=self.kernels)(h).astype(
            jnp.float32
        )


class EmbedLN(nn.Module):
    """Dense projection followed by LayerNorm (the reference's ``Sequential(Linear, LN)``).

    Params: ``dense``, ``ln``.
    """

    hidden: int
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    kernels: str = "cpu"  # see the module doc

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return layer_norm(self.eps, self.dtype, "ln")(
            Dense(self.hidden, self.dtype, name="dense", kernels=self.kernels)(x)
        )


def maybe_remat(cls, remat: bool, deterministic_argnum: int, methods=None):
    """``nn.remat(cls)`` when ``remat`` (else ``cls``), with the ``deterministic`` flag static.

    ``deterministic_argnum`` is the flag's position in the call signature, ``self`` being 0.
    """
    if not remat:
        return cls
    return nn.remat(cls, static_argnums=(deterministic_argnum,), methods=methods)
