"""Viewpoints and the navigation graph of a synthetic house.

Viewpoints stand on walkable floor (inside a room, clear of walls and furniture): two at every
door (one on each side, so that an edge runs through the doorway), then Poisson-disk darts at
least ``viewpoint_spacing`` apart. Candidate edges join viewpoints at most ``max_edge_length``
apart whose straight segment clears every wall and piece of furniture by an agent radius and
passes through at most one doorway. The graph keeps a candidate edge unless a third
viewpoint, joined to both ends by candidate edges, lies in the edge's diametral disc (shrunk by
:data:`GRAPH_BETA`) -- a visibility-restricted Gabriel graph. It contains a minimum spanning
tree of the candidates, so it is connected whenever they are, and its degrees resemble
Matterport's (mean about 4, see ``benchmarks/bench_world.py``).
Viewpoints outside the largest connected component are dropped.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from bevbert_jax.synthetic.house import House

AGENT_RADIUS = 0.15  # an edge clears obstacles by this much (m)
VP_CLEARANCE = 0.35  # a viewpoint keeps this far from walls and furniture (m)
DOOR_OFFSETS = (0.7, 0.55, 0.9, 1.1)  # tried distances of door viewpoints from the wall (m)
GRAPH_BETA = 0.2  # witness disc radius as a fraction of half the edge length
DARTS_PER_M2 = 14


def floor_obstacles(house: House) -> np.ndarray:
    """Footprints [K, 4] (x0, y0, x1, y1) of everything standing on the floor."""
    rects = [house.walls[:, [0, 1, 3, 4]][house.walls[:, 2] < 0.5]]
    for o in house.objects:
        if o.cyl is not None:
            if o.cyl[3] < 0.5:
                rects.append(np.array([o.footprint]))
            continue
        b = np.array(o.boxes)
        b = b[b[:, 2] < 0.5]
        if len(b):
            rects.append(b[:, [0, 1, 3, 4]])
    return np.concatenate(rects, 0) if rects else np.zeros((0, 4))


def _point_free(pts: np.ndarray, rects: np.ndarray, clearance: float) -> np.ndarray:
    """Whether each point [P, 2] is at least ``clearance`` from every rect [K, 4]."""
    dx = np.maximum(
        np.maximum(rects[None, :, 0] - pts[:, None, 0], pts[:, None, 0] - rects[None, :, 2]), 0.0
    )
    dy = np.maximum(
        np.maximum(rects[None, :, 1] - pts[:, None, 1], pts[:, None, 1] - rects[None, :, 3]), 0.0
    )
    return (np.hypot(dx, dy) >= clearance).all(-1)


def segments_clear(a: np.ndarray, b: np.ndarray, rects: np.ndarray, inflate: float) -> np.ndarray:
    """Whether each segment a[k] -> b[k] ([K, 2] each) misses every rect inflated by ``inflate``.

    Slab test in 2-D: the segment ``a + t (b - a)``, t in [0, 1], hits a rect when the entry
    parameter is at most the exit parameter and the overlap meets [0, 1].
    """
    if len(a) == 0:
        return np.zeros(0, bool)
    r = rects + np.array([-inflate, -inflate, inflate, inflate])
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)  # [K, 2]
        t0 = (r[None, :, 0:2] - a[:, None, :]) * inv[:, None, :]  # [K, M, 2]
        t1 = (r[None, :, 2:4] - a[:, None, :]) * inv[:, None, :]
    tnear = np.minimum(t0, t1).max(-1)
    tfar = np.maximum(t0, t1).min(-1)
    hit = (tnear <= tfar) & (tfar >= 0.0) & (tnear <= 1.0)
    return ~hit.any(-1)


def sample_viewpoints(
    rng: np.random.Generator, house: House, spacing: float, max_viewpoints: int
) -> tuple[np.ndarray, np.ndarray]:
    """Viewpoint floor positions [N, 2] and their rooms [N]."""
    obst = floor_obstacles(house)
    objs = obst[len(house.walls[house.walls[:, 2] < 0.5]) :]
    pts: list[np.ndarray] = []
    rooms: list[int] = []

    def ok(p, room, min_dist):
        x0, y0, x1, y1 = house.rooms[room].inner
        m = VP_CLEARANCE
        if not (x0 + m <= p[0] <= x1 - m and y0 + m <= p[1] <= y1 - m):
            return False
        if len(objs) and not _point_free(p[None], objs, VP_CLEARANCE)[0]:
            return False
        if pts and np.min(np.linalg.norm(np.array(pts) - p, axis=1)) < min_dist:
            return False
        return True

    for d in house.doors:
        u = np.array(d.centre)
        normal = np.array([0.0, 1.0]) if d.axis == "y" else np.array([1.0, 0.0])
        for room in d.rooms:
            if len(pts) >= max_viewpoints:
                break
            c = house.rooms[room].centre
            sgn = 1.0 if np.dot(c - u, normal) > 0 else -1.0
            for off in DOOR_OFFSETS:
                p = u + sgn * off * normal
                if ok(p, room, 0.8 * spacing):
                    pts.append(p)
                    rooms.append(room)
                    break
    for room in house.rooms:
        x0, y0, x1, y1 = room.inner
        m = VP_CLEARANCE
        if x1 - x0 <= 2 * m or y1 - y0 <= 2 * m:
            continue
        n = max(8, int(room.area * DARTS_PER_M2))
        darts = np.stack([rng.uniform(x0 + m, x1 - m, n), rng.uniform(y0 + m, y1 - m, n)], -1)
        placed = 0
        for p in darts:
            if len(pts) >= max_viewpoints:
                break
            if ok(p, room.index, spacing):
                pts.append(p)
                rooms.append(room.index)
                placed += 1
        if placed == 0 and len(pts) < max_viewpoints and not any(r == room.index for r in rooms):
            for p in darts:  # a small room still gets one viewpoint if it has free floor
                if ok(p, room.index, 0.6 * spacing):
                    pts.append(p)
                    rooms.append(room.index)
                    break
    return np.array(pts, np.float64).reshape(-1, 2), np.array(rooms, np.int64)


def rooms_crossed(house: House, a: np.ndarray, b: np.ndarray, step: float = 0.1) -> np.ndarray:
    """Number of room changes along each segment a[k] -> b[k] ([K, 2] each) [K]."""
    if len(a) == 0:
        return np.zeros(0, np.int64)
    n = max(2, int(np.max(np.linalg.norm(b - a, axis=-1)) / step) + 1)
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    rooms = house.room_at(a[:, None] * (1 - t) + b[:, None] * t)  # [K, n]
    return (np.diff(rooms, axis=1) != 0).sum(1)


def build_edges(
    pos: np.ndarray,
    obstacles: np.ndarray,
    max_edge_length: float,
    beta: float = GRAPH_BETA,
    house: House | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Navigation edges [E, 2] (i < j) among floor positions [N, 2] and the candidate matrix.

    With ``house``, an edge may pass through at most one doorway (as a walker would stop in
    the hallway rather than cross it and a second door in one step).
    """
    n = len(pos)
    iu, ju = np.triu_indices(n, 1)
    dist = np.linalg.norm(pos[iu] - pos[ju], axis=-1)
    near = dist <= max_edge_length
    iu, ju, dist = iu[near], ju[near], dist[near]
    clear = segments_clear(pos[iu], pos[ju], obstacles, AGENT_RADIUS)
    if house is not None:
        clear &= rooms_crossed(house, pos[iu], pos[ju]) <= 1
    iu, ju, dist = iu[clear], ju[clear], dist[clear]
    cand = np.zeros((n, n), bool)
    cand[iu, ju] = cand[ju, iu] = True
    keep = np.ones(len(iu), bool)
    for k, (a, b) in enumerate(zip(iu, ju)):
        w = np.flatnonzero(cand[a] & cand[b])
        if len(w):
            mid = (pos[a] + pos[b]) / 2
            if np.any(np.linalg.norm(pos[w] - mid, axis=-1) < beta * dist[k] / 2):
                keep[k] = False
    return np.stack([iu[keep], ju[keep]], -1).astype(np.int64).reshape(-1, 2), cand


def make_graph(rng: np.random.Generator, house: House, wc) -> House:
    """Adds viewpoints (ids, positions, rooms) and edges to ``house`` in place; returns it."""
    pos, rooms = sample_viewpoints(rng, house, wc.viewpoint_spacing, wc.max_viewpoints)
    edges, _ = build_edges(pos, floor_obstacles(house), wc.max_edge_length, house=house)
    n = len(pos)
    if n:
        adj = csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
        ncomp, label = connected_components(adj, directed=False)
        if ncomp > 1:
            big = np.argmax(np.bincount(label))
            keep = np.flatnonzero(label == big)
            remap = -np.ones(n, np.int64)
            remap[keep] = np.arange(len(keep))
            pos, rooms = pos[keep], rooms[keep]
            e = remap[edges]
            edges = e[(e >= 0).all(1)]
    house.vp_pos = np.concatenate([pos, np.full((len(pos), 1), house.camera_height)], 1)
    house.vp_room = rooms
    house.vp_ids = [f"{house.scan}v{k:03d}" for k in range(len(pos))]
    house.edges = edges
    return house
