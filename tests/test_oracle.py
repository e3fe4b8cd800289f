"""The text-free HSAP oracle (pretrain/oracle.py) on a hand-made graph, decisions by hand."""

from types import SimpleNamespace

import numpy as np

from bevbert_jax.pretrain import oracle
from bevbert_jax.world.scenes import NavGraph, path_ends

# 0 - 1 - 2 - 3 - 5, and 2 - 4: unit edges
POS = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0], [2, -1, 0], [2, 2, 0]], float)
EDGES = np.array([[0, 1], [1, 2], [2, 3], [2, 4], [3, 5]])
G = NavGraph(
    scan="t",
    ids=[f"v{i}" for i in range(6)],
    positions=POS,
    heights=np.zeros(6),
    edges=EDGES,
    weights=np.ones(len(EDGES)),
)


def test_path_ends_follow_the_edge_range():
    # from 0, 1..3 edges: 1, 2, 3, 4 (5 is 4 edges away)
    assert path_ends(G, 0, 1, 3).tolist() == [1, 2, 3, 4]
    assert path_ends(G, 0, 4, 4).tolist() == [5]


def test_decisions_by_the_goals_still_possible():
    # goals 1, 2, 3, 4 all leave 0 through 1
    assert oracle.decision(G, [0], 1, 3) == 1
    # at 1: goal 1 says stop (1 vote), goals 2, 3, 4 say go to 2 (3 votes)
    assert oracle.decision(G, [0, 1], 1, 3) == 2
    # at 2: stop, 3 and 4 one vote each: a tie, no decision
    assert oracle.decision(G, [0, 1, 2], 1, 3) == -2
    # at 3 only goal 3 is left: stop
    assert oracle.decision(G, [0, 1, 2, 3], 1, 3) == oracle.STOP


def test_text_free_hits_per_sample():
    items = [
        SimpleNamespace(instr_id="a_0", scan="t", path=["v0", "v1", "v2", "v3"]),
        SimpleNamespace(instr_id="b_0", scan="t", path=["v0", "v1"]),
    ]
    # samples (instruction, record, t, L): every prefix of both paths
    rows = [(0, 0, t, 4) for t in range(4)] + [(1, 1, t, 2) for t in range(2)]
    ds = SimpleNamespace(samples=np.array(rows), instr_ids=lambda: ["a_0", "b_0"], directory="m")
    hits = oracle.text_free_hits(ds, items, lambda scan: G)
    # the split's paths have 1..3 edges; path a: 0->1 yes, 1->2 yes, 2->3 a tie (no),
    # stop at 3 yes; path b: 0->1 yes, stop at 1 no (the oracle walks on to 2)
    assert hits.tolist() == [True, True, False, True, True, False]
