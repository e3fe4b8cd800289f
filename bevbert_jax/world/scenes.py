"""Navigation graphs: Matterport3D ``{scan}_connectivity.json`` -> :class:`NavGraph`.

A graph holds the *included* viewpoints of one scan, the undirected edges given by
``unobstructed`` between included nodes, weighted by the Euclidean distance between camera
positions (``pose[3], pose[7], pose[11]``), and the camera heights. All-pairs shortest-path
distances and predecessors are computed once per graph (scipy.sparse.csgraph) and cached.

Navigable candidates of a node come from the graph alone (no simulator): for each neighbour its
heading and elevation relative to the agent, its distance, and the index (0..35) of the
panorama view that looks at it, all with the conventions of :mod:`bevbert_jax.geometry`.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from bevbert_jax import geometry
from bevbert_jax.errors import DataError


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour seen from a node facing ``heading``."""

    viewpoint: str
    index: int  # node index in the graph
    rel_heading: float  # radians, wrapped to [-pi, pi), relative to the agent heading
    rel_elevation: float  # radians, up positive
    abs_heading: float  # radians in [0, 2 pi)
    distance: float  # metres
    view_index: int  # 0..35, the panorama view that looks at it


def all_pairs_shortest_paths(num_nodes: int, edges, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs shortest paths of an undirected graph (Dijkstra, scipy.sparse.csgraph).

    Args:
      num_nodes: ``n``; nodes are ``0 .. n - 1``.
      edges: ``[E, 2]`` node index pairs (either direction; each is used both ways).
      weights: ``[E]`` edge lengths; ``None`` counts hops (every edge 1). A zero-length edge
        still connects (it is given 1e-9).

    Returns:
      ``(dist [n, n], pred [n, n])``: distances (``inf`` where disconnected) and predecessors
      (``pred[i, j]`` is the node before ``j`` on a shortest path from ``i``; -9999 where none).
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(e):
        w = np.ones(len(e)) if weights is None else np.maximum(np.asarray(weights, float), 1e-9)
        mat = csr_matrix(
            (
                np.concatenate([w, w]),
                (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])),
            ),
            shape=(num_nodes, num_nodes),
        )
    else:
        mat = csr_matrix((num_nodes, num_nodes))
    return shortest_path(mat, method="D", directed=False, return_predecessors=True)


@dataclass
class NavGraph:
    """The navigation graph of one scan (included nodes only).

    Attributes:
      scan: scan id.
      ids: viewpoint ids; node ``i`` is ``ids[i]`` (order of the connectivity file).
      positions: camera positions [N, 3] in metres.
      heights: camera height above the floor [N] in metres.
      edges: undirected edges [E, 2] with ``i < j``.
      weights: Euclidean edge lengths [E].
    """

    scan: str
    ids: list[str]
    positions: np.ndarray  # [N, 3]
    heights: np.ndarray  # [N]
    edges: np.ndarray  # [E, 2]
    weights: np.ndarray  # [E]
    source: str = ""
    index: dict[str, int] = field(init=False, repr=False)
    _neighbors: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.index = {vp: i for i, vp in enumerate(self.ids)}
        n = len(self.ids)
        nbrs: list[list[int]] = [[] for _ in range(n)]
        for a, b in self.edges:
            nbrs[a].append(int(b))
            nbrs[b].append(int(a))
        self._neighbors = [np.array(sorted(x), dtype=np.int64) for x in nbrs]
        self._edge_set = {(int(a), int(b)) for a, b in self.edges}

    # ---- lookup ---------------------------------------------------------------------------
    @property
    def num_nodes(self) -> int:
        return len(self.ids)

    def node(self, vp: str) -> int:
        """Index of viewpoint ``vp``; DataError if it is not an included node of this scan."""
        try:
            return self.index[vp]
        except KeyError:
            raise DataError(
                f"viewpoint {vp!r} is not an included node of scan {self.scan}"
                f"{' (' + self.source + ')' if self.source else ''}"
            ) from None

    def __contains__(self, vp: str) -> bool:
        return vp in self.index

    def neighbors(self, vp: str) -> list[str]:
        """Viewpoints adjacent to ``vp``."""
        return [self.ids[j] for j in self._neighbors[self.node(vp)]]

    def neighbor_indices(self, i: int) -> np.ndarray:
        return self._neighbors[i]

    def has_edge(self, a: str, b: str) -> bool:
        i, j = self.index.get(a), self.index.get(b)
        if i is None or j is None:
            return False
        return (min(i, j), max(i, j)) in self._edge_set

    def position(self, vp: str) -> np.ndarray:
        return self.positions[self.node(vp)]

    # ---- shortest paths -------------------------------------------------------------------
    @functools.cached_property
    def _apsp(self) -> tuple[np.ndarray, np.ndarray]:
        return all_pairs_shortest_paths(self.num_nodes, self.edges, self.weights)

    @property
    def distances(self) -> np.ndarray:
        """All-pairs shortest-path distances [N, N] in metres (inf where disconnected)."""
        return self._apsp[0]

    @property
    def predecessors(self) -> np.ndarray:
        """Shortest-path predecessor matrix [N, N] (-9999 where none)."""
        return self._apsp[1]

    def distance(self, a: str, b: str) -> float:
        """Shortest-path distance between two viewpoints in metres."""
        return float(self.distances[self.node(a), self.node(b)])

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoints on a shortest path from ``a`` to ``b``, both included."""
        return [self.ids[k] for k in self.shortest_path_indices(self.node(a), self.node(b))]

    def shortest_path_indices(self, i: int, j: int) -> list[int]:
        if i == j:
            return [i]
        pred = self.predecessors
        if pred[i, j] < 0:
            raise DataError(
                f"no path between {self.ids[i]} and {self.ids[j]} in scan "
                f"{self.scan}: they are in different connected components"
            )
        out = [j]
        while out[-1] != i:
            out.append(int(pred[i, out[-1]]))
        return out[::-1]

    @functools.cached_property
    def hops(self) -> np.ndarray:
        """All-pairs hop counts [N, N] (number of edges on the fewest-edge path)."""
        return all_pairs_shortest_paths(self.num_nodes, self.edges)[0]

    def path_length(self, path: Sequence[str]) -> float:
        """Sum of edge lengths along ``path``; DataError if a step is not a graph edge."""
        total = 0.0
        for a, b in zip(path[:-1], path[1:]):
            if a == b:
                continue
            if not self.has_edge(a, b):
                raise DataError(f"{a} -> {b} is not an edge of scan {self.scan}")
            total += float(np.linalg.norm(self.position(a) - self.position(b)))
        return total

    def bad_steps(self, path: Sequence[str]) -> list[tuple[int, str, str]]:
        """Steps ``(k, a, b)`` of ``path`` that are not edges (or name unknown viewpoints)."""
        bad = []
        for k, vp in enumerate(path):
            if vp not in self.index:
                bad.append((k, vp, vp))
        for k, (a, b) in enumerate(zip(path[:-1], path[1:])):
            if a != b and a in self.index and b in self.index and not self.has_edge(a, b):
                bad.append((k, a, b))
        return bad

    # ---- candidates -----------------------------------------------------------------------
    def candidates(self, vp: str, heading: float = 0.0) -> list[Candidate]:
        """Navigable neighbours of ``vp`` for an agent facing ``heading`` (radians).

        The view index is the panorama view whose centre is nearest to the neighbour's absolute
        heading and elevation (from the camera position of ``vp`` to that of the neighbour).
        """
        i = self.node(vp)
        nb = self._neighbors[i]
        if len(nb) == 0:
            return []
        d = self.positions[nb] - self.positions[i]
        abs_h = geometry.heading_of(d)
        elev = geometry.elevation_of(d)
        dist = np.linalg.norm(d, axis=-1)
        rel = geometry.wrap_angle(abs_h - heading)
        views = geometry.view_index(abs_h, elev)
        return [
            Candidate(
                self.ids[j],
                int(j),
                float(rel[k]),
                float(elev[k]),
                float(abs_h[k]),
                float(dist[k]),
                int(views[k]),
            )
            for k, j in enumerate(nb)
        ]


def path_ends(graph: NavGraph, start: int, lo: int, hi: int) -> np.ndarray:
    """The nodes (ascending) other than ``start`` whose shortest path (by length) from
    ``start`` has ``lo``..``hi`` edges: where an expert path of that many edges from ``start``
    can end (the synthetic world draws its paths among them)."""
    hops = graph.hops[start]
    near = np.flatnonzero((hops >= lo) & (hops <= hi))
    ends = [
        int(j)
        for j in near
        if j != start and lo <= len(graph.shortest_path_indices(start, int(j))) - 1 <= hi
    ]
    return np.array(ends, dtype=np.int64)


def parse_connectivity(data: list, scan: str, source: str = "") -> NavGraph:
    """Builds a NavGraph from the parsed JSON list of a connectivity file."""
    where = source or f"connectivity of {scan}"
    if not isinstance(data, list) or not data:
        raise DataError(f"{where}: expected a non-empty JSON list of viewpoints")
    required = ("image_id", "pose", "included", "unobstructed")
    for k, item in enumerate(data):
        if not isinstance(item, dict):
            raise DataError(f"{where}: entry {k} is not an object")
        missing = [r for r in required if r not in item]
        if missing:
            raise DataError(
                f"{where}: entry {k} ({item.get('image_id', '?')}) lacks "
                f"{', '.join(missing)}; is this a Matterport connectivity file?"
            )
        if len(item["unobstructed"]) != len(data):
            raise DataError(
                f"{where}: entry {k} ({item['image_id']}) has "
                f"{len(item['unobstructed'])} 'unobstructed' flags for "
                f"{len(data)} viewpoints"
            )
        if len(item["pose"]) != 16:
            raise DataError(
                f"{where}: entry {k} ({item['image_id']}) has a pose of "
                f"{len(item['pose'])} numbers, expected 16 (row-major 4x4)"
            )
    included = [k for k, item in enumerate(data) if item["included"]]
    remap = {k: i for i, k in enumerate(included)}
    ids = [data[k]["image_id"] for k in included]
    if len(set(ids)) != len(ids):
        raise DataError(f"{where}: duplicated image_id")
    positions = np.array(
        [geometry.position_from_pose(data[k]["pose"]) for k in included], dtype=np.float64
    ).reshape(-1, 3)
    if not np.all(np.isfinite(positions)):
        raise DataError(f"{where}: non-finite camera position")
    heights = np.array([float(data[k].get("height", 0.0)) for k in included], dtype=np.float64)
    edges = set()
    for k in included:
        flags = data[k]["unobstructed"]
        for j, ok in enumerate(flags):
            if ok and j != k and j in remap:
                a, b = remap[k], remap[j]
                edges.add((min(a, b), max(a, b)))
    e = np.array(sorted(edges), dtype=np.int64).reshape(-1, 2)
    w = np.linalg.norm(positions[e[:, 0]] - positions[e[:, 1]], axis=-1) if len(e) else np.zeros(0)
    return NavGraph(
        scan=scan, ids=ids, positions=positions, heights=heights, edges=e, weights=w, source=source
    )


def connectivity_path(directory: str | os.PathLike, scan: str) -> Path:
    return Path(directory) / f"{scan}_connectivity.json"


def load_graph(directory: str | os.PathLike, scan: str) -> NavGraph:
    """Loads ``{directory}/{scan}_connectivity.json``."""
    path = connectivity_path(directory, scan)
    if not path.is_file():
        if not Path(directory).is_dir():
            raise DataError(
                f"connectivity folder {directory} does not exist; pass the folder "
                "holding {scan}_connectivity.json files (--connectivity)"
            )
        raise DataError(
            f"unknown scan {scan!r}: {path} does not exist (known scans: "
            f"{len(list_scans(directory))} in {directory})"
        )
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path} is not valid JSON ({e}); re-download or regenerate it") from None
    return parse_connectivity(data, scan, source=str(path))


def list_scans(directory: str | os.PathLike) -> list[str]:
    """Scan ids with a connectivity file in ``directory``, sorted."""
    suffix = "_connectivity.json"
    return sorted(p.name[: -len(suffix)] for p in Path(directory).glob(f"*{suffix}"))


class Scenes:
    """Lazily loaded, cached graphs of every scan in a connectivity folder."""

    def __init__(self, directory: str | os.PathLike, scans: Iterable[str] | None = None):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise DataError(
                f"connectivity folder {self.directory} does not exist; pass the "
                "folder holding {scan}_connectivity.json files"
            )
        self.scans = list(scans) if scans is not None else list_scans(self.directory)
        self._graphs: dict[str, NavGraph] = {}

    def __getitem__(self, scan: str) -> NavGraph:
        g = self._graphs.get(scan)
        if g is None:
            g = self._graphs[scan] = load_graph(self.directory, scan)
        return g

    def __contains__(self, scan: str) -> bool:
        return scan in self._graphs or connectivity_path(self.directory, scan).is_file()

    def __iter__(self):
        return iter(self.scans)

    def __len__(self) -> int:
        return len(self.scans)


def to_connectivity(
    ids: Sequence[str],
    positions: np.ndarray,
    edges: Iterable[tuple[int, int]],
    heights: Sequence[float] | None = None,
    headings: Sequence[float] | None = None,
) -> list[dict]:
    """Writes a graph back out in the Matterport connectivity format (for synthetic worlds).

    ``visible`` is set equal to ``unobstructed``; poses are camera-to-world for a level camera
    looking along ``headings`` (0 when omitted), with Matterport's pose axes (x right, y down,
    z forward), so a skybox written for the pose is read as Matterport's are.
    """
    n = len(ids)
    adj = np.zeros((n, n), dtype=bool)
    for a, b in edges:
        adj[a, b] = adj[b, a] = True
    out = []
    for i in range(n):
        h = 0.0 if headings is None else float(headings[i])
        c, s = np.cos(h), np.sin(h)
        x, y, z = (float(v) for v in positions[i])
        # columns: right (c, -s, 0), down (0, 0, -1), forward (s, c, 0)
        pose = [c, 0.0, s, x, -s, 0.0, c, y, 0.0, -1.0, 0.0, z, 0.0, 0.0, 0.0, 1.0]
        out.append(
            dict(
                image_id=ids[i],
                pose=pose,
                included=True,
                visible=[bool(v) for v in adj[i]],
                unobstructed=[bool(v) for v in adj[i]],
                height=float(heights[i]) if heights is not None else 1.5,
            )
        )
    return out
