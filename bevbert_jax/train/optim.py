"""Both stages' optimiser in optax: the reference's clipped AdamW on a warm-up/decay schedule.

As the authors' ``pretrain_src`` (UNITER/DUET lineage): AdamW with betas (``optim.b1``,
``optim.b2``) = (0.9, 0.98), ``optim.eps`` = 1e-6, decoupled weight decay ``optim.weight_decay``
= 0.01 on every parameter except biases and LayerNorm parameters (their ``no_decay = ['bias',
'LayerNorm.bias', 'LayerNorm.weight']``; ours are ``.../bias`` and ``.../<ln>/scale``, see
:data:`NO_DECAY`), the gradient clipped to global norm ``optim.grad_clip`` = 5.0 first, and the
learning rate ``optim.lr * f(k + 1)`` at update ``k`` (0-based) with the BERT schedule
``f(s) = s / W`` for ``s < W`` and ``max(0, (T - s) / (T - W))`` after (``W`` =
``schedule.warmup_steps``, ``T`` = ``schedule.total_steps``): the reference increments its
``global_step`` before reading the schedule, so its first update already has ``lr / W`` and
its last (``k = T - 1``) has ``lr / (T - W)``. ``schedule.decay='cosine'`` replaces the decay by
``0.5 (1 + cos(pi (s - W) / (T - W)))`` as the reference's ``warmup_cosine``.

Two differences from the reference's (Hugging Face style) AdamW, both second order: it adds
``eps`` to ``sqrt(v)`` before the bias correction (optax after; with eps 1e-6 the difference is
below 1e-5 of a step), and it applies the decay to the already updated parameter (a relative
``lr * weight_decay`` of the Adam step, ~5e-7). The reference floors the rate at 1e-8 where
the schedule reaches 0; we do not (the last update is the only one affected).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

# no weight decay: every bias, and the scale of every LayerNorm (models/layers.layer_norm names
# them ln, ln1, ln2, final_ln, ...).
NO_DECAY = r"(?:.*/)?bias|(?:.*/)?(?:\w+_)?ln\d*/scale"


def _path(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path)


def decay_mask(params):
    """``True`` for every parameter that gets weight decay (not :data:`NO_DECAY`)."""
    return jax.tree_util.tree_map_with_path(
        lambda p, _: re.fullmatch(NO_DECAY, _path(p)) is None, params
    )


@dataclasses.dataclass(frozen=True)
class OptimSpec:
    """What the optimiser and its schedule read (the ``optim`` and ``schedule`` groups), built
    once where a stage starts (:meth:`from_config`); the defaults are the reference's."""

    lr: float
    total_steps: int
    warmup_steps: int = 0
    decay: str = "linear"  # linear | cosine | constant
    b1: float = 0.9
    b2: float = 0.98
    eps: float = 1e-6
    weight_decay: float = 0.01
    grad_clip: float = 5.0  # global norm; <= 0: no clipping
    name: str = "adamw"

    def __post_init__(self):
        if self.decay not in ("linear", "cosine", "constant"):
            raise ValueError(f"schedule.decay={self.decay!r}; use linear, cosine or constant")
        if self.name != "adamw":
            raise ValueError(
                f"optim.name={self.name!r}; only adamw (the reference's) is implemented"
            )

    @classmethod
    def from_config(cls, cfg) -> OptimSpec:
        o, s = cfg.optim, cfg.schedule
        return cls(
            lr=float(o.lr),
            total_steps=int(s.total_steps),
            warmup_steps=int(s.warmup_steps),
            decay=str(s.decay),
            b1=float(o.b1),
            b2=float(o.b2),
            eps=float(o.eps),
            weight_decay=float(o.weight_decay),
            grad_clip=float(o.grad_clip),
            name=str(o.name),
        )


def lr_schedule(spec: OptimSpec) -> Callable[[jax.Array], jax.Array]:
    """The learning rate of update ``k`` (0-based, = the train state's step before it)."""
    lr, warmup, total, kind = spec.lr, spec.warmup_steps, spec.total_steps, spec.decay

    def schedule(k):
        s = jnp.asarray(k, jnp.float32) + 1.0  # the reference's global_step
        frac = jnp.clip((s - warmup) / max(total - warmup, 1), 0.0, 1.0)
        if kind == "constant":  # the reference's fine-tuning: AdamW at a fixed rate
            after = jnp.ones_like(frac)
        elif kind == "linear":
            after = 1.0 - frac
        else:
            after = 0.5 * (1.0 + jnp.cos(math.pi * frac))
        return lr * jnp.where(s < warmup, s / max(warmup, 1), after)

    return schedule


def make_optimizer(spec: OptimSpec) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW with the decay mask, on :func:`lr_schedule`."""
    parts = []
    if spec.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(spec.grad_clip))
    parts.append(
        optax.adamw(
            lr_schedule(spec),
            b1=spec.b1,
            b2=spec.b2,
            eps=spec.eps,
            weight_decay=spec.weight_decay,
            mask=decay_mask,
        )
    )
    return optax.chain(*parts)
