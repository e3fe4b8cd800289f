"""The egocentric metric map of BEVBert (paper Sec. 3.1 "Metric Mapping"), numpy and jax twins.

A metric map is an ``S x S`` grid of ``cell_size`` metre cells around the agent (``S`` odd, the
agent in the centre cell), forward "up" (smaller row) and right a larger column, as fixed in
``bevbert_jax.geometry``. Each cell holds the mean of the grid features that project into it.

Pipeline (numpy for the offline builder, ``*_jax`` twins for the device; tests prove they
agree):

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
  current node on the topo map, current node first) and :func:`kappa_node_mask` /
  :func:`kappa_node_mask_jax` (the static-shape variant: ``max_kappa_nodes`` indices + mask).
* local action space: :func:`node_cells` / :func:`node_cell_index` (node positions -> cells,
  clamped per axis to the map border; several nodes may share a cell). The flat cell index is
  ``row * S + col``; the agent's (stop) cell is :func:`centre_index` ``= (S * S) // 2`` (220 at
  ``S = 21``), so ``features.reshape(S * S, D)`` is in flat-index order.
* :func:`polar_embedding` ``[S, S, 3]`` = ``[cos theta, sin theta, r / r_max]`` per cell centre,
  theta = ``atan2(right, forward)`` (clockwise from forward, like Matterport headings),
  ``r_max`` = the largest cell-centre distance (the corner cells, ``(S // 2) * sqrt(2)`` cells), so
  ``r / r_max`` is in ``[0, 1]``; the centre cell is ``[0, 0, 0]``. ``convention="reference"``
  gives the authors' variant instead (``[right / r, forward / r, r / (S / 2)]`` in cells), for
  weights converted from the official checkpoints.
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

Online (on device, static shapes): gather ``max_kappa_nodes`` nodes with
:func:`kappa_node_mask_jax` and call :func:`build_metric_maps_jax` (batched, jitted) or
:func:`build_metric_map_jax` (one sample; jit / vmap it yourself).

Only the numpy entry points validate values (they raise ``DataError`` naming what is wrong,
prefixed with ``where``); the jax twins cannot raise under jit and silently drop bad points.

Speed (benchmarks/bench_metric.py, 2-core CPU): with float32 features both paths run within
about 1.3-2.8x of the memory-bandwidth floor. numpy's float16 -> float32 cast is scalar
(~1.7 ns per element), so with float16 features the numpy path is cast-bound (~11-13x the
floor) while the jax twin stays at ~3x: prefer the jax twin (it runs on CPU too) for float16.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse

from bevbert_jax import geometry
from bevbert_jax.errors import DataError

NUM_CLASSES = 40  # MSI labels: mpcat40 classes 1..40 -> label 0..39
UNLABELED_CLASS = 41  # mpcat40 "unlabeled"; 0 is "void"
NUM_MAP_VIEWS = geometry.NUM_HEADINGS  # the 12 horizon views
_CONVENTIONS = ("bevbert-jax", "reference")


# ---------------------------------------------------------------------------------------------
# Conventions shared by both implementations.


def centre_index(map_scale: int) -> int:
    """Flat index of the agent's (centre) cell, ``(S * S) // 2`` (220 for ``S = 21``)."""
    return (map_scale * map_scale) // 2


def flat_index(rows, cols, map_scale: int):
    """Flat cell index ``row * S + col`` (works on numpy and jax arrays)."""
    return rows * map_scale + cols


def check_map_params(map_scale: int, cell_size: float, height_threshold: float = 0.5) -> None:
    """Raises ``ValueError`` unless ``map_scale`` is a positive odd int and the sizes are sane."""
    if isinstance(map_scale, bool) or not isinstance(map_scale, (int, np.integer)) \
            or map_scale < 1 or map_scale % 2 == 0:
        raise ValueError(f"map_scale must be a positive odd integer (the agent sits in the "
                         f"centre cell), got {map_scale!r}")
    if not (math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be a positive number of metres, got {cell_size!r}")
    if not math.isfinite(height_threshold):
        raise ValueError(f"height_threshold must be finite, got {height_threshold!r}")


def polar_embedding(map_scale: int, *, convention: str = "bevbert-jax") -> np.ndarray:
    """Egocentric polar position embedding of every cell centre [S, S, 3] (float32).

    Args:
      map_scale: cells per side ``S`` (odd).
      convention: ``"bevbert-jax"`` (default): ``[cos theta, sin theta, r / r_max]`` with theta
        the heading of the cell centre relative to the agent, clockwise from forward
        (``atan2(right, forward)``, so ``cos = forward / r``, ``sin = right / r``) and ``r_max``
        the largest cell-centre distance (corner cells, ``(S // 2) * sqrt(2)`` cells).
        ``"reference"``: the authors' layout ``[right / r, forward / r, r / (S / 2)]`` (theta
        counter-clockwise from the right, normalised by half the map side) for converted
        checkpoints. The centre cell is ``[0, 0, 0]`` in both. Independent of the cell size.

    Returns:
      float32 array [S, S, 3].
    """
    check_map_params(map_scale, 1.0)
    if convention not in _CONVENTIONS:
        raise ValueError(f"convention must be one of {_CONVENTIONS}, got {convention!r}")
    c = map_scale // 2
    idx = np.arange(map_scale, dtype=np.float64)
    fwd = np.broadcast_to((c - idx)[:, None], (map_scale, map_scale))  # in cells
    right = np.broadcast_to((idx - c)[None, :], (map_scale, map_scale))
    r = np.hypot(fwd, right)
    safe = np.where(r > 0, r, 1.0)
    if convention == "bevbert-jax":
        a, b = fwd / safe, right / safe
        r_max = c * math.sqrt(2.0) if c > 0 else 1.0
    else:
        a, b = right / safe, fwd / safe
        r_max = map_scale / 2.0
    a = np.where(r > 0, a, 0.0)
    b = np.where(r > 0, b, 0.0)
    return np.stack([a, b, r / r_max], axis=-1).astype(np.float32)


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
    for w in range(3):  # per world axis: 2.5x faster than one [..., 3] broadcast at K = 5
        world[..., w] = (x * right[:, :, None, None, w] + y * down[:, :, None, None, w]
                         + depth * fwd[:, :, None, None, w] + pos[:, None, None, None, w])
    return world


def point_cells(points, agent_position, agent_heading: float, *, map_scale: int,
                cell_size: float, height_threshold: float = 0.5, valid=None) -> np.ndarray:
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
        mat = scipy.sparse.csr_array((weights, np.arange(points.size), indptr),
                                     shape=(num_cells, points.size))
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


def _check_inputs(grid_feats, depth, view_headings, positions, agent_position, agent_heading,
                  semantics, node_mask, where):
    """Shape and value checks of build_metric_map's inputs; returns them as arrays."""
    p = _prefix(where)
    grid_feats = np.asarray(grid_feats)
    depth = np.asarray(depth)
    if grid_feats.ndim != 5 or grid_feats.shape[1] != NUM_MAP_VIEWS \
            or grid_feats.shape[2] != grid_feats.shape[3]:
        raise DataError(f"{p}grid_feats has shape {grid_feats.shape}, expected "
                        f"[K, 12, G, G, D] (the 12 horizon views, indices 12..23, of K nodes)")
    k, v, g = grid_feats.shape[:3]
    if not (np.issubdtype(grid_feats.dtype, np.floating) or grid_feats.dtype.name == "bfloat16"):
        raise DataError(f"{p}grid_feats has dtype {grid_feats.dtype}, expected a float type")
    if depth.shape != (k, v, g, g):
        raise DataError(f"{p}depth has shape {depth.shape}, expected {(k, v, g, g)} "
                        f"(planar metres on the feature grid of the 12 horizon views)")
    headings = np.asarray(view_headings, np.float64)
    if headings.shape != (k, v):
        raise DataError(f"{p}view_headings has shape {headings.shape}, expected {(k, v)} "
                        "(radians, one per horizon view of each node)")
    positions = np.asarray(positions, np.float64)
    if positions.shape != (k, 3):
        raise DataError(f"{p}positions has shape {positions.shape}, expected {(k, 3)} "
                        "(camera position x, y, z of each node)")
    agent_position = np.asarray(agent_position, np.float64)
    if agent_position.shape != (3,):
        raise DataError(f"{p}agent_position has shape {agent_position.shape}, expected (3,)")
    heading = np.asarray(agent_heading, np.float64)
    if heading.shape != ():
        raise DataError(f"{p}agent_heading has shape {heading.shape}, expected a scalar "
                        "(radians)")
    if node_mask is None:
        node_mask = np.ones(k, bool)
    else:
        node_mask = np.asarray(node_mask, bool)
        if node_mask.shape != (k,):
            raise DataError(f"{p}node_mask has shape {node_mask.shape}, expected {(k,)}")
    live = node_mask[:, None, None, None]
    bad = ~np.isfinite(depth) & live
    if bad.any():
        node, view, r, c = (int(i[0]) for i in np.nonzero(bad))
        raise DataError(f"{p}depth has {int(bad.sum())} non-finite values (first at node {node}, "
                        f"view {view}, grid cell ({r}, {c})); fix or re-render the depth "
                        "(missing depth must be 0, which is dropped)")
    neg = (depth < 0) & live
    if neg.any():
        node = int(np.nonzero(neg)[0][0])
        raise DataError(f"{p}depth has {int(neg.sum())} negative values (first at node {node}); "
                        "depth must be planar metres >= 0")
    for name, arr in (("view_headings", headings[node_mask]), ("positions", positions[node_mask]),
                      ("agent_position", agent_position), ("agent_heading", heading)):
        if not np.isfinite(arr).all():
            raise DataError(f"{p}{name} has non-finite values: {arr.tolist()!r:.200}")
    if semantics is not None:
        semantics = np.asarray(semantics)
        if semantics.shape != (k, v, g, g) or semantics.dtype.kind not in "iu":
            raise DataError(f"{p}semantics has shape {semantics.shape} and dtype "
                            f"{semantics.dtype}, expected integer class ids of shape "
                            f"{(k, v, g, g)}")
        out = ((semantics < 0) | (semantics > UNLABELED_CLASS)) & live
        if out.any():
            raise DataError(f"{p}semantics has {int(out.sum())} values outside 0..41 (mpcat40 "
                            f"index expected; e.g. {int(semantics[out][0])})")
    return (grid_feats, depth, headings, positions, agent_position, float(heading), semantics,
            node_mask)


def build_metric_map(grid_feats, depth, view_headings, positions, agent_position,
                     agent_heading: float, *, map_scale: int = 21, cell_size: float = 0.5,
                     height_threshold: float = 0.5, semantics=None, node_mask=None,
                     where: str | None = None):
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
    (grid_feats, depth, headings, positions, agent_position, agent_heading, semantics,
     node_mask) = _check_inputs(grid_feats, depth, view_headings, positions, agent_position,
                                agent_heading, semantics, node_mask, where)
    s = map_scale
    d = grid_feats.shape[-1]
    valid = (depth > 0) & node_mask[:, None, None, None]  # [K, V, G, G]
    points = lift(np.where(valid, depth, 0.0), headings, positions)  # [K, V, G, G, 3]
    cells = point_cells(points, agent_position, agent_heading, map_scale=s, cell_size=cell_size,
                        height_threshold=height_threshold, valid=valid).reshape(-1)  # [P]
    means, counts = mean_by_cell(grid_feats.reshape(-1, d), cells, s * s)
    if not np.isfinite(means).all():
        cell = int(np.nonzero(~np.isfinite(means).all(axis=1))[0][0])
        raise DataError(f"{_prefix(where)}grid_feats has non-finite values that reach the map "
                        f"(first in cell {cell}); fix the feature file")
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
        raise DataError(f"{_prefix(where)}hops must have exactly one (visited) current node "
                        f"at hop 0, got {int(np.sum(ok & (h == 0)))}")
    idx = np.flatnonzero(ok)
    return idx[np.lexsort((idx, h[idx]))].astype(np.int64)


def _kappa_ok(h, kappa, visited):
    ok = np.isfinite(h) & (h >= 0) & (h <= kappa)
    if visited is not None:
        ok &= np.asarray(visited, bool).reshape(-1)
    return ok


def kappa_node_mask(hops, kappa: int, max_kappa_nodes: int, *, visited=None,
                    where: str | None = None) -> tuple[np.ndarray, np.ndarray]:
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


def node_cells(node_positions, agent_position, agent_heading: float, *, map_scale: int,
               cell_size: float, where: str | None = None) -> tuple[np.ndarray, np.ndarray]:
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
        raise DataError(f"{_prefix(where)}node_positions {nodes.shape} / agent_position "
                        f"{agent.shape} must be [C, 3] / [3]")
    if not (np.isfinite(nodes).all() and np.isfinite(agent).all()
            and math.isfinite(agent_heading)):
        raise DataError(f"{_prefix(where)}node positions, agent position or heading are not "
                        "finite")
    fwd, right, _ = geometry.egocentric(nodes, agent, agent_heading)
    lim = (map_scale + 2) * cell_size
    row, col = geometry.cell_of(np.clip(fwd, -lim, lim), np.clip(right, -lim, lim), map_scale,
                                cell_size)
    return np.clip(row, 0, map_scale - 1), np.clip(col, 0, map_scale - 1)


def node_cell_index(node_positions, agent_position, agent_heading: float, *, map_scale: int,
                    cell_size: float, where: str | None = None) -> np.ndarray:
    """Flat cell index ``row * S + col`` [C] of :func:`node_cells` (numpy, int64)."""
    row, col = node_cells(node_positions, agent_position, agent_heading, map_scale=map_scale,
                          cell_size=cell_size, where=where)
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


# ---------------------------------------------------------------------------------------------
# jax.numpy twins (online, on device): static shapes, node masks, no value checks.


def lift_jax(depth, view_headings, positions):
    """jax twin of :func:`lift` (float32): world points [K, V, G, G, 3]."""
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


# float32 elements per scatter step on CPU, over the whole batch (~2.4 MB): XLA's CPU scatter
# reads its update rows slowly from DRAM (~1.5 ns per element, 4-9x the copy-bandwidth floor),
# so the features are streamed through cache chunk by chunk instead (then ~1.3-2x the floor,
# see benchmarks/bench_metric.py). Other backends do one scatter.
_CPU_CHUNK_FLOATS = 600_000


def _sum_rows(feats, ids, num_segments: int):
    """float32 segment sums per map: rows [B, N, D] by ``ids`` [B, N] in ``[0, num_segments)``.

    The batch axis is never sliced, so a batch sharded over devices stays local to each device.
    """
    b, n, d = feats.shape

    def scatter(acc, rows, idx):  # [B, M, D] += rows [B, T, D] at idx [B, T]
        return jax.vmap(lambda a, r, i: a.at[i].add(r.astype(jnp.float32),
                                                    mode="promise_in_bounds"))(acc, rows, idx)

    def one_scatter(feats, ids):
        return scatter(jnp.zeros((b, num_segments, d), jnp.float32), feats, ids)

    def chunked(feats, ids):
        t = max(32, _CPU_CHUNK_FLOATS // (d * b))
        steps = n // t

        def body(i, acc):
            return scatter(acc, jax.lax.dynamic_slice_in_dim(feats, i * t, t, axis=1),
                           jax.lax.dynamic_slice_in_dim(ids, i * t, t, axis=1))

        acc = jnp.zeros((b, num_segments, d), jnp.float32)
        if steps:
            acc = jax.lax.fori_loop(0, steps, body, acc)
        if steps * t < n:
            acc = scatter(acc, feats[:, steps * t:], ids[:, steps * t:])
        return acc

    return jax.lax.platform_dependent(feats, ids, cpu=chunked, default=one_scatter)


def _maps_jax(grid_feats, depth, view_headings, positions, agent_position, agent_heading,
              node_mask, semantics, map_scale, cell_size, height_threshold):
    """Batched core: leading axis B on every input; one scatter for the whole batch."""
    s = map_scale
    m = s * s
    b, k, v, g = grid_feats.shape[:4]
    d = grid_feats.shape[-1]
    p = k * v * g * g
    depth = jnp.asarray(depth, jnp.float32)  # [B, K, V, G, G]
    valid = (jnp.asarray(node_mask, bool)[:, :, None, None, None] & (depth > 0)
             & jnp.isfinite(depth))

    def cells_one(depth, valid, headings, positions, agent_position, agent_heading):
        rel = (jnp.asarray(positions, jnp.float32)
               - jnp.asarray(agent_position, jnp.float32))  # relative: float32 precision
        points = lift_jax(jnp.where(valid, depth, 0.0), headings, rel)  # [K, V, G, G, 3]
        ok = valid & jnp.isfinite(points).all(axis=-1)
        return _cells_jax(points, jnp.asarray(agent_heading, jnp.float32), s, cell_size,
                          height_threshold, ok).reshape(p)

    cells = jax.vmap(cells_one)(depth, valid, view_headings, positions, agent_position,
                                agent_heading)  # [B, P] in [0, m]
    sums = _sum_rows(jnp.asarray(grid_feats).reshape(b, p, d), cells, m + 1)[:, :m]
    counts = jax.vmap(lambda c: jnp.zeros((m + 1,), jnp.int32).at[c].add(
        1, mode="promise_in_bounds"))(cells)[:, :m]
    means = sums / jnp.maximum(counts, 1).astype(jnp.float32)[..., None]
    out = (means.reshape(b, s, s, d), counts.reshape(b, s, s))
    if semantics is not None:
        cls = jnp.asarray(semantics).reshape(b, p).astype(jnp.int32)
        ok = (cells < m) & (cls >= 1) & (cls <= NUM_CLASSES)
        bins = jnp.where(ok, cells * NUM_CLASSES + cls - 1, m * NUM_CLASSES)  # [B, P]
        labels = jax.vmap(lambda i: jnp.zeros((m * NUM_CLASSES + 1,), bool).at[i].set(
            True, mode="promise_in_bounds"))(bins)
        out += (labels[:, :-1].reshape(b, s, s, NUM_CLASSES),)
    return out


def build_metric_map_jax(grid_feats, depth, view_headings, positions, agent_position,
                         agent_heading, node_mask=None, *, map_scale: int = 21,
                         cell_size: float = 0.5, height_threshold: float = 0.5, semantics=None):
    """jax twin of :func:`build_metric_map` for one sample (jit-able and vmap-able).

    For batches prefer :func:`build_metric_maps_jax` (one scatter for the whole batch; a vmap
    of this function is correct but slower on CPU).

    Args:
      grid_feats: [K, 12, G, G, D] any float dtype (float32 accumulation).
      depth: [K, 12, G, G] planar metres; <= 0 or non-finite pixels are dropped.
      view_headings: [K, 12] radians.
      positions: [K, 3].
      agent_position: [3].
      agent_heading: scalar radians.
      node_mask: bool [K] (None = all); False nodes (padding) contribute nothing.
      map_scale, cell_size, height_threshold: static, as in :func:`build_metric_map`.
      semantics: optional int [K, 12, G, G] mpcat40 ids.

    Returns:
      ``(features f32 [S, S, D], counts int32 [S, S])`` (+ ``labels bool [S, S, 40]``).

    Memory: the features are read in place (cast to float32 chunk by chunk on CPU) into
    ``S * S + 1`` accumulator rows (the last one collects dropped points); no [P, S * S]
    one-hot is formed.
    """
    k = grid_feats.shape[0]
    if node_mask is None:
        node_mask = jnp.ones((k,), bool)
    add = lambda x: None if x is None else jnp.asarray(x)[None]
    out = _maps_jax(add(grid_feats), add(depth), add(view_headings), add(positions),
                    add(agent_position), add(agent_heading), add(node_mask), add(semantics),
                    map_scale, cell_size, height_threshold)
    return tuple(o[0] for o in out)


@functools.partial(jax.jit, static_argnames=("map_scale", "cell_size", "height_threshold"))
def build_metric_maps_jax(grid_feats, depth, view_headings, positions, agent_position,
                          agent_heading, node_mask, *, map_scale: int = 21,
                          cell_size: float = 0.5, height_threshold: float = 0.5,
                          semantics=None):
    """Jitted batch of :func:`build_metric_map_jax` over a leading axis B.

    Args:
      grid_feats: [B, K, 12, G, G, D]; depth [B, K, 12, G, G]; view_headings [B, K, 12];
        positions [B, K, 3]; agent_position [B, 3]; agent_heading [B]; node_mask bool [B, K];
        semantics optional int [B, K, 12, G, G]. K = max_kappa_nodes (static).

    Returns:
      ``(features f32 [B, S, S, D], counts int32 [B, S, S])`` (+ ``labels bool [B, S, S, 40]``).
    """
    return _maps_jax(grid_feats, depth, view_headings, positions, agent_position, agent_heading,
                     node_mask, semantics, map_scale, cell_size, height_threshold)


def kappa_node_mask_jax(hops, kappa, max_kappa_nodes: int, visited=None):
    """jax twin of :func:`kappa_node_mask` (no check of the current node; jit with
    ``max_kappa_nodes`` static; ``kappa`` may be traced).

    Returns:
      (indices int32 [max_kappa_nodes], mask bool [max_kappa_nodes]).
    """
    h = jnp.asarray(hops, jnp.float32).reshape(-1)
    n = h.shape[0]
    ok = jnp.isfinite(h) & (h >= 0) & (h <= kappa)
    if visited is not None:
        ok &= jnp.asarray(visited, bool).reshape(-1)
    key = jnp.where(ok, h, jnp.inf)
    if n < max_kappa_nodes:
        key = jnp.concatenate([key, jnp.full((max_kappa_nodes - n,), jnp.inf)])
        ok = jnp.concatenate([ok, jnp.zeros((max_kappa_nodes - n,), bool)])
    order = jnp.argsort(key, stable=True)[:max_kappa_nodes].astype(jnp.int32)
    mask = ok[order]
    return jnp.where(mask, order, order[0]), mask


def node_cells_jax(node_positions, agent_position, agent_heading, *, map_scale: int,
                   cell_size: float):
    """jax twin of :func:`node_cells`: (rows int32 [C], cols int32 [C]) clamped to the map."""
    d = (jnp.asarray(node_positions, jnp.float32).reshape(-1, 3)
         - jnp.asarray(agent_position, jnp.float32))
    h = jnp.asarray(agent_heading, jnp.float32)
    fwd = d[:, 0] * jnp.sin(h) + d[:, 1] * jnp.cos(h)
    right = d[:, 0] * jnp.cos(h) - d[:, 1] * jnp.sin(h)
    c = map_scale // 2
    lim = float(c + 1)
    fr = jnp.clip(jnp.floor(fwd / cell_size + 0.5), -lim, lim).astype(jnp.int32)
    fc = jnp.clip(jnp.floor(right / cell_size + 0.5), -lim, lim).astype(jnp.int32)
    return jnp.clip(c - fr, 0, map_scale - 1), jnp.clip(c + fc, 0, map_scale - 1)


def node_cell_index_jax(node_positions, agent_position, agent_heading, *, map_scale: int,
                        cell_size: float):
    """jax twin of :func:`node_cell_index`: flat indices int32 [C]."""
    row, col = node_cells_jax(node_positions, agent_position, agent_heading,
                              map_scale=map_scale, cell_size=cell_size)
    return flat_index(row, col, map_scale)


def navigability_jax(cand_cells, map_scale: int, cand_mask=None):
    """jax twin of :func:`navigability`: float32 [S, S] (1 at centre and candidate cells)."""
    cells = jnp.asarray(cand_cells, jnp.int32).reshape(-1)
    m = map_scale * map_scale
    if cand_mask is not None:
        cells = jnp.where(jnp.asarray(cand_mask, bool).reshape(-1), cells, m)
    out = jnp.zeros((m + 1,), jnp.float32).at[cells].set(1.0, mode="drop")
    out = out.at[centre_index(map_scale)].set(1.0)
    return out[:m].reshape(map_scale, map_scale)
