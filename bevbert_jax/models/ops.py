"""The model's compute ops, one namespace every layer calls: dense layers, products, dropout,
attention.

Two kernel sets compute the same functions. ``accelerator`` is plain XLA: ``nn.Dense``,
``jnp.einsum``, ``jax.random.bernoulli`` dropout and ``jax.nn.dot_product_attention`` (XLA or
cuDNN picks the kernel) wherever no attention-probability dropout is applied. ``cpu`` is the
XLA:CPU variants of :mod:`bevbert_jax.models.cpu_ops` (bf16 products accumulated in float32,
bias gradients as dots, the counter-hash dropout mask). With dropout off both give the same
outputs and gradients up to float rounding; dropout masks differ.

The set is chosen once per process: by ``jax.default_backend()`` (``cpu`` on the CPU backend,
``accelerator`` on GPUs and TPUs) unless the run's start :func:`select` s another
(``model.kernels``); :func:`using` scopes a choice (tests, benchmarks). It is read when a
function is traced, so a jitted function keeps the set it was traced under.
"""

from __future__ import annotations

import contextlib
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models import cpu_ops
from bevbert_jax.models.init import Dtype, dense_init

KERNELS = ("cpu", "accelerator")  # model.kernels also takes 'auto' (registry.KERNELS)
_chosen: str | None = None  # None: by the backend, when first asked


def resolve(kernels: str, backend: str | None = None) -> str:
    """``model.kernels`` -> one of :data:`KERNELS`: ``'auto'`` is ``'cpu'`` on the CPU backend
    (``jax.default_backend()`` unless ``backend`` is given) and ``'accelerator'`` elsewhere."""
    if kernels == "auto":
        return "cpu" if (backend or jax.default_backend()) == "cpu" else "accelerator"
    if kernels not in KERNELS:
        raise ValueError(f"model.kernels={kernels!r}; use one of auto, {', '.join(KERNELS)}")
    return kernels


def active() -> str:
    """The kernel set the ops use now."""
    return _chosen if _chosen is not None else resolve("auto")


def select(kernels: str) -> None:
    """Chooses the kernel set for the rest of the process (a run's start: ``model.kernels``)."""
    global _chosen
    _chosen = resolve(str(kernels))


@contextlib.contextmanager
def using(kernels: str):
    """The kernel set ``kernels`` inside the block (functions traced there keep it)."""
    global _chosen
    before, _chosen = _chosen, resolve(str(kernels))
    try:
        yield
    finally:
        _chosen = before


def dense(
    features: int, dtype: Dtype = jnp.float32, name: str | None = None, use_bias: bool = True
) -> nn.Module:
    """A dense layer with BERT init (normal 0.02, zero bias), float32 params ``kernel`` and
    ``bias``, a compute dtype: :class:`~bevbert_jax.models.cpu_ops.CpuDense` or ``nn.Dense``."""
    if active() == "cpu":
        return cpu_ops.CpuDense(features, use_bias=use_bias, dtype=dtype, name=name)
    return nn.Dense(
        features,
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=dense_init(),
        name=name,
    )


def contract(spec: str, a: jax.Array, b: jax.Array, out_dtype: Dtype | None = None) -> jax.Array:
    """``einsum`` in the compute dtype, cast to ``out_dtype`` (default: ``a``'s), so bf16
    attention logits can stay float32."""
    if active() == "cpu":
        return cpu_ops.contract(spec, a, b, out_dtype)
    out_dtype = a.dtype if out_dtype is None else out_dtype
    return jnp.einsum(spec, a, b).astype(out_dtype)


def dropout(x: jax.Array, rate: float, key: jax.Array) -> jax.Array:
    """Inverted dropout of ``x`` (training only; callers decide)."""
    if rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    if active() == "cpu":
        keep = cpu_ops.keep_mask(key, x.shape, 1.0 - rate)
    else:
        keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x * (1.0 / (1.0 - rate)), 0.0).astype(x.dtype)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    bias: jax.Array | None,
    num_heads: int,
    dropout_rate: float,
    deterministic: bool,
    module: nn.Module | None,
    fused: bool | None = None,
) -> jax.Array:
    """Scaled dot-product attention over projected q [B, Lq, D], k/v [B, Lk, D] -> [B, Lq, D].

    ``bias`` (float32, broadcastable to [B, H, Lq, Lk]) is added to the logits before the
    softmax, which runs in float32. Dropout on the probabilities (as BERT) uses ``module``'s
    'dropout' RNG stream. ``fused`` (default: the accelerator set) without probability dropout
    is ``jax.nn.dot_product_attention``; that API has no dropout, so training with attention
    dropout takes the explicit path.
    """
    b, lq, d = q.shape
    lk = k.shape[1]
    dh = d // num_heads
    drop = dropout_rate > 0.0 and not deterministic
    fused = active() == "accelerator" if fused is None else fused
    if fused and not drop:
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
    logits = contract("bhqd,bhkd->bhqk", q, k, jnp.float32)
    logits = logits * (1.0 / math.sqrt(dh))  # [B, H, Lq, Lk]
    if bias is not None:
        logits = logits + bias
    probs = jax.nn.softmax(logits, axis=-1)
    if drop:
        probs = dropout(probs, dropout_rate, module.make_rng("dropout"))
    out = contract("bhqk,bhkd->bhqd", probs.astype(v.dtype), v, None)
    return out.transpose(0, 2, 1, 3).reshape(b, lq, d)
