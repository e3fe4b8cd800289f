"""The metric map on device: the jax.numpy twin of :mod:`bevbert_jax.maps.metric` (online path).

Static shapes, node masks instead of variable node lists, no value checks (a jitted function
cannot raise: bad points are dropped). Tests prove it agrees with its numpy original.
:func:`build_metric_maps_jax` is the batched, jitted entry point of the online fine-tuning path.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from bevbert_jax import geometry
from bevbert_jax.world.classes import NUM_CLASSES

# float32 elements per scatter step on CPU, over the whole batch (~2.4 MB): XLA's CPU scatter
# reads its update rows slowly from DRAM, so the features are streamed through cache chunk by
# chunk instead (measurements: docs/performance.md). Other backends do one scatter.
_CPU_CHUNK_FLOATS = 600_000


def lift_jax(depth, view_headings, positions):
    """jax twin of :func:`bevbert_jax.maps.metric.lift` (float32): world points [K, V, G, G, 3]."""
    depth = jnp.asarray(depth, jnp.float32)  # [K, V, G, G]
    rays = jnp.asarray(geometry.grid_rays(depth.shape[-1]), jnp.float32)  # [G, G, 3]
    h = jnp.asarray(view_headings, jnp.float32)[..., None, None]  # [K, V, 1, 1]
    x = depth * rays[..., 0]  # camera right
    y = depth * rays[..., 1]  # camera down
    z = depth  # camera forward (planar depth)
    sin, cos = jnp.sin(h), jnp.cos(h)
    # Elevation 0: right = (cos h, -sin h, 0), down = (0, 0, -1), forward = (sin h, cos h, 0).
    world = jnp.stack([x * cos + z * sin, z * cos - x * sin, -y], axis=-1)
    return world + jnp.asarray(positions, jnp.float32)[:, None, None, None, :]


def _cells_jax(points, agent_heading, map_scale, cell_size, height_threshold, valid):
    """Flat cells of agent-relative points [..., 3] (S * S = dropped)."""
    s = map_scale
    c = s // 2
    sin, cos = jnp.sin(agent_heading), jnp.cos(agent_heading)
    fwd = points[..., 0] * sin + points[..., 1] * cos
    right = points[..., 0] * cos - points[..., 1] * sin
    fr = jnp.floor(fwd / cell_size + 0.5)
    fc = jnp.floor(right / cell_size + 0.5)
    ok = valid & (points[..., 2] <= height_threshold) & (jnp.abs(fr) <= c) & (jnp.abs(fc) <= c)
    row = c - jnp.where(ok, fr, 0.0).astype(jnp.int32)
    col = c + jnp.where(ok, fc, 0.0).astype(jnp.int32)
    return jnp.where(ok, row * s + col, s * s)


def _sum_rows(feats, ids, num_segments: int):
    """float32 segment sums per map: rows [B, N, D] by ``ids`` [B, N] in ``[0, num_segments)``.

    The batch axis is never sliced, so a batch sharded over devices stays local to each device.
    """
    b, n, d = feats.shape

    def scatter(acc, rows, idx):  # [B, M, D] += rows [B, T, D] at idx [B, T]
        return jax.vmap(
            lambda a, r, i: a.at[i].add(r.astype(jnp.float32), mode="promise_in_bounds")
        )(acc, rows, idx)

    def one_scatter(feats, ids):
        return scatter(jnp.zeros((b, num_segments, d), jnp.float32), feats, ids)

    def chunked(feats, ids):
        t = max(32, _CPU_CHUNK_FLOATS // (d * b))
        steps = n // t

        def body(i, acc):
            return scatter(
                acc,
                jax.lax.dynamic_slice_in_dim(feats, i * t, t, axis=1),
                jax.lax.dynamic_slice_in_dim(ids, i * t, t, axis=1),
            )

        acc = jnp.zeros((b, num_segments, d), jnp.float32)
        if steps:
            acc = jax.lax.fori_loop(0, steps, body, acc)
        if steps * t < n:
            acc = scatter(acc, feats[:, steps * t :], ids[:, steps * t :])
        return acc

    return jax.lax.platform_dependent(feats, ids, cpu=chunked, default=one_scatter)


def _maps_jax(
    grid_feats,
    depth,
    view_headings,
    positions,
    agent_position,
    agent_heading,
    node_mask,
    semantics,
    map_scale,
    cell_size,
    height_threshold,
):
    """Batched core: leading axis B on every input; one scatter for the whole batch."""
    s = map_scale
    m = s * s
    b, k, v, g = grid_feats.shape[:4]
    d = grid_feats.shape[-1]
    p = k * v * g * g
    depth = jnp.asarray(depth, jnp.float32)  # [B, K, V, G, G]
    valid = jnp.asarray(node_mask, bool)[:, :, None, None, None] & (depth > 0) & jnp.isfinite(depth)

    def cells_one(depth, valid, headings, positions, agent_position, agent_heading):
        rel = jnp.asarray(positions, jnp.float32) - jnp.asarray(
            agent_position, jnp.float32
        )  # relative: float32 precision
        points = lift_jax(jnp.where(valid, depth, 0.0), headings, rel)  # [K, V, G, G, 3]
        ok = valid & jnp.isfinite(points).all(axis=-1)
        return _cells_jax(
            points, jnp.asarray(agent_heading, jnp.float32), s, cell_size, height_threshold, ok
        ).reshape(p)

    cells = jax.vmap(cells_one)(
        depth, valid, view_headings, positions, agent_position, agent_heading
    )  # [B, P] in [0, m]
    sums = _sum_rows(jnp.asarray(grid_feats).reshape(b, p, d), cells, m + 1)[:, :m]
    counts = jax.vmap(
        lambda c: jnp.zeros((m + 1,), jnp.int32).at[c].add(1, mode="promise_in_bounds")
    )(cells)[:, :m]
    means = sums / jnp.maximum(counts, 1).astype(jnp.float32)[..., None]
    out = (means.reshape(b, s, s, d), counts.reshape(b, s, s))
    if semantics is not None:
        cls = jnp.asarray(semantics).reshape(b, p).astype(jnp.int32)
        ok = (cells < m) & (cls >= 1) & (cls <= NUM_CLASSES)
        bins = jnp.where(ok, cells * NUM_CLASSES + cls - 1, m * NUM_CLASSES)  # [B, P]
        labels = jax.vmap(
            lambda i: (
                jnp.zeros((m * NUM_CLASSES + 1,), bool).at[i].set(True, mode="promise_in_bounds")
            )
        )(bins)
        out += (labels[:, :-1].reshape(b, s, s, NUM_CLASSES),)
    return out


@functools.partial(jax.jit, static_argnames=("map_scale", "cell_size", "height_threshold"))
def build_metric_maps_jax(
    grid_feats,
    depth,
    view_headings,
    positions,
    agent_position,
    agent_heading,
    node_mask,
    *,
    map_scale: int = 21,
    cell_size: float = 0.5,
    height_threshold: float = 0.5,
    semantics=None,
):
    """jax twin of :func:`~bevbert_jax.maps.metric.build_metric_map`, jitted, over a leading
    batch axis B (one scatter for the whole batch).

    Args:
      grid_feats: [B, K, 12, G, G, D]; depth [B, K, 12, G, G]; view_headings [B, K, 12];
        positions [B, K, 3]; agent_position [B, 3]; agent_heading [B]; node_mask bool [B, K];
        semantics optional int [B, K, 12, G, G]. K = max_kappa_nodes (static).

    Returns:
      ``(features f32 [B, S, S, D], counts int32 [B, S, S])`` (+ ``labels bool [B, S, S, 40]``).
    """
    return _maps_jax(
        grid_feats,
        depth,
        view_headings,
        positions,
        agent_position,
        agent_heading,
        node_mask,
        semantics,
        map_scale,
        cell_size,
        height_threshold,
    )
