"""The XLA:CPU variants of the model's ops (:mod:`bevbert_jax.models.ops` uses them where the
run chose the ``cpu`` kernel set): bfloat16 products that accumulate in float32 in both passes
(:func:`mixed_einsum`), bias gradients as dots (:func:`add_bias`), a dense layer built from
them (:class:`CpuDense`, ``nn.Dense``'s parameters) and a counter-hash dropout mask
(:func:`keep_mask`). Each computes what the plain XLA op computes; the timings that made them
worth it are in docs/performance.md.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models.init import Dtype, dense_init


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


def contract(spec: str, a: jax.Array, b: jax.Array, out_dtype: Dtype | None = None) -> jax.Array:
    """``einsum`` in the compute dtype: :func:`mixed_einsum` for bf16 operands, else plain
    ``jnp.einsum`` (float32 operands give exactly it), cast to ``out_dtype`` (default ``a``'s)."""
    out_dtype = a.dtype if out_dtype is None else out_dtype
    if a.dtype == jnp.bfloat16 and b.dtype == jnp.bfloat16:
        return mixed_einsum(spec, a, b).astype(out_dtype)
    return jnp.einsum(spec, a, b).astype(out_dtype)


def dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """The ``dot_general`` of :class:`CpuDense`: :func:`contract` over the last input axis.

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
    """``nn.Dense`` for the cpu kernel set: the same params (``kernel`` [in, F], ``bias`` [F],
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
