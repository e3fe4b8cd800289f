"""The topological map of a walked path (paper Sec. 3.1), offline and online with one class.

:class:`TopoMap` is updated one decision step at a time with :meth:`TopoMap.step` (online
navigation) or built from an expert-path prefix with :meth:`TopoMap.from_path` (offline
pre-training data), which just calls ``step`` along the path, so both uses give the same map.

Nodes and slots
  Slot 0 is the zero 'stop' node, linked to all. Real nodes take slots 1, 2, ... in the order
  in which the agent first observes them (the start node, then each step's new candidates in
  the order given) and keep their slot for the whole episode, so an online policy can refer to
  a node by its slot across steps. A node is *visited* once the agent has stood on it, the
  *current* node is where it stands now (also visited), and a *ghost* is a navigable node seen
  from a visited node but never stood on. (The reference orders visited nodes before ghosts;
  the topo encoder has no positional order, so only the slots differ.)

Node features (index/weight tables, the model computes the means on device)
  The pano tokens of step ``t`` occupy ``t * (V + O) ... t * (V + O) + V + O - 1`` of the
  flattened ``[T * (V + O)]`` token axis (``V = maps.max_views``, ``O`` objects per step);
  view ``v`` (panorama index 0..35) is token ``v`` of its step, objects follow at ``V + o``.
  A visited node averages all real tokens (36 views + that step's objects) of its *latest*
  visit (the reference rewrites a revisited node); a ghost averages the candidate-view tokens
  of every visited step that saw it (a ghost seen from two visited nodes averages those two
  views; seeing it again on a revisit counts again, as in the reference's running mean).
  Weights are ``1 / count``; the stop node and padding have weight 0.

Step ids
  1-based step of the latest visit (the current node holds the number of walked steps); 0 for
  ghosts, the stop node and padding.

Distances (``maps.gasa_distances``)
  The *agent's graph* has the map's nodes and only the edges the agent has observed: every
  (visited node, its navigable candidate) pair, weighted by the Euclidean distance of the two
  camera positions (the reference's ``FloydGraph``). Ghost-ghost edges are never observed.
  ``partial``: GASA distances and the distance/hop terms of the location feature are shortest
  paths on this agent's graph (what the reference's fine-tuning uses, and all a real agent can
  know). ``full``: they are shortest paths on the scan's whole navigation graph between the
  map's nodes (what the reference's pre-training uses; needs the scan graph). Planning and the
  kappa-order neighbourhood always use the agent's graph.

Location feature (7-d, the reference's ``get_gmap_pos_fts`` in DUET/BEVBert, written from its
formula): for node ``n`` seen from the current node ``c`` with agent heading ``h_c`` and
elevation 0, let ``d = p_n - p_c``, ``dh = heading(d) - h_c`` (heading clockwise from +y,
wrapped), ``de = elevation(d)``; the feature is ``[sin dh, cos dh, sin de, cos de, |d| / 30,
sp(c, n) / 30, hops(c, n) / 10]`` with ``sp`` the shortest-path length (metres) and ``hops``
the number of edges *on that shortest path* (not the fewest-edge count). The current node and
the stop node get ``dh = de = 0`` and zero distances: ``[0, 1, 0, 1, 0, 0, 0]`` (the
reference's degenerate ``arcsin(0)`` gives the current node ``-h_c``; we do not copy that).

Action spaces
  Global: the stop node and every ghost (visited nodes are masked: ``node_visited``). Local:
  the stop node and the current node's navigable candidates (visited or not), each mapped to
  its egocentric metric-map cell (``node_cell``; clamped into the map, several may share one).
  A chosen node that is not adjacent is reached along the shortest path on the agent's graph
  (:meth:`TopoMap.plan`).

Static shapes: arrays are padded to ``maps.max_nodes`` (incl. stop), ``maps.max_steps``,
``maps.max_views (+ objects)``; a walk that needs more raises DataError naming the key to raise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bevbert_jax import batch, geometry
from bevbert_jax.config import names as registry
from bevbert_jax.errors import DataError
from bevbert_jax.maps import metric
from bevbert_jax.world.scenes import Candidate, NavGraph, all_pairs_shortest_paths

STOP = 0  # slot of the stop node


@dataclass(frozen=True)
class Step:
    """One decision step of the walk: where the agent stood and what it saw."""

    slot: int  # node slot of the viewpoint
    viewpoint: str
    heading: float  # agent heading (radians) at this step
    candidates: tuple[Candidate, ...]
    cand_slots: tuple[int, ...]
    num_objects: int = 0


class TopoMap:
    """Topological map of one episode (see the module doc for every convention).

    Args:
      max_nodes: node slots incl. the stop node (``maps.max_nodes``).
      max_cands: navigable candidates per step (``maps.max_cands``).
      max_steps: walked steps (``maps.max_steps``).
      max_views: view tokens per step (``maps.max_views``, >= 36).
      max_objects: object tokens per step (0 without REVERIE objects).
      map_scale: metric-map cells per side, odd (for ``node_cell``).
      cell_size: metric-map cell size in metres.
      gasa_distances: ``'partial'`` (agent's graph) or ``'full'`` (scan graph; needs ``graph``).
      graph: the scan's navigation graph; gives node positions, and the distances for
        ``'full'``. Without it every ``step`` must pass the current position, and candidate
        positions are rebuilt from their heading, elevation and distance.
    """

    def __init__(
        self,
        *,
        max_nodes: int,
        max_cands: int,
        max_steps: int,
        max_views: int = 37,
        max_objects: int = 0,
        map_scale: int = 21,
        cell_size: float = 0.5,
        gasa_distances: str = "partial",
        graph: NavGraph | None = None,
    ):
        if max_views < geometry.NUM_VIEWS:
            raise ValueError(f"maps.max_views={max_views} must be >= {geometry.NUM_VIEWS}")
        if gasa_distances not in registry.GASA_DISTANCES:
            raise ValueError(f"maps.gasa_distances={gasa_distances!r}; use full or partial")
        if gasa_distances == "full" and graph is None:
            raise ValueError("maps.gasa_distances='full' needs the scan's NavGraph (graph=...)")
        self.max_nodes, self.max_cands, self.max_steps = max_nodes, max_cands, max_steps
        self.max_views, self.max_objects = max_views, max_objects
        self.map_scale, self.cell_size = map_scale, cell_size
        self.gasa_distances = gasa_distances
        self.graph = graph
        self.scan = graph.scan if graph is not None else ""
        self.vps: list[str] = [""]  # slot -> viewpoint ("" for stop)
        self.positions: list[np.ndarray] = [np.zeros(3)]
        self.slot: dict[str, int] = {}
        self.last_step: dict[int, int] = {}  # visited slot -> 0-based step of latest visit
        self.sightings: dict[int, list[tuple[int, int]]] = {}  # slot -> [(step, view index)]
        self.edges: dict[tuple[int, int], float] = {}  # observed edges (a < b) -> metres
        self.steps: list[Step] = []
        self._cache: dict[str, np.ndarray] = {}

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_config(cls, config, graph: NavGraph | None = None) -> TopoMap:
        """A map sized by ``config.maps`` (and ``model.max_objects`` when objects are used)."""
        p, m = config.maps, config.model
        objs = int(m.max_objects) if int(m.obj_feat_dim) > 0 else 0
        return cls(
            max_nodes=int(p.max_nodes),
            max_cands=int(p.max_cands),
            max_steps=int(p.max_steps),
            max_views=int(p.max_views),
            max_objects=objs,
            map_scale=int(p.map_scale),
            cell_size=float(p.cell_size),
            gasa_distances=str(p.gasa_distances),
            graph=graph,
        )

    @classmethod
    def from_path(
        cls,
        graph: NavGraph,
        path: Sequence[str],
        t: int | None = None,
        heading: float = 0.0,
        *,
        discrete_heading: bool = True,
        num_objects: Sequence[int] | None = None,
        **kwargs,
    ) -> TopoMap:
        """The map after walking ``path[: t + 1]`` (``t`` = index of the current node).

        The agent starts on ``path[0]`` facing ``heading``; arriving at ``path[k]`` it faces
        the heading of the panorama view of ``path[k - 1]`` that looks at ``path[k]``
        (``discrete_heading``, the simulator's and the reference's convention) or the exact
        heading of the move. Candidates at each node come from ``graph``.

        Args:
          graph: the scan's navigation graph.
          path: viewpoints of the path; every step (also after ``t``) must be a graph edge.
          t: index of the current node (default: the last).
          heading: start heading in radians.
          discrete_heading: snap arrival headings to 30-degree view headings.
          num_objects: object tokens observed at each step (default 0).
          **kwargs: the size arguments of :class:`TopoMap`.

        Returns:
          The map, with ``t + 1`` steps.
        """
        if not len(path):
            raise DataError(f"empty path in scan {graph.scan}")
        t = len(path) - 1 if t is None else int(t)
        if not 0 <= t < len(path):
            raise ValueError(f"t={t} outside the path of {len(path)} viewpoints")
        for k, a, b in graph.bad_steps(path):  # the whole path: later steps are targets
            if a == b:
                raise DataError(
                    f"scan {graph.scan}: viewpoint {a} (step {k} of the path) is "
                    "not an included node of the navigation graph"
                )
            raise DataError(
                f"scan {graph.scan}: path step {k} {a} -> {b} is not an edge of the "
                "navigation graph; fix the path or the connectivity file"
            )
        m = cls(graph=graph, **kwargs)
        h = float(heading)
        for k in range(t + 1):
            vp = path[k]
            if k > 0:
                prev = m.steps[-1]
                cand = next((c for c in prev.candidates if c.viewpoint == vp), None)
                if cand is None:  # a repeated viewpoint (staying put) keeps the heading
                    if vp != prev.viewpoint:
                        raise DataError(
                            f"scan {graph.scan}: {vp} is not a candidate of {prev.viewpoint}"
                        )
                else:
                    h = (
                        float(geometry.view_heading(cand.view_index))
                        if discrete_heading
                        else cand.abs_heading
                    )
            n_obj = 0 if num_objects is None else int(num_objects[k])
            m.step(vp, h, graph.candidates(vp, h), num_objects=n_obj)
        return m

    def _add_node(self, vp: str, position) -> int:
        s = self.slot.get(vp)
        if s is not None:
            return s
        if len(self.vps) >= self.max_nodes:
            raise DataError(
                f"scan {self.scan or '?'}: the topo map needs more than maps.max_nodes="
                f"{self.max_nodes} nodes (incl. stop) when adding viewpoint {vp}; raise "
                "maps.max_nodes"
            )
        s = len(self.vps)
        self.vps.append(vp)
        self.positions.append(np.asarray(position, dtype=np.float64))
        self.slot[vp] = s
        return s

    def step(
        self,
        vp: str,
        heading: float,
        candidates: Sequence[Candidate],
        position=None,
        num_objects: int = 0,
    ) -> int:
        """Moves the agent onto ``vp`` facing ``heading`` and adds what it observes there.

        Args:
          vp: the viewpoint the agent now stands on: the first step's start node, or a node
            already on the map (a candidate of an earlier step).
          heading: agent heading in radians.
          candidates: the navigable candidates of ``vp`` (e.g. ``graph.candidates(vp,
            heading)``), in the order their slots are assigned.
          position: camera position [3] of ``vp``; needed only without a graph.
          num_objects: object tokens of this step's panorama (REVERIE).

        Returns:
          The slot of ``vp``.
        """
        t = len(self.steps)
        where = f"scan {self.scan or '?'}, viewpoint {vp}"
        if t >= self.max_steps:
            raise DataError(
                f"{where}: the walk needs more than maps.max_steps="
                f"{self.max_steps} steps; raise maps.max_steps"
            )
        if len(candidates) > self.max_cands:
            raise DataError(
                f"{where}: {len(candidates)} navigable candidates exceed "
                f"maps.max_cands={self.max_cands}; raise maps.max_cands"
            )
        if not 0 <= num_objects <= self.max_objects:
            raise DataError(
                f"{where}: {num_objects} objects exceed model.max_objects={self.max_objects}"
            )
        if t > 0 and vp not in self.slot:
            raise DataError(
                f"{where}: the agent moved to a node that is not on its topo map "
                "(only observed nodes can be reached)"
            )
        if self.graph is not None:
            pos = self.graph.position(vp)
        elif position is not None:
            pos = np.asarray(position, dtype=np.float64)
        elif vp in self.slot:
            pos = self.positions[self.slot[vp]]
        else:
            raise DataError(f"{where}: TopoMap without a graph needs position= at the start")
        s = self._add_node(vp, pos)
        pos = self.positions[s]
        self.last_step[s] = t
        self.sightings.pop(s, None)  # a visited node uses its own views from now on
        slots = []
        for c in candidates:
            if self.graph is not None:
                cpos = self.graph.positions[c.index]
            else:
                cpos = pos + c.distance * geometry.direction(c.abs_heading, c.rel_elevation)
            cs = self._add_node(c.viewpoint, cpos)
            slots.append(cs)
            key = (min(s, cs), max(s, cs))
            self.edges[key] = float(np.linalg.norm(self.positions[cs] - pos))
            if cs not in self.last_step:
                seen = self.sightings.setdefault(cs, [])
                if len(seen) >= self.tokens_per_step:
                    raise DataError(
                        f"{where}: ghost {c.viewpoint} seen more than "
                        f"{self.tokens_per_step} times; raise maps.max_views"
                    )
                seen.append((t, int(c.view_index)))
        self.steps.append(
            Step(s, vp, float(heading), tuple(candidates), tuple(slots), int(num_objects))
        )
        self._cache.clear()
        return s

    # ---- queries --------------------------------------------------------------------------
    @property
    def tokens_per_step(self) -> int:
        """``V + O``: the stride of one step's tokens in the flattened pano-token axis."""
        return self.max_views + self.max_objects

    @property
    def num_nodes(self) -> int:
        """Real node slots incl. the stop node."""
        return len(self.vps)

    @property
    def current(self) -> int:
        """Slot of the current node."""
        if not self.steps:
            raise ValueError("the agent has not made a step yet")
        return self.steps[-1].slot

    @property
    def current_viewpoint(self) -> str:
        return self.steps[-1].viewpoint

    @property
    def heading(self) -> float:
        return self.steps[-1].heading

    def visited(self) -> list[int]:
        """Slots of visited nodes (incl. the current one), in slot order."""
        return sorted(self.last_step)

    def ghosts(self) -> list[int]:
        """Slots of ghost nodes, in slot order."""
        return [s for s in range(1, self.num_nodes) if s not in self.last_step]

    def global_actions(self) -> list[int]:
        """The global action space: the stop node and every ghost."""
        return [STOP] + self.ghosts()

    def local_actions(self) -> list[int]:
        """The local action space: the stop node and the current node's candidates."""
        return [STOP] + list(dict.fromkeys(self.steps[-1].cand_slots))

    def _agent_apsp(self) -> tuple[np.ndarray, np.ndarray]:
        if "agent_dist" not in self._cache:
            e = np.array(list(self.edges), dtype=np.int64).reshape(-1, 2) - 1  # slot s -> row s-1
            w = np.array(list(self.edges.values()), dtype=np.float64)
            d, p = all_pairs_shortest_paths(self.num_nodes - 1, e, w)
            self._cache["agent_dist"], self._cache["agent_pred"] = d, p
        return self._cache["agent_dist"], self._cache["agent_pred"]

    def agent_distances(self) -> np.ndarray:
        """Shortest-path distances [n, n] (metres) between real nodes on the agent's graph."""
        return self._agent_apsp()[0]

    def _agent_path(self, a: int, b: int) -> list[int]:
        """Slots on the agent-graph shortest path a -> b, both included."""
        d, pred = self._agent_apsp()
        if a == b:
            return [a]
        if not np.isfinite(d[a - 1, b - 1]):
            raise DataError(
                f"scan {self.scan or '?'}: no observed path from {self.vps[a]} to "
                f"{self.vps[b]} on the agent's graph"
            )
        out = [b - 1]
        while out[-1] != a - 1:
            out.append(int(pred[a - 1, out[-1]]))
        return [s + 1 for s in out[::-1]]

    def plan(self, target: str | int) -> list[str]:
        """Shortest path on the agent's graph from the current node to ``target``.

        Args:
          target: a viewpoint id or node slot on the map.

        Returns:
          The viewpoints to move through, excluding the current node and ending with the
          target (``[]`` when the target is the current node).
        """
        s = self.slot.get(target) if isinstance(target, str) else int(target)
        if s is None or not 1 <= s < self.num_nodes:
            raise DataError(
                f"scan {self.scan or '?'}: plan target {target!r} is not a node of the topo map"
            )
        return [self.vps[k] for k in self._agent_path(self.current, s)[1:]]

    def _graph_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pairwise distances [n, n], distance from current [n], hops from current [n])."""
        if "terms" in self._cache:
            return self._cache["terms"]
        c = self.current
        n = self.num_nodes - 1
        if self.gasa_distances == "full":
            gi = np.array([self.graph.node(v) for v in self.vps[1:]], dtype=np.int64)
            dist = self.graph.distances[np.ix_(gi, gi)]
            hops = np.array(
                [len(self.graph.shortest_path_indices(gi[c - 1], gi[j])) - 1 for j in range(n)],
                dtype=np.float64,
            )
        else:
            dist = self.agent_distances()
            hops = np.array(
                [len(self._agent_path(c, j + 1)) - 1 for j in range(n)], dtype=np.float64
            )
        out = (dist, dist[c - 1], hops)
        self._cache["terms"] = out
        return out

    def hop_orders(self) -> np.ndarray:
        """Edges on the agent-graph shortest path from the current node to each real node [n]."""
        c = self.current
        return np.array([len(self._agent_path(c, j)) - 1 for j in range(1, self.num_nodes)])

    def kappa_nodes(self, kappa: int, max_count: int | None = None) -> list[str]:
        """Visited nodes within ``kappa`` hops of the current node on the agent's graph.

        Hops are counted along the shortest (metric) path, as the reference does; the order
        and truncation are :func:`bevbert_jax.maps.metric.kappa_nodes`' (current node first,
        then by hops, then slot; beyond ``max_count`` = ``maps.max_kappa_nodes`` the furthest
        are dropped).
        """
        visited = np.zeros(self.num_nodes - 1, bool)
        visited[np.array(self.visited()) - 1] = True
        sel = metric.kappa_nodes(self.hop_orders(), kappa, visited=visited)
        if max_count is not None:
            sel = sel[:max_count]
        return [self.vps[int(j) + 1] for j in sel]

    def location_features(self, slots: Sequence[int] | None = None) -> np.ndarray:
        """The 7-d location features [len(slots), 7] of nodes relative to the current node."""
        slots = np.arange(self.num_nodes) if slots is None else np.asarray(list(slots), np.int64)
        c = self.current
        _, sp, hops = self._graph_terms()
        out = np.zeros((len(slots), batch.LOC_DIM), dtype=np.float32)
        other = (slots != STOP) & (slots != c)  # the stop node and the current one: all zero
        out[~other] = batch.location_feature(0.0, 0.0, 0.0, 0.0, 0.0)
        if other.any():  # one vectorised call (equal to the per-node one, tested)
            s = slots[other]
            rh, re, eu = geometry.relative_location(
                self.positions[c], self.heading, np.stack([self.positions[k] for k in s])
            )
            out[other] = batch.location_feature(rh, re, eu, sp[s - 1], hops[s - 1])
        return out

    def cells_of(self, slots: Sequence[int]) -> np.ndarray:
        """Flat egocentric metric-map cells [len(slots)] of nodes, clamped into the map."""
        if not len(slots):
            return np.zeros(0, np.int64)
        pos = np.stack([self.positions[s] for s in slots])
        return metric.node_cell_index(
            pos,
            self.positions[self.current],
            self.heading,
            map_scale=self.map_scale,
            cell_size=self.cell_size,
        )

    # ---- static-shape arrays --------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """The topo fields of :mod:`bevbert_jax.batch`, padded to ``max_nodes``.

        Returns ``node_view_idx``, ``node_view_w`` [N, V + O], ``node_step_ids``,
        ``node_mask``, ``node_visited`` [N], ``node_loc_fts`` [N, 7], ``node_dists`` [N, N]
        (metres), ``node_cell`` [N], ``map_nav`` [S, S] and ``map_start_loc_fts`` [7].
        """
        N, K, S = self.max_nodes, self.tokens_per_step, self.map_scale
        n = self.num_nodes
        idx = np.zeros((N, K), np.int32)  # [N, K]
        w = np.zeros((N, K), np.float32)  # [N, K]
        for s, t in self.last_step.items():
            st = self.steps[t]
            toks = list(range(geometry.NUM_VIEWS)) + [
                self.max_views + o for o in range(st.num_objects)
            ]
            idx[s, : len(toks)] = np.asarray(toks) + t * K
            w[s, : len(toks)] = 1.0 / len(toks)
        for s, seen in self.sightings.items():
            idx[s, : len(seen)] = [t * K + v for t, v in seen]
            w[s, : len(seen)] = 1.0 / len(seen)
        step_ids = np.zeros(N, np.int32)  # [N]
        visited = np.zeros(N, bool)  # [N]
        for s, t in self.last_step.items():
            step_ids[s] = t + 1
            visited[s] = True
        mask = np.arange(N) < n  # [N]
        loc = np.zeros((N, batch.LOC_DIM), np.float32)  # [N, 7]
        loc[:n] = self.location_features()
        dist, _, _ = self._graph_terms()
        dists = np.zeros((N, N), np.float32)  # [N, N]
        dists[1:n, 1:n] = dist
        if not np.all(np.isfinite(dists)):
            raise DataError(
                f"scan {self.scan or '?'}: the topo map has nodes with no path between them"
            )
        cell = np.full(N, -1, np.int32)  # [N]
        cand = list(self.steps[-1].cand_slots)
        cand_cells = self.cells_of(cand)
        cell[cand] = cand_cells
        cell[STOP] = metric.centre_index(S)
        nav = metric.navigability(cand_cells, S) > 0
        start = self.location_features([self.steps[0].slot])[0]
        return dict(
            node_view_idx=idx,
            node_view_w=w,
            node_step_ids=step_ids,
            node_mask=mask,
            node_visited=visited,
            node_loc_fts=loc,
            node_dists=dists,
            node_cell=cell,
            map_nav=nav,
            map_start_loc_fts=start,
        )

    def pano_directions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Absolute direction and type of every view token of the walked steps.

        A candidate's view carries the candidate's direction (heading from the agent to the
        node, its elevation) instead of the view centre's; when several candidates share a
        view, the one nearest the view centre in heading gives it (the others still reach
        the token through their ghost tables).

        Returns:
          (headings [t + 1, 36] radians, elevations [t + 1, 36] radians, nav types [t + 1, 36]
          int32: 1 for a candidate's view, 0 otherwise); view ``v`` is column ``v``.
        """
        views = np.arange(geometry.NUM_VIEWS)
        n = len(self.steps)
        h = np.tile(geometry.view_heading(views).astype(np.float64), (n, 1))
        e = np.tile(geometry.view_elevation(views).astype(np.float64), (n, 1))
        nav = np.zeros((n, geometry.NUM_VIEWS), np.int32)
        for t, st in enumerate(self.steps):
            best = np.full(geometry.NUM_VIEWS, np.inf)
            for c in st.candidates:
                v = int(c.view_index)
                off = abs(float(geometry.wrap_angle(c.abs_heading - geometry.view_heading(v))))
                if off < best[v]:
                    best[v] = off
                    h[t, v], e[t, v] = c.abs_heading, c.rel_elevation
                nav[t, v] = 1
        return h, e, nav

    def pano_arrays(
        self, view_angle_frame: str = "agent", angle_dim: int = 4
    ) -> dict[str, np.ndarray]:
        """Per-step view-token fields of :mod:`bevbert_jax.batch`: ``pano_angles`` [T, V, A],
        ``pano_nav_types`` and ``pano_mask`` [T, V] (view ``v`` is token ``v``; the features
        come from the observation store).

        ``view_angle_frame``: ``'agent'`` = headings relative to the agent heading at that
        step, ``'world'`` = absolute headings (see :meth:`pano_directions`).
        """
        h, e, nav = self.pano_directions()
        base = np.array([st.heading for st in self.steps])
        return pano_fields(
            h, e, nav, base, self.max_steps, self.max_views, view_angle_frame, angle_dim
        )

    def __repr__(self) -> str:
        kinds = ["stop"] + [
            "current" if s == self.current else ("visited" if s in self.last_step else "ghost")
            for s in range(1, self.num_nodes)
        ]
        nodes = ", ".join(f"{s}:{self.vps[s] or 'stop'}({k})" for s, k in enumerate(kinds))
        return f"TopoMap(scan={self.scan!r}, steps={len(self.steps)}, nodes=[{nodes}])"


def pano_fields(
    headings,
    elevations,
    nav,
    step_headings,
    max_steps: int,
    max_views: int,
    view_angle_frame: str = "agent",
    angle_dim: int = 4,
) -> dict[str, np.ndarray]:
    """Padded pano fields from :meth:`TopoMap.pano_directions` output (also used by loaders).

    Args:
      headings: absolute view-token headings [n, 36] (radians).
      elevations: view-token elevations [n, 36].
      nav: nav types [n, 36].
      step_headings: agent heading at each step [n].
      max_steps: ``T``; max_views: ``V``.
      view_angle_frame: ``'agent'`` (relative to the step's heading) or ``'world'``.
      angle_dim: ``A`` (a multiple of 4).

    Returns:
      ``pano_angles`` float32 [T, V, A], ``pano_nav_types`` int32 [T, V], ``pano_mask`` bool
      [T, V].
    """
    if view_angle_frame not in registry.VIEW_ANGLE_FRAMES:
        raise ValueError(f"maps.view_angle_frame={view_angle_frame!r}; use agent or world")
    h = np.asarray(headings, np.float64)
    n = h.shape[0]
    if view_angle_frame == "agent":
        h = h - np.asarray(step_headings, np.float64)[:, None]
    ang = np.zeros((max_steps, max_views, angle_dim), np.float32)
    ang[:n, : geometry.NUM_VIEWS] = geometry.angle_features(
        geometry.wrap_angle(h), elevations, angle_dim
    )
    types = np.zeros((max_steps, max_views), np.int32)
    types[:n, : geometry.NUM_VIEWS] = nav
    mask = np.zeros((max_steps, max_views), bool)
    mask[:n, : geometry.NUM_VIEWS] = True
    return dict(pano_angles=ang, pano_nav_types=types, pano_mask=mask)


def topo_kwargs(config) -> dict:
    """The :class:`TopoMap` size and convention arguments of a config (the batch layout's sizes,
    :func:`bevbert_jax.batch.sizes`, plus the map's cell size and GASA distances)."""
    s = batch.sizes(config)
    return dict(
        max_nodes=s["N"],
        max_cands=int(config.maps.max_cands),
        max_steps=s["T"],
        max_views=s["V"],
        max_objects=s["O"],
        map_scale=s["S"],
        cell_size=float(config.maps.cell_size),
        gasa_distances=str(config.maps.gasa_distances),
    )
