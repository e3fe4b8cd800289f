"""The egocentric metric map of BEVBert (paper Sec. 3.1 "Metric Mapping"), in numpy.

A metric map is an ``S x S`` grid of ``cell_size`` metre cells around the agent (``S`` odd, the
agent in the centre cell), forward "up" (smaller row) and right a larger column, as fixed in
``bevbert_jax.geometry``. Each cell holds the mean of the grid features that project into it.

Pipeline (numpy, for the offline builder; the ``build_metric_maps_jax`` twin for the device is in
:mod:`bevbert_jax.maps.metric_jax`, and tests prove they agree):

1. **lift** -- planar depth ``[K, 12, G, G]`` of the 12 horizon views of ``K`` nodes, the camera
   rays of ``geometry.grid_rays`` and the pose (node position = camera position, view heading,
   elevation 0) give a world point for every grid cell ``[K, 12, G, G, 3]``.
2. **splat** -- world points -> egocentric cell index (``geometry.egocentric`` then
   ``geometry.cell_of``: nearest cell centre). A point is dropped (sent to the "dump" bin
   ``S * S``) when its depth is zero or non-finite, it lies more than ``height_threshold`` metres
   above the *agent's* camera, or it falls outside the map.
3. **average** -- features of the points in a cell are averaged (collisions averaged; float32
   accumulation whatever the input dtype); empty cells are zero and have count 0.
4. **semantics** (optional) -- the same splat of a ``[K, 12, G, G]`` mpcat40 class map gives
   multi-hot MSI labels ``[S, S, 40]``: class ``c`` in 1..40 sets label ``c - 1``; 0 (void) and
   41 (unlabeled) set none. Features, counts and labels come from one pass.

``build_metric_map(...)`` returns ``(features f32 [S, S, D], counts int32 [S, S])``, plus
``labels bool [S, S, 40]`` when ``semantics=`` is given. View headings are absolute (radians,
Matterport convention); for a panorama they are ``geometry.view_heading(12..23)`` plus the
panorama's base heading, if any.

Helpers around it:

* kappa-order integration: :func:`kappa_nodes` (the node subset within ``kappa`` hops of the
  current node on the topo map, current node first) and :func:`kappa_node_mask` (the
  static-shape variant: ``max_kappa_nodes`` indices + mask).
* local action space: :func:`node_cells` / :func:`node_cell_index` (node positions -> cells,
  clamped per axis to the map border; several nodes may share a cell). The flat cell index is
  ``row * S + col``; the agent's (stop) cell is :func:`centre_index` ``= (S * S) // 2`` (220 at
  ``S = 21``), so ``features.reshape(S * S, D)`` is in flat-index order.
* :func:`navigability` ``[S, S]``: 1 for the centre cell and the cells of current candidates.

Typical use (offline builder; ``hops`` [N] from the topo map, ``grid``, ``depth``,
``headings``, ``pos``, ``sem`` per-node arrays [N, ...])::

    nodes = metric.kappa_nodes(hops, kappa, visited=visited)        # current node first
    feats, counts, labels = metric.build_metric_map(
        grid[nodes], depth[nodes], headings[nodes], pos[nodes], pos[nodes[0]], agent_heading,
        map_scale=21, cell_size=0.5, semantics=sem[nodes], where=f"{scan}/{viewpoint}")
    cand = metric.node_cell_index(cand_pos, pos[nodes[0]], agent_heading, map_scale=21,
                                  cell_size=0.5)                     # [C] flat indices
    nav = metric.navigability(cand, 21)                              # [S, S]

Online (on device, static shapes, :mod:`bevbert_jax.maps.metric_jax`): gather
``max_kappa_nodes`` nodes with a node mask and call ``build_metric_maps_jax`` (batched,
jitted). The polar cell embedding is :func:`bevbert_jax.geometry.polar_cell_features`.

Only the numpy entry points validate values (they raise ``DataError`` naming what is wrong,
prefixed with ``where``); the jax twins cannot raise under jit and silently drop bad points.

Speed: numpy's float16 -> float32 cast is scalar, so with float16 features the numpy path is
cast-bound: prefer the jax twin (it runs on CPU too) for float16 (measurements:
docs/performance.md).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse

from bevbert_jax import geometry
from bevbert_jax.errors import DataError
from bevbert_jax.geometry import centre_index, flat_index
from bevbert_jax.world.classes import NUM_CLASSES, UNLABELED

NUM_MAP_VIEWS = geometry.NUM_HEADINGS  # the 12 horizon views


# ---------------------------------------------------------------------------------------------
# Conventions shared by both implementations.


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


# ---------------------------------------------------------------------------------------------
# numpy implementation (offline builder).


def _prefix(where: str | None) -> str:
    return f"{where}: " if where else ""


def lift(depth, view_headings, positions) -> np.ndarray:
    """World point of every grid cell of every horizon view (numpy, float64).

    Args:
      depth: planar depth in metres [K, V, G, G] (V = 12 horizon views).
      view_headings: absolute view headings (radians, Matterport convention) [K, V].
      positions: camera (= node) positions [K, 3].

    Returns:
      world points [K, V, G, G, 3]; invalid depths give invalid points (filtered by the splat).
    """
    depth = np.asarray(depth, dtype=np.float64)  # [K, V, G, G]
    grid = depth.shape[-1]
    rays = geometry.grid_rays(grid)  # [G, G, 3] camera frame, z = 1
    right, down, fwd = geometry.camera_axes(np.asarray(view_headings, np.float64))  # [K, V, 3]
    x = depth * rays[..., 0]  # [K, V, G, G] camera-frame coordinates
    y = depth * rays[..., 1]
    pos = np.asarray(positions, np.float64)  # [K, 3]
    world = np.empty(depth.shape + (3,))  # [K, V, G, G, 3]
    for w in range(3):  # per world axis: faster than one [..., 3] broadcast
        world[..., w] = (
            x * right[:, :, None, None, w]
            + y * down[:, :, None, None, w]
            + depth * fwd[:, :, None, None, w]
            + pos[:, None, None, None, w]
        )
    return world


def point_cells(
    points,
    agent_position,
    agent_heading: float,
    *,
    map_scale: int,
    cell_size: float,
    height_threshold: float = 0.5,
    valid=None,
) -> np.ndarray:
    """Flat egocentric cell index of world points; ``S * S`` (the dump bin) for dropped ones.

    Args:
      points: world points [..., 3].
      agent_position: the agent's camera position [3].
      agent_heading: the agent's heading (radians).
      map_scale: cells per side ``S`` (odd).
      cell_size: metres per cell.
      height_threshold: points more than this many metres above the agent's camera are dropped.
      valid: optional bool [...]; False drops the point (e.g. zero depth, padded node).

    Returns:
      int64 [...] in ``[0, S * S]``.
    """
    s = map_scale
    fwd, right, up = geometry.egocentric(points, agent_position, agent_heading)
    ok = np.isfinite(fwd) & np.isfinite(right) & np.isfinite(up) & (up <= height_threshold)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    # Clipping keeps far or garbage points outside the map without int overflow in cell_of.
    lim = (s + 2) * cell_size
    fwd = np.clip(np.where(ok, fwd, 0.0), -lim, lim)
    right = np.clip(np.where(ok, right, 0.0), -lim, lim)
    row, col = geometry.cell_of(fwd, right, s, cell_size)
    ok &= (row >= 0) & (row < s) & (col >= 0) & (col < s)
    return np.where(ok, row * s + col, s * s).astype(np.int64)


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


def _check_inputs(
    grid_feats,
    depth,
    view_headings,
    positions,
    agent_position,
    agent_heading,
    semantics,
    node_mask,
    where,
):
    """Shape and value checks of build_metric_map's inputs; returns them as arrays."""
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
    """Builds one egocentric metric map from the horizon views of K nodes (numpy).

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
    (
        grid_feats,
        depth,
        headings,
        positions,
        agent_position,
        agent_heading,
        semantics,
        node_mask,
    ) = _check_inputs(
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
    s = map_scale
    d = grid_feats.shape[-1]
    valid = (depth > 0) & node_mask[:, None, None, None]  # [K, V, G, G]
    points = lift(np.where(valid, depth, 0.0), headings, positions)  # [K, V, G, G, 3]
    cells = point_cells(
        points,
        agent_position,
        agent_heading,
        map_scale=s,
        cell_size=cell_size,
        height_threshold=height_threshold,
        valid=valid,
    ).reshape(-1)  # [P]
    means, counts = mean_by_cell(grid_feats.reshape(-1, d), cells, s * s)
    if not np.isfinite(means).all():
        cell = int(np.nonzero(~np.isfinite(means).all(axis=1))[0][0])
        raise DataError(
            f"{_prefix(where)}grid_feats has non-finite values that reach the map "
            f"(first in cell {cell}); fix the feature file"
        )
    out = (means.reshape(s, s, d), counts.reshape(s, s))
    if semantics is not None:
        out += (semantic_labels(semantics, cells, s * s).reshape(s, s, NUM_CLASSES),)
    return out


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
