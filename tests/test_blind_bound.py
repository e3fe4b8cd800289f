"""navigate.baselines.best_blind_stop, the instruction-blind bound, on a hand-checked graph."""

from __future__ import annotations

import numpy as np

from bevbert_jax.navigate import baselines
from bevbert_jax.world.scenes import NavGraph


def _line(n: int, step: float) -> NavGraph:
    """Viewpoints v0..v{n-1} on a line, ``step`` metres apart, each joined to the next."""
    pos = np.array([[i * step, 0.0, 0.0] for i in range(n)])
    edges = np.array([[i, i + 1] for i in range(n - 1)], dtype=np.int64)
    return NavGraph(
        scan="line",
        ids=[f"v{i}" for i in range(n)],
        positions=pos,
        heights=np.full(n, 1.5),
        edges=edges,
        weights=np.full(n - 1, step),
    )


def test_the_stop_within_3_m_of_the_most_prior_goals():
    g = _line(10, 2.0)  # a node is within 3 m of itself and its two neighbours
    # from v0 a 3..7-edge path ends at v3..v7; v4, v5 and v6 each cover 3 of those 5 ends
    # (v3 only 2: v2 is no goal), so the lowest of them, v4, with 3/5
    assert baselines.prior_goals(g, 0, 3, 7).tolist() == [3, 4, 5, 6, 7]
    assert baselines.best_blind_stop(g, 0, 3, 7) == (4, 0.6)
    # from v5 the ends are v0, v1, v2 (5, 4, 3 edges) and v8, v9: v1 covers v0..v2
    assert baselines.prior_goals(g, 5, 3, 7).tolist() == [0, 1, 2, 8, 9]
    assert baselines.best_blind_stop(g, 5, 3, 7) == (1, 0.6)
    # a radius of 5 m covers two neighbours each side: from v0, v5 covers v3..v7, all of them
    assert baselines.best_blind_stop(g, 0, 3, 7, radius=5.0) == (5, 1.0)
    # no end allowed: stay, with no chance
    assert baselines.best_blind_stop(g, 0, 20, 30) == (0, 0.0)


def test_the_prior_counts_the_edges_of_the_shortest_path_by_length():
    # a square v0-v1-v2-v3 with a long detour: v0 and v2 are 2 hops apart both ways, but the
    # direct edge v0-v3 is long, so the shortest path v0 -> v3 by length is v0-v1-v2-v3 (3 edges)
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1, 0], [0.0, 1, 0]])
    edges = np.array([[0, 1], [1, 2], [2, 3], [0, 3]], dtype=np.int64)
    g = NavGraph(
        "sq", ["v0", "v1", "v2", "v3"], pos, np.full(4, 1.5), edges, np.array([1, 1, 1, 9.0])
    )
    assert g.hops[0, 3] == 1
    assert baselines.prior_goals(g, 0, 1, 1).tolist() == [1]  # v3's path has 3 edges
    assert baselines.prior_goals(g, 0, 1, 3).tolist() == [1, 2, 3]
