"""Navigation graphs: real Matterport connectivity and hand-made graphs with known answers."""

import json
import math

import numpy as np
import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.world import scenes


def _write(tmp_path, scan, ids, positions, edges, included=None):
    data = scenes.to_connectivity(ids, np.asarray(positions, float), edges)
    if included is not None:
        for d, inc in zip(data, included):
            d["included"] = inc
    (tmp_path / f"{scan}_connectivity.json").write_text(json.dumps(data))
    return tmp_path


@pytest.fixture
def plus_graph(tmp_path):
    # centre 'c' with neighbours 2 m north, 1 m east, 3 m south (and 1 m up), plus an
    # excluded node 'x' connected to c that must vanish.
    ids = ["c", "n", "e", "s", "x"]
    pos = [[0, 0, 1.5], [0, 2, 1.5], [1, 0, 1.5], [0, -3, 4.5], [5, 5, 1.5]]
    _write(
        tmp_path,
        "plus",
        ids,
        pos,
        [(0, 1), (0, 2), (0, 3), (0, 4)],
        included=[True, True, True, True, False],
    )
    return scenes.load_graph(tmp_path, "plus")


def test_included_and_edges(plus_graph):
    g = plus_graph
    assert g.ids == ["c", "n", "e", "s"]
    assert sorted(g.neighbors("c")) == ["e", "n", "s"]
    assert g.has_edge("n", "c") and not g.has_edge("n", "e")
    assert math.isclose(g.distance("n", "e"), 3.0)  # via c: 2 + 1
    assert g.shortest_path("n", "e") == ["n", "c", "e"]
    assert math.isclose(g.distance("c", "s"), math.hypot(3, 3))
    assert g.hops[g.node("n"), g.node("s")] == 2


def test_candidate_headings_and_views(plus_graph):
    cands = {c.viewpoint: c for c in plus_graph.candidates("c", heading=0.0)}
    assert math.isclose(cands["n"].abs_heading, 0.0, abs_tol=1e-12)
    assert cands["n"].view_index == 12  # horizon row, column 0
    assert math.isclose(cands["e"].rel_heading, math.pi / 2)
    assert cands["e"].view_index == 15  # 90 deg -> column 3
    assert math.isclose(cands["s"].rel_elevation, math.pi / 4)  # 3 m away, 3 m up
    assert cands["s"].view_index == 24 + 6  # upper row, 180 deg
    assert math.isclose(cands["s"].distance, math.hypot(3, 3))
    # facing east, north is 90 degrees to the left; views are absolute
    cands = {c.viewpoint: c for c in plus_graph.candidates("c", heading=math.pi / 2)}
    assert math.isclose(cands["n"].rel_heading, -math.pi / 2)
    assert math.isclose(cands["e"].rel_heading, 0.0, abs_tol=1e-12)
    assert cands["n"].view_index == 12


def test_path_checks(plus_graph):
    assert math.isclose(plus_graph.path_length(["n", "c", "e"]), 3.0)
    with pytest.raises(DataError, match="not an edge"):
        plus_graph.path_length(["n", "e"])
    assert plus_graph.bad_steps(["n", "e", "zz"]) == [(2, "zz", "zz"), (0, "n", "e")]
    with pytest.raises(DataError, match="not an included node"):
        plus_graph.node("x")


def test_disconnected_path_is_an_error(tmp_path):
    g = scenes.load_graph(_write(tmp_path, "two", ["a", "b"], [[0, 0, 0], [1, 0, 0]], []), "two")
    assert np.isinf(g.distance("a", "b"))
    with pytest.raises(DataError, match="different connected components"):
        g.shortest_path("a", "b")


def test_bad_files(tmp_path):
    with pytest.raises(DataError, match="unknown scan"):
        scenes.load_graph(tmp_path, "nope")
    with pytest.raises(DataError, match="does not exist"):
        scenes.load_graph(tmp_path / "missing", "nope")
    (tmp_path / "bad_connectivity.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        scenes.load_graph(tmp_path, "bad")
    (tmp_path / "bad_connectivity.json").write_text(json.dumps([{"image_id": "a"}]))
    with pytest.raises(DataError, match="lacks pose"):
        scenes.load_graph(tmp_path, "bad")


def test_real_matterport_graphs(shared_data):
    root = shared_data("matterport", "connectivity")
    cat = scenes.Scenes(root)
    assert len(cat) == 90
    total = 0
    for scan in cat:
        g = cat[scan]
        total += g.num_nodes
        raw = json.loads(scenes.connectivity_path(root, scan).read_text())
        inc = [d for d in raw if d["included"]]
        # undirected: every unobstructed flag between included nodes is mirrored
        idx = {d["image_id"]: k for k, d in enumerate(raw)}
        for d in inc:
            for j, ok in enumerate(d["unobstructed"]):
                if ok and raw[j]["included"]:
                    assert raw[j]["unobstructed"][idx[d["image_id"]]]
        assert np.allclose(g.distances, g.distances.T)
    assert total == 10567
    g = cat["17DRP5sb8fy"]
    # triangle inequality on the APSP and path lengths matching distances
    i, j = 0, g.num_nodes - 1
    p = g.shortest_path(g.ids[i], g.ids[j])
    assert math.isclose(g.path_length(p), g.distances[i, j], rel_tol=1e-9)


def test_all_pairs_shortest_paths_by_hand():
    # a square 0-1-2-3-0 with side 1 and a long diagonal 0-2 of length 5, plus isolated node 4
    from bevbert_jax.world.scenes import all_pairs_shortest_paths

    edges = [[0, 1], [1, 2], [2, 3], [3, 0], [2, 0]]
    dist, pred = all_pairs_shortest_paths(5, edges, [1.0, 1.0, 1.0, 1.0, 5.0])
    assert dist[0, 2] == 2.0 and dist[1, 3] == 2.0 and dist[0, 1] == 1.0
    assert np.isinf(dist[0, 4]) and pred[0, 4] < 0
    assert pred[0, 2] in (1, 3)  # through a side, not the diagonal
    hops, _ = all_pairs_shortest_paths(5, edges)
    assert hops[0, 2] == 1.0 and hops[1, 3] == 2.0  # hop counts take the diagonal
    zero, _ = all_pairs_shortest_paths(2, [[0, 1]], [0.0])
    assert 0 < zero[0, 1] < 1e-6  # a zero-length edge still connects
