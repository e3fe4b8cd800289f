"""Packing rows of a [E, T] grid (episodes or samples by step) so that only the rows that need
the model are computed, chunk by chunk.

:func:`pack_rows` orders the rows of each data shard with the wanted rows first and cuts them
into T chunks of E rows; :func:`packed` / :func:`unpacked` move a per-(row, step) field into
and out of that order, shard by shard (the gathers stay local to each device), and
:func:`if_active` skips a chunk without a wanted row (``lax.cond``). Used by the fine-tuning
replay (labelled steps) and the model's panorama encoding (observed panoramas).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pack_rows(labelled, groups: int = 1) -> dict[str, jax.Array]:
    """The packed row order: the (episode, step) rows of each of ``groups`` shards of the
    episodes, the wanted (``labelled``) rows first (each shard's rows in (episode, step) order
    otherwise).

    Args:
      labelled: bool [E, T] the rows that need the model, E a multiple of ``groups``.
      groups: shards of the episodes (contiguous, E / groups episodes each).

    Returns:
      ``e``, ``t`` int32 [T, E]: chunk c's row j replays step ``t[c, j]`` of episode
      ``e[c, j]`` (of the same shard as row j); ``active`` bool [T]: the chunk holds a labelled
      row. Chunk c holds the shards' packed rows c * (E / groups) ... (c + 1) * (E / groups) - 1.
    """
    e, t = labelled.shape
    el = e // groups
    flat = labelled.reshape(groups, el * t)
    order = jnp.argsort(~flat, axis=1, stable=True)  # [G, El * T]
    lab = jnp.take_along_axis(flat, order, axis=1)
    src_e = (order // t + (jnp.arange(groups) * el)[:, None]).astype(jnp.int32)
    src_t = (order % t).astype(jnp.int32)
    chunked = lambda a: _chunk_major(a, t)
    return dict(e=chunked(src_e), t=chunked(src_t), active=chunked(lab).any(axis=1))


def _chunk_major(a, t: int):
    """[G, T * El, ...] (each shard's packed rows) -> [T, G * El, ...] (chunks of rows)."""
    g, r = a.shape[:2]
    a = a.reshape((g, t, r // t) + a.shape[2:])
    a = jnp.moveaxis(a, 1, 0)
    return a.reshape((t, r // t * g) + a.shape[3:])


def _by_shard(a, groups: int):
    return a.reshape((groups, a.shape[0] // groups) + a.shape[1:])


def take_rows(a, src, groups: int, steps=None):
    """Each row's episode ``a[src[j]]`` (``a`` [E, ...], ``src`` [E] global indices into the
    row's own shard), or with ``steps`` [E, K] its steps ``a[src[j], steps[j]]`` [E, K, ...]:
    gathered shard by shard (a batched gather over the data axis, local to each device)."""
    ag = _by_shard(a, groups)
    base = (jnp.arange(groups, dtype=src.dtype) * ag.shape[1])[:, None]
    ig = _by_shard(src, groups) - base
    if steps is None:
        out = jax.vmap(lambda x, i: x[i])(ag, ig)
    else:
        out = jax.vmap(lambda x, i, k: x[i[:, None], k])(ag, ig, _by_shard(steps, groups))
    return out.reshape((a.shape[0],) + out.shape[2:])


def packed(a, rows: dict, groups: int):
    """Per-(episode, step) field ``a`` [E, T, ...] in the packed row order [T, E, ...]."""
    t = a.shape[1]
    ag = _by_shard(a, groups)
    el = ag.shape[1]
    # rows["e"] / ["t"] are chunk-major [T, E]; back to each shard's packed order [G, T * El]
    shard = lambda r: jnp.moveaxis(r.reshape(t, groups, el), 1, 0).reshape(groups, t * el)
    base = (jnp.arange(groups, dtype=jnp.int32) * el)[:, None]
    out = jax.vmap(lambda x, i, j: x[i, j])(ag, shard(rows["e"]) - base, shard(rows["t"]))
    return _chunk_major(out, t)


def unpacked(a, rows: dict, groups: int):
    """The inverse of :func:`packed`: rows [T, E, ...] in the packed order -> [E, T, ...] by
    (episode, step), scattered shard by shard."""
    t, e = a.shape[:2]
    el = e // groups
    ag = jnp.moveaxis(a.reshape((t, groups, el) + a.shape[2:]), 1, 0)  # [G, T, El, ...]
    base = (jnp.arange(groups, dtype=jnp.int32) * el)[:, None, None]
    src_e = jnp.moveaxis(rows["e"].reshape(t, groups, el), 1, 0) - base
    src_t = jnp.moveaxis(rows["t"].reshape(t, groups, el), 1, 0)

    def one(x, i, j):
        return jnp.zeros((el, t) + x.shape[2:], x.dtype).at[i, j].set(x)

    out = jax.vmap(one)(ag, src_e, src_t)  # [G, El, T, ...]
    return out.reshape((e, t) + a.shape[2:])


def if_active(active, run):
    """``run()`` where ``active``, else zeros of its shapes (``lax.cond``: a chunk without a
    labelled row costs no model time)."""
    shapes = jax.eval_shape(run)
    skip = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return jax.lax.cond(active, run, skip)
