"""The egocentric metric map of BEVBert (paper Sec. 3.1 "Metric Mapping"): one lift-splat, in JAX.

A metric map is an ``S x S`` grid of ``cell_size`` metre cells around the agent (``S`` odd, the
agent in the centre cell), forward "up" (smaller row) and right a larger column, as fixed in
``bevbert_jax.geometry``. Each cell holds the mean of the grid features that project into it.

Pipeline (:func:`build_metric_maps`, jitted, over a leading batch axis):

1. **lift** -- planar depth ``[K, 12, G, G]`` of the 12 horizon views of ``K`` nodes, the camera
   rays of ``geometry.grid_rays`` and the pose (node position = camera position, view heading,
   elevation 0) give a point for every grid cell, relative to the agent ``[K, 12, G, G, 3]``.
2. **splat** (:func:`splat`; jitted alone: :func:`point_cells`) -- points -> egocentric cell
   index (nearest cell centre, as ``geometry.cell_of``). A point is dropped (sent to the "dump"
   bin ``S * S``) when its depth is zero or non-finite, its node is masked, it lies more than
   ``height_threshold`` metres above the *agent's* camera, or it falls outside the map.
3. **average** -- features of the points in a cell are averaged (float32 accumulation whatever
   the input dtype); empty cells are zero and have count 0.
4. **semantics** (optional) -- the same splat of a ``[K, 12, G, G]`` mpcat40 class map gives
   multi-hot MSI labels ``[S, S, 40]``: class ``c`` in 1..40 sets label ``c - 1``; 0 (void) and
   41 (unlabeled) set none.

View headings are absolute (radians, Matterport convention); for a panorama they are
``geometry.view_heading(12..23)`` plus the panorama's base heading, if any.

Where it runs
  * online, in the fine-tuning policy's jitted step: :func:`build_metric_maps` in float32 on the
    buffered observations (node masks instead of variable node lists);
  * offline, in build-maps: :func:`point_cells` jitted over a record's node batch (its
    ``max_kappa_nodes`` slots, padded with a node mask) under ``jax.enable_x64``, so records hold
    float64 cells; the builder averages the kept features on the host with
    :func:`mean_by_cell`, as the loader does for records without the map;
  * one map from host arrays: :func:`build_metric_map` (checks, then a batch of one).

Jitted code cannot raise, so the checks run on the host where observations enter: the offline
builder and the fine-tuning environment both call :func:`check_observation` on every viewpoint
they read (the same one-line ``DataError``), and :func:`build_metric_map` checks its inputs with
:func:`check_inputs`. Bad points that reach the jitted code anyway are dropped.

Host helpers (numpy):

* kappa-order integration: :func:`kappa_nodes` (the node subset within ``kappa`` hops of the
  current node on the topo map, current node first) and :func:`kappa_node_mask` (the
  static-shape variant: ``max_kappa_nodes`` indices + mask).
* local action space: :func:`node_cells` / :func:`node_cell_index` (node positions -> cells,
  clamped per axis to the map border; several nodes may share a cell). The flat cell index is
  ``row * S + col``; the agent's (stop) cell is :func:`centre_index` ``= (S * S) // 2`` (220 at
  ``S = 21``), so ``features.reshape(S * S, D)`` is in flat-index order.
* :func:`navigability` ``[S, S]``: 1 for the centre cell and the cells of current candidates.
* :func:`mean_by_cell` and :func:`semantic_labels`: a map from stored point cells.

The polar cell embedding is :func:`bevbert_jax.geometry.polar_cell_features`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse

from bevbert_jax import geometry
from bevbert_jax.errors import DataError
from bevbert_jax.geometry import centre_index, flat_index
from bevbert_jax.world.classes import NUM_CLASSES, UNLABELED

NUM_MAP_VIEWS = geometry.NUM_HEADINGS  # the 12 horizon views
# float32 elements per scatter step on CPU, over the whole batch (~2.4 MB): XLA's CPU scatter
# reads its update rows slowly from DRAM, so the features are streamed through cache chunk by
# chunk instead (measurements: docs/performance.md). Other backends do one scatter.
_CPU_CHUNK_FLOATS = 600_000


@dataclasses.dataclass(frozen=True)
class MapGeometry:
    """What the metric map of one config reads (the ``maps`` group's geometry), built once
    where a stage starts (:meth:`from_config`)."""

    map_scale: int = 21  # cells per side S (odd)
    cell_size: float = 0.5  # metres per cell
    height_threshold: float = 0.5  # metres above the agent's camera beyond which points drop
    kappa: int = 1  # integration order: nodes within kappa hops of the current one
    max_kappa_nodes: int = 6  # the node slots of one map (static)

    def __post_init__(self):
        check_map_params(self.map_scale, self.cell_size, self.height_threshold)

    @classmethod
    def from_config(cls, cfg) -> MapGeometry:
        m = cfg.maps
        return cls(
            map_scale=int(m.map_scale),
            cell_size=float(m.cell_size),
            height_threshold=float(m.height_threshold),
            kappa=int(m.kappa),
            max_kappa_nodes=int(m.max_kappa_nodes),
        )

    def splat_kwargs(self) -> dict:
        """The static arguments of :func:`point_cells` and :func:`build_metric_maps`."""
        return dict(
            map_scale=self.map_scale,
            cell_size=self.cell_size,
            height_threshold=self.height_threshold,
        )


# ---- host-side checks -------------------------------------------------------------------------


def check_map_params(map_scale: int, cell_size: float, height_threshold: float = 0.5) -> None:
    """Raises ``ValueError`` unless ``map_scale`` is a positive odd int and the sizes are sane."""
    if (
        isinstance(map_scale, bool)
        or not isinstance(map_scale, (int, np.integer))
        or map_scale < 1
        or map_scale % 2 == 0
    ):
        raise ValueError(
            f"map_scale must be a positive odd integer (the agent sits in the "
            f"centre cell), got {map_scale!r}"
        )
    if not (math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be a positive number of metres, got {cell_size!r}")
    if not math.isfinite(height_threshold):
        raise ValueError(f"height_threshold must be finite, got {height_threshold!r}")


def _prefix(where: str | None) -> str:
    return f"{where}: " if where else ""


def check_depth(depth, where: str | None = None, *, node_mask=None) -> None:
    """Raises DataError unless the depth ``[K, 12, G, G]`` is finite and >= 0 (0 = no depth).

    Args:
      depth: planar depth in metres of the 12 horizon views of ``K`` nodes.
      where: prefix of the message (e.g. ``"scan S viewpoint V"``).
      node_mask: ``[K]`` bool; only these nodes are checked (default: all).
    """
    p = _prefix(where)
    depth = np.asarray(depth)
    live = np.ones(depth.shape[0], bool) if node_mask is None else np.asarray(node_mask, bool)
    live = live.reshape((-1,) + (1,) * (depth.ndim - 1))
    bad = ~np.isfinite(depth) & live
    if bad.any():
        node, view, r, c = (int(i[0]) for i in np.nonzero(bad))
        raise DataError(
            f"{p}depth has {int(bad.sum())} non-finite values (first at node {node}, "
            f"horizon view {view} = pano view {view + int(geometry.HORIZON_VIEWS[0])}, "
            f"grid cell ({r}, {c})); "
            "fix or re-render the depth (missing depth must be 0, which is dropped)"
        )
    neg = (depth < 0) & live
    if neg.any():
        node = int(np.nonzero(neg)[0][0])
        raise DataError(
            f"{p}depth has {int(neg.sum())} negative values (first at node {node}); "
            "depth must be planar metres >= 0"
        )


# IEEE exponent bits per float width: all set = inf or NaN
_EXPONENT = {2: (np.uint16, 0x7C00), 4: (np.uint32, 0x7F800000), 8: (np.uint64, 0x7FF << 52)}


def all_finite(a) -> bool:
    """Whether every value of a float array is finite; on the exponent bits for IEEE floats
    (numpy's float16 isfinite is scalar: ~10x slower on a viewpoint's grid)."""
    a = np.asarray(a)
    if a.dtype.kind == "f" and a.dtype.itemsize in _EXPONENT and a.flags.c_contiguous:
        kind, mask = _EXPONENT[a.dtype.itemsize]
        return not np.any((a.view(kind) & kind(mask)) == kind(mask))
    return bool(np.isfinite(a).all())


def check_observation(depth, grid_feats=None, where: str | None = None) -> None:
    """What one viewpoint gives the map, checked where it is read (builder and environment).

    Args:
      depth: planar depth ``[12, G, G]`` of the horizon views.
      grid_feats: optional ``[12, G, G, D]`` grid features of the same views.
      where: prefix of the message (e.g. ``"scan S viewpoint V"``).

    Raises:
      DataError: depth not ``[12, G, G]``, non-finite or negative; features of another grid or
        non-finite (they would reach the map's cell means).
    """
    p = _prefix(where)
    depth = np.asarray(depth)
    if depth.ndim != 3 or depth.shape[0] != NUM_MAP_VIEWS or depth.shape[1] != depth.shape[2]:
        raise DataError(
            f"{p}depth has shape {depth.shape}, expected [12, G, G] (the horizon views)"
        )
    check_depth(depth[None], where)
    if grid_feats is None:
        return
    grid_feats = np.asarray(grid_feats)
    if grid_feats.shape[:3] != depth.shape:
        raise DataError(
            f"{p}grid_feats has shape {grid_feats.shape}, expected {depth.shape + ('D',)} "
            "(the depth's horizon views and grid)"
        )
    if not all_finite(grid_feats):
        bad = ~np.isfinite(grid_feats)
        view, r, c, _ = (int(i[0]) for i in np.nonzero(bad))
        raise DataError(
            f"{p}grid_feats has {int(bad.sum())} non-finite values (first at horizon view "
            f"{view}, grid cell ({r}, {c})); fix the feature file"
        )


def check_inputs(
    grid_feats,
    depth,
    view_headings,
    positions,
    agent_position,
    agent_heading,
    semantics=None,
    node_mask=None,
    where: str | None = None,
):
    """Shape and value checks of one map's inputs (:func:`build_metric_map`); returns them as
    arrays: ``(grid_feats, depth, headings, positions, agent_position, agent_heading,
    semantics, node_mask)``."""
    p = _prefix(where)
    grid_feats = np.asarray(grid_feats)
    depth = np.asarray(depth)
    if (
        grid_feats.ndim != 5
        or grid_feats.shape[1] != NUM_MAP_VIEWS
        or grid_feats.shape[2] != grid_feats.shape[3]
    ):
        raise DataError(
            f"{p}grid_feats has shape {grid_feats.shape}, expected "
            f"[K, 12, G, G, D] (the 12 horizon views, indices 12..23, of K nodes)"
        )
    k, v, g = grid_feats.shape[:3]
    if not (np.issubdtype(grid_feats.dtype, np.floating) or grid_feats.dtype.name == "bfloat16"):
        raise DataError(f"{p}grid_feats has dtype {grid_feats.dtype}, expected a float type")
    if depth.shape != (k, v, g, g):
        raise DataError(
            f"{p}depth has shape {depth.shape}, expected {(k, v, g, g)} "
            f"(planar metres on the feature grid of the 12 horizon views)"
        )
    headings = np.asarray(view_headings, np.float64)
    if headings.shape != (k, v):
        raise DataError(
            f"{p}view_headings has shape {headings.shape}, expected {(k, v)} "
            "(radians, one per horizon view of each node)"
        )
    positions = np.asarray(positions, np.float64)
    if positions.shape != (k, 3):
        raise DataError(
            f"{p}positions has shape {positions.shape}, expected {(k, 3)} "
            "(camera position x, y, z of each node)"
        )
    agent_position = np.asarray(agent_position, np.float64)
    if agent_position.shape != (3,):
        raise DataError(f"{p}agent_position has shape {agent_position.shape}, expected (3,)")
    heading = np.asarray(agent_heading, np.float64)
    if heading.shape != ():
        raise DataError(f"{p}agent_heading has shape {heading.shape}, expected a scalar (radians)")
    if node_mask is None:
        node_mask = np.ones(k, bool)
    else:
        node_mask = np.asarray(node_mask, bool)
        if node_mask.shape != (k,):
            raise DataError(f"{p}node_mask has shape {node_mask.shape}, expected {(k,)}")
    check_depth(depth, where, node_mask=node_mask)
    live = node_mask[:, None, None, None]
    for name, arr in (
        ("view_headings", headings[node_mask]),
        ("positions", positions[node_mask]),
        ("agent_position", agent_position),
        ("agent_heading", heading),
    ):
        if not np.isfinite(arr).all():
            raise DataError(f"{p}{name} has non-finite values: {arr.tolist()!r:.200}")
    if semantics is not None:
        semantics = np.asarray(semantics)
        if semantics.shape != (k, v, g, g) or semantics.dtype.kind not in "iu":
            raise DataError(
                f"{p}semantics has shape {semantics.shape} and dtype "
                f"{semantics.dtype}, expected integer class ids of shape "
                f"{(k, v, g, g)}"
            )
        out = ((semantics < 0) | (semantics > UNLABELED)) & live
        if out.any():
            raise DataError(
                f"{p}semantics has {int(out.sum())} values outside 0..41 (mpcat40 "
                f"index expected; e.g. {int(semantics[out][0])})"
            )
    return (
        grid_feats,
        depth,
        headings,
        positions,
        agent_position,
        float(heading),
        semantics,
        node_mask,
    )


# ---- the lift-splat (jax) ---------------------------------------------------------------------


def _real(x):
    """float64 where x64 is on and the input is float64 (the offline builder), else float32."""
    x = jnp.asarray(x)
    return x.astype(jnp.float64 if x.dtype == jnp.float64 else jnp.float32)


def _lift_xyz(depth, view_headings, positions):
    """:func:`lift`'s world axes as three arrays [..., K, V, G, G] (XLA fuses them; a stacked
    minor axis of 3 it does not)."""
    depth = _real(depth)
    ft = depth.dtype
    rays = geometry.grid_rays(depth.shape[-1])  # [G, G, 3]
    h = jnp.asarray(view_headings, ft)[..., None, None]  # [..., K, V, 1, 1]
    pos = jnp.asarray(positions, ft)[..., :, None, None, None, :]  # [..., K, 1, 1, 1, 3]
    x = depth * jnp.asarray(rays[..., 0], ft)  # camera right
    y = depth * jnp.asarray(rays[..., 1], ft)  # camera down
    z = depth  # camera forward (planar depth)
    sin, cos = jnp.sin(h), jnp.cos(h)
    # Elevation 0: right = (cos h, -sin h, 0), down = (0, 0, -1), forward = (sin h, cos h, 0).
    return (x * cos + z * sin + pos[..., 0], z * cos - x * sin + pos[..., 1], pos[..., 2] - y)


def lift(depth, view_headings, positions):
    """Point of every grid cell of every horizon view [..., K, V, G, G, 3].

    Args:
      depth: planar depth in metres [..., K, V, G, G] (V = 12 horizon views).
      view_headings: absolute view headings (radians, Matterport convention) [..., K, V].
      positions: camera (= node) positions [..., K, 3], in any frame (the points come out in it).
    """
    return jnp.stack(_lift_xyz(depth, view_headings, positions), axis=-1)


def splat(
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
):
    """The splat: flat egocentric cell of every grid point, ``S * S`` = dropped.

    Args:
      depth: [B, K, 12, G, G]; view_headings [B, K, 12]; positions [B, K, 3];
        agent_position [B, 3]; agent_heading [B]; node_mask bool [B, K].

    Returns:
      int32 [B, K, 12, G, G] in ``[0, S * S]``.
    """
    depth = _real(depth)
    ft = depth.dtype
    valid = jnp.asarray(node_mask, bool)[:, :, None, None, None] & (depth > 0) & jnp.isfinite(depth)
    # relative positions: the points stay near zero, where float32 is precise
    rel = jnp.asarray(positions, ft) - jnp.asarray(agent_position, ft)[:, None, :]
    px, py, pz = _lift_xyz(jnp.where(valid, depth, 0.0), view_headings, rel)
    ok = valid & jnp.isfinite(px) & jnp.isfinite(py) & jnp.isfinite(pz)
    h = jnp.asarray(agent_heading, ft)[:, None, None, None, None]
    sin, cos = jnp.sin(h), jnp.cos(h)
    s, c = map_scale, map_scale // 2
    fr = jnp.floor((px * sin + py * cos) / cell_size + 0.5)  # cells ahead
    fc = jnp.floor((px * cos - py * sin) / cell_size + 0.5)  # cells right
    ok &= (pz <= height_threshold) & (jnp.abs(fr) <= c) & (jnp.abs(fc) <= c)
    row = c - jnp.where(ok, fr, 0.0).astype(jnp.int32)
    col = c + jnp.where(ok, fc, 0.0).astype(jnp.int32)
    return jnp.where(ok, row * s + col, s * s)


# the splat alone, jitted (build-maps' call)
point_cells = jax.jit(splat, static_argnames=("map_scale", "cell_size", "height_threshold"))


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


@functools.partial(jax.jit, static_argnames=("map_scale", "cell_size", "height_threshold"))
def build_metric_maps(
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
    """Metric maps of a batch, jitted (one scatter for the whole batch).

    Args:
      grid_feats: [B, K, 12, G, G, D]; depth [B, K, 12, G, G]; view_headings [B, K, 12];
        positions [B, K, 3]; agent_position [B, 3]; agent_heading [B]; node_mask bool [B, K];
        semantics optional int [B, K, 12, G, G]. K = max_kappa_nodes (static).

    Returns:
      ``(features f32 [B, S, S, D], counts int32 [B, S, S])`` (+ ``labels bool [B, S, S, 40]``).
    """
    s = map_scale
    m = s * s
    b = grid_feats.shape[0]
    d = grid_feats.shape[-1]
    cells = splat(
        depth,
        view_headings,
        positions,
        agent_position,
        agent_heading,
        node_mask,
        map_scale=s,
        cell_size=cell_size,
        height_threshold=height_threshold,
    ).reshape(b, -1)  # [B, P] in [0, m]
    sums = _sum_rows(jnp.asarray(grid_feats).reshape(b, -1, d), cells, m + 1)[:, :m]
    counts = jax.vmap(
        lambda c: jnp.zeros((m + 1,), jnp.int32).at[c].add(1, mode="promise_in_bounds")
    )(cells)[:, :m]
    means = sums / jnp.maximum(counts, 1).astype(jnp.float32)[..., None]
    out = (means.reshape(b, s, s, d), counts.reshape(b, s, s))
    if semantics is not None:
        cls = jnp.asarray(semantics).reshape(b, -1).astype(jnp.int32)
        ok = (cells < m) & (cls >= 1) & (cls <= NUM_CLASSES)
        bins = jnp.where(ok, cells * NUM_CLASSES + cls - 1, m * NUM_CLASSES)  # [B, P]
        labels = jax.vmap(
            lambda i: (
                jnp.zeros((m * NUM_CLASSES + 1,), bool).at[i].set(True, mode="promise_in_bounds")
            )
        )(bins)
        out += (labels[:, :-1].reshape(b, s, s, NUM_CLASSES),)
    return out


def build_metric_map(
    grid_feats,
    depth,
    view_headings,
    positions,
    agent_position,
    agent_heading: float,
    *,
    map_scale: int = 21,
    cell_size: float = 0.5,
    height_threshold: float = 0.5,
    semantics=None,
    node_mask=None,
    where: str | None = None,
):
    """One egocentric metric map from host arrays of K nodes: checked, then
    :func:`build_metric_maps` on a batch of one (float32).

    Args:
      grid_feats: grid features of the 12 horizon views [K, 12, G, G, D] (G = 14; any float
        dtype; accumulated in float32). Node 0 is usually the current node but need not be.
      depth: planar depth in metres [K, 12, G, G]; 0 = no depth (dropped).
      view_headings: absolute heading of each view (radians, clockwise from +y) [K, 12].
      positions: camera (= node) positions [K, 3].
      agent_position: the agent's camera position [3] (the map centre).
      agent_heading: the agent's heading (radians), "up" on the map.
      map_scale: cells per side ``S`` (odd).
      cell_size: metres per cell.
      height_threshold: points more than this many metres above the agent's camera are dropped.
      semantics: optional mpcat40 class ids [K, 12, G, G] (int); adds the labels output.
      node_mask: optional bool [K]; False nodes are ignored (static-shape padding).
      where: prefix for error messages (e.g. ``"scan/viewpoint"``).

    Returns:
      ``(features float32 [S, S, D], counts int32 [S, S])``, plus ``labels bool [S, S, 40]``
      when ``semantics`` is given. Empty cells have zero features and count 0.

    Raises:
      DataError: wrong shapes, non-finite or negative depth, non-finite poses / headings,
        class ids outside 0..41, or non-finite features reaching a cell.
      ValueError: bad map_scale / cell_size / height_threshold.
    """
    check_map_params(map_scale, cell_size, height_threshold)
    grid_feats, depth, headings, positions, agent_position, agent_heading, semantics, node_mask = (
        check_inputs(
            grid_feats,
            depth,
            view_headings,
            positions,
            agent_position,
            agent_heading,
            semantics,
            node_mask,
            where,
        )
    )
    # relative to the agent on the host (float64): the map never sees large world coordinates
    rel = positions - agent_position
    one = lambda x: None if x is None else np.asarray(x)[None]
    out = jax.device_get(
        build_metric_maps(
            one(grid_feats),
            one(np.where(node_mask[:, None, None, None], depth, 0.0).astype(np.float32)),
            one(headings.astype(np.float32)),
            one(rel.astype(np.float32)),
            np.zeros((1, 3), np.float32),
            np.asarray([agent_heading], np.float32),
            one(node_mask),
            map_scale=map_scale,
            cell_size=float(cell_size),
            height_threshold=float(height_threshold),
            semantics=one(semantics),
        )
    )
    out = tuple(np.asarray(o[0]) for o in out)
    if not np.isfinite(out[0]).all():
        cell = int(np.nonzero(~np.isfinite(out[0]).reshape(-1, out[0].shape[-1]).all(axis=1))[0][0])
        raise DataError(
            f"{_prefix(where)}grid_feats has non-finite values that reach the map "
            f"(first in cell {cell}); fix the feature file"
        )
    return out


# ---- host helpers (numpy) ---------------------------------------------------------------------


def mean_by_cell(feats, cells, num_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell mean of point features (numpy, float32 accumulation).

    A sparse averaging matrix (CSR, one row per cell holding ``1 / count`` at its points)
    times the features: every kept feature row is read once, dropped rows are never read, and
    each cell's accumulator stays in cache. Non-float32 inputs have only their kept rows cast.

    Args:
      feats: point features [P, D] (any float dtype, e.g. float16).
      cells: cell index per point [P] in ``[0, num_cells]``; ``num_cells`` drops the point.
      num_cells: number of cells ``M``.

    Returns:
      (means float32 [M, D], counts int32 [M]); empty cells are zero.
    """
    cells = np.asarray(cells).reshape(-1)
    keep = np.flatnonzero(cells < num_cells)  # [Q]
    kept_cells = cells[keep]
    order = np.argsort(kept_cells, kind="stable")
    points = keep[order]  # kept point ids grouped by cell
    counts = np.bincount(kept_cells, minlength=num_cells).astype(np.int32)  # [M]
    indptr = np.zeros(num_cells + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    weights = (1.0 / np.maximum(counts, 1)).astype(np.float32)[kept_cells[order]]
    if feats.dtype == np.float32:
        mat = scipy.sparse.csr_array((weights, points, indptr), shape=(num_cells, feats.shape[0]))
        means = mat @ feats
    else:
        rows = feats[points].astype(np.float32)  # [Q, D] only the kept rows are cast
        mat = scipy.sparse.csr_array(
            (weights, np.arange(points.size), indptr), shape=(num_cells, points.size)
        )
        means = mat @ rows
    return np.asarray(means, np.float32), counts


def semantic_labels(semantics, cells, num_cells: int) -> np.ndarray:
    """Multi-hot MSI labels per cell from per-point mpcat40 classes (numpy).

    Args:
      semantics: mpcat40 class per point [P] (1..40 labelled; 0 void and 41 unlabeled ignored).
      cells: cell index per point [P] in ``[0, num_cells]`` (``num_cells`` = dropped).
      num_cells: number of cells ``M``.

    Returns:
      bool [M, 40].
    """
    cls = np.asarray(semantics).reshape(-1).astype(np.int64)
    cells = np.asarray(cells).reshape(-1)
    ok = (cells < num_cells) & (cls >= 1) & (cls <= NUM_CLASSES)
    flat = np.zeros(num_cells * NUM_CLASSES, bool)
    flat[cells[ok] * NUM_CLASSES + cls[ok] - 1] = True
    return flat.reshape(num_cells, NUM_CLASSES)


def kappa_nodes(hops, kappa: int, *, visited=None, where: str | None = None) -> np.ndarray:
    """Nodes integrated into the current node's metric map: within ``kappa`` hops (numpy).

    Args:
      hops: hop distance of every topo-map node from the current node [N] (0 for the current
        node; ``inf`` or negative for unreachable nodes), counted on the agent's topo graph.
      kappa: integration order (0 = the current node alone).
      visited: optional bool [N]; only visited nodes (they have observations) are taken.
      where: prefix for error messages.

    Returns:
      int64 node indices, nearest first (by hops, then index), so the current node is first.

    Raises:
      DataError: no node, or several nodes, at hop 0.
    """
    h = np.asarray(hops, np.float64).reshape(-1)
    ok = _kappa_ok(h, kappa, visited)
    if int(np.sum(ok & (h == 0))) != 1:
        raise DataError(
            f"{_prefix(where)}hops must have exactly one (visited) current node "
            f"at hop 0, got {int(np.sum(ok & (h == 0)))}"
        )
    idx = np.flatnonzero(ok)
    return idx[np.lexsort((idx, h[idx]))].astype(np.int64)


def _kappa_ok(h, kappa, visited):
    ok = np.isfinite(h) & (h >= 0) & (h <= kappa)
    if visited is not None:
        ok &= np.asarray(visited, bool).reshape(-1)
    return ok


def kappa_node_mask(
    hops, kappa: int, max_kappa_nodes: int, *, visited=None, where: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Static-shape :func:`kappa_nodes`: ``max_kappa_nodes`` indices and a mask (numpy).

    The nearest nodes are kept when more qualify (by hops, then index). Padding slots repeat the
    current node's index (safe to gather) with mask False.

    Returns:
      (indices int32 [max_kappa_nodes], mask bool [max_kappa_nodes]).
    """
    if max_kappa_nodes < 1:
        raise ValueError(f"max_kappa_nodes must be >= 1, got {max_kappa_nodes}")
    nodes = kappa_nodes(hops, kappa, visited=visited, where=where)[:max_kappa_nodes]
    idx = np.full(max_kappa_nodes, nodes[0], np.int32)
    idx[: nodes.size] = nodes
    mask = np.arange(max_kappa_nodes) < nodes.size
    return idx, mask


def node_cells(
    node_positions,
    agent_position,
    agent_heading: float,
    *,
    map_scale: int,
    cell_size: float,
    where: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Egocentric (row, col) of node positions, clamped per axis to the map border (numpy).

    Args:
      node_positions: world positions [C, 3] (e.g. the current navigable candidates).
      agent_position: the agent's position [3].
      agent_heading: the agent's heading (radians).
      map_scale: cells per side ``S``.
      cell_size: metres per cell.
      where: prefix for error messages.

    Returns:
      (rows int64 [C], cols int64 [C]) in ``[0, S)``; several nodes may share a cell.

    Raises:
      DataError: positions not [C, 3] / [3], or non-finite positions or heading.
    """
    check_map_params(map_scale, cell_size)
    nodes = np.asarray(node_positions, np.float64)
    agent = np.asarray(agent_position, np.float64)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or agent.shape != (3,):
        raise DataError(
            f"{_prefix(where)}node_positions {nodes.shape} / agent_position "
            f"{agent.shape} must be [C, 3] / [3]"
        )
    if not (np.isfinite(nodes).all() and np.isfinite(agent).all() and math.isfinite(agent_heading)):
        raise DataError(f"{_prefix(where)}node positions, agent position or heading are not finite")
    fwd, right, _ = geometry.egocentric(nodes, agent, agent_heading)
    lim = (map_scale + 2) * cell_size
    row, col = geometry.cell_of(
        np.clip(fwd, -lim, lim), np.clip(right, -lim, lim), map_scale, cell_size
    )
    return np.clip(row, 0, map_scale - 1), np.clip(col, 0, map_scale - 1)


def node_cell_index(
    node_positions,
    agent_position,
    agent_heading: float,
    *,
    map_scale: int,
    cell_size: float,
    where: str | None = None,
) -> np.ndarray:
    """Flat cell index ``row * S + col`` [C] of :func:`node_cells` (numpy, int64)."""
    row, col = node_cells(
        node_positions,
        agent_position,
        agent_heading,
        map_scale=map_scale,
        cell_size=cell_size,
        where=where,
    )
    return flat_index(row, col, map_scale)


def navigability(cand_cells, map_scale: int, *, cand_mask=None) -> np.ndarray:
    """Navigability map: 1 at the centre (stop) cell and at the candidates' cells (numpy).

    Args:
      cand_cells: flat cell indices of the current navigable candidates [C].
      map_scale: cells per side ``S``.
      cand_mask: optional bool [C]; False entries (padding) are ignored.

    Returns:
      float32 [S, S].
    """
    cells = np.asarray(cand_cells, np.int64).reshape(-1)
    if cand_mask is not None:
        cells = cells[np.asarray(cand_mask, bool).reshape(-1)]
    out = np.zeros(map_scale * map_scale, np.float32)
    out[cells] = 1.0
    out[centre_index(map_scale)] = 1.0
    return out.reshape(map_scale, map_scale)
