"""Topological maps on a hand-made graph: every status, table entry, feature and plan by hand.

The graph (metres, z = 1.5 except F at 2.5; ids in this order)::

        E(0,5.5)       F(3,5,+1m)
        |               |
        B(0,2) ------- C(3,2)
        |            /
  D(-1,0)-A(0,0)-G(2,0)

Edges: A-B 2, A-D 1, A-G 2, B-C 3, B-E 3.5, C-F sqrt(10), C-G sqrt(5), E-F sqrt(10.25).
Walk A -> B -> C starting with heading 0: arriving at B faces 0 (view 12), at C faces
90 degrees (view 15). Slots: 0 stop, 1 A, 2 B, 3 D, 4 G (A's candidates B, D, G), 5 C, 6 E
(B's), 7 F (C's).
"""

import json
import math

import numpy as np
import pytest

from bevbert_jax import geometry
from bevbert_jax.errors import DataError
from bevbert_jax.maps.topo import TopoMap
from bevbert_jax.world import scenes

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
SIZES = dict(max_nodes=10, max_cands=4, max_steps=4, max_views=37, map_scale=5, cell_size=1.0)
K = 37  # tokens per step
SLOT = dict(A=1, B=2, D=3, G=4, C=5, E=6, F=7)
R5, R10, R1025 = math.sqrt(5), math.sqrt(10), math.sqrt(10.25)


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    d = tmp_path_factory.mktemp("topo")
    data = scenes.to_connectivity(IDS, np.array(POS, float), EDGES)
    (d / "toy_connectivity.json").write_text(json.dumps(data))
    return scenes.load_graph(d, "toy")


@pytest.fixture(scope="module")
def walk(graph):
    return TopoMap.from_path(graph, ["A", "B", "C"], t=2, heading=0.0, **SIZES)


def test_slots_status_and_step_ids(walk):
    assert walk.vps == ["", "A", "B", "D", "G", "C", "E", "F"]
    assert walk.current == SLOT["C"] and math.isclose(walk.heading, math.pi / 2)
    assert walk.visited() == [1, 2, 5]
    assert walk.ghosts() == [3, 4, 6, 7]
    a = walk.arrays()
    assert a["node_mask"].tolist() == [True] * 8 + [False] * 2
    assert a["node_visited"].tolist() == [
        False,
        True,
        True,
        False,
        False,
        True,
        False,
        False,
        False,
        False,
    ]
    assert a["node_step_ids"].tolist() == [0, 1, 2, 0, 0, 3, 0, 0, 0, 0]
    assert walk.global_actions() == [0, 3, 4, 6, 7]
    assert walk.local_actions() == [0, 2, 7, 4]  # C's candidates B, F, G


def test_feature_tables(walk):
    a = walk.arrays()
    idx, w = a["node_view_idx"], a["node_view_w"]
    assert idx.shape == w.shape == (10, K)
    # visited nodes: the 36 views of their own step
    for slot, t in ((1, 0), (2, 1), (5, 2)):
        np.testing.assert_array_equal(idx[slot, :36], np.arange(36) + t * K)
        np.testing.assert_allclose(w[slot, :36], 1 / 36)
        assert w[slot, 36:].sum() == 0
    # ghosts: D seen from A through view 21 (west); E from B through view 12 (north);
    # F from C through the upper-row view 24 (1 m up, 3 m away: 18.4 deg > 15 deg)
    for slot, tok in ((3, 21), (6, K + 12), (7, 2 * K + 24)):
        assert idx[slot, 0] == tok and w[slot, 0] == 1.0 and w[slot, 1:].sum() == 0
    # G seen from A (east, view 15) and from C (heading 206.6 deg -> view 19): averaged
    assert idx[4, :2].tolist() == [15, 2 * K + 19]
    np.testing.assert_allclose(w[4, :2], [0.5, 0.5])
    assert w[4, 2:].sum() == 0
    assert w[0].sum() == 0 and w[8:].sum() == 0  # stop and padding


def _loc(dx, dy, dz, heading, sp, hops):
    h = math.atan2(dx, dy) - heading
    e = math.atan2(dz, math.hypot(dx, dy))
    eu = math.sqrt(dx * dx + dy * dy + dz * dz)
    return [math.sin(h), math.cos(h), math.sin(e), math.cos(e), eu / 30, sp / 30, hops / 10]


def test_location_features_partial(walk):
    loc = walk.arrays()["node_loc_fts"]
    h = math.pi / 2  # facing east at C = (3, 2)
    expect = {
        0: [0, 1, 0, 1, 0, 0, 0],  # stop
        5: [0, 1, 0, 1, 0, 0, 0],  # current
        1: _loc(-3, -2, 0, h, 2 + R5, 2),  # A via G (4.24) beats via B (5)
        2: _loc(-3, 0, 0, h, 3, 1),
        3: _loc(-4, -2, 0, h, 1 + 2 + R5, 3),  # D: C-G-A-D
        4: _loc(-1, -2, 0, h, R5, 1),
        6: _loc(-3, 3.5, 0, h, 6.5, 2),  # E: C-B-E (E-F never observed)
        7: _loc(0, 3, 1, h, R10, 1),
    }
    for s, v in expect.items():
        np.testing.assert_allclose(loc[s], v, atol=1e-6, err_msg=f"slot {s}")
    assert not loc[8:].any()
    # start-node feature = A's row
    np.testing.assert_allclose(walk.arrays()["map_start_loc_fts"], expect[1], atol=1e-6)


def test_pair_distances_partial_and_full(graph, walk):
    d = walk.arrays()["node_dists"]
    assert d.shape == (10, 10)
    assert not d[0].any() and not d[:, 0].any() and not d[8:].any()
    np.testing.assert_allclose(np.diag(d), 0)
    s = SLOT
    np.testing.assert_allclose(d[s["E"], s["F"]], 3.5 + 3 + R10, rtol=1e-6)  # E-B-C-F
    np.testing.assert_allclose(d[s["E"], s["G"]], 3.5 + 2 + 2, rtol=1e-6)  # E-B-A-G
    np.testing.assert_allclose(d[s["D"], s["F"]], 1 + 2 + R5 + R10, rtol=1e-6)
    np.testing.assert_allclose(d, d.T)
    full = TopoMap.from_path(
        graph, ["A", "B", "C"], heading=0.0, gasa_distances="full", **SIZES
    ).arrays()
    np.testing.assert_allclose(full["node_dists"][s["E"], s["F"]], R1025, rtol=1e-6)
    np.testing.assert_allclose(full["node_dists"][s["E"], s["G"]], 7.5, rtol=1e-6)
    # the location feature of E now uses the unobserved E-F edge: C-F-E
    np.testing.assert_allclose(
        full["node_loc_fts"][s["E"]], _loc(-3, 3.5, 0, math.pi / 2, R10 + R1025, 2), atol=1e-6
    )


def test_local_action_cells(walk):
    a = walk.arrays()
    # 5x5 map of 1 m cells, centre 12; agent at C facing east: forward = +x, right = -y.
    # B: 3 m behind -> row 5 clamped to 4, col 2 -> 22; F: 3 m left -> col -1 clamped to 0,
    # row 2 -> 10; G: 1 m behind, 2 m right -> row 3, col 4 -> 19.
    cell = a["node_cell"]
    assert cell.tolist() == [12, -1, 22, -1, 19, -1, -1, 10, -1, -1]
    nav = np.zeros(25, bool)
    nav[[12, 22, 10, 19]] = True
    np.testing.assert_array_equal(a["map_nav"], nav.reshape(5, 5))


def test_plan_and_kappa(walk):
    assert walk.plan("D") == ["G", "A", "D"]
    assert walk.plan("E") == ["B", "E"]
    assert walk.plan("F") == ["F"]
    assert walk.plan(SLOT["C"]) == []
    assert walk.kappa_nodes(0) == ["C"]
    assert walk.kappa_nodes(1) == ["C", "B"]
    assert walk.kappa_nodes(2) == ["C", "B", "A"]  # A is 2 hops via G
    assert walk.kappa_nodes(2, max_count=2) == ["C", "B"]
    with pytest.raises(DataError, match="not a node"):
        walk.plan("Z")


def test_pano_arrays(walk):
    p = walk.pano_arrays("agent", angle_dim=4)
    assert p["pano_mask"][:3, :36].all() and not p["pano_mask"][3:].any()
    assert not p["pano_mask"][:, 36].any()
    # step 2 at C (facing east): candidates B (view 21), G (view 19), F (view 24)
    assert np.flatnonzero(p["pano_nav_types"][2]).tolist() == [19, 21, 24]
    assert np.flatnonzero(p["pano_nav_types"][0]).tolist() == [12, 15, 21]  # B, G, D from A
    ang = p["pano_angles"][2]
    np.testing.assert_allclose(ang[21], [0, -1, 0, 1], atol=1e-6)  # B straight behind
    hg = math.atan2(-1, -2) - math.pi / 2  # G's exact direction, not the view centre
    np.testing.assert_allclose(ang[19], [math.sin(hg), math.cos(hg), 0, 1], atol=1e-6)
    ef = math.atan2(1, 3)
    np.testing.assert_allclose(
        ang[24],
        [math.sin(-math.pi / 2), math.cos(-math.pi / 2), math.sin(ef), math.cos(ef)],
        atol=1e-6,
    )
    # a non-candidate view keeps its centre: view 5 = heading 150, elevation -30 deg
    h5, e5 = math.radians(150 - 90), math.radians(-30)
    np.testing.assert_allclose(
        ang[5], [math.sin(h5), math.cos(h5), math.sin(e5), math.cos(e5)], atol=1e-6
    )
    world = walk.pano_arrays("world")["pano_angles"][2]
    np.testing.assert_allclose(
        world[5, :2], [math.sin(math.radians(150)), math.cos(math.radians(150))], atol=1e-6
    )


def test_online_steps_without_graph_match_offline(graph, walk):
    m = TopoMap(**SIZES)
    h = 0.0
    for vp in ["A", "B", "C"]:
        if vp != "A":
            c = next(c for c in m.steps[-1].candidates if c.viewpoint == vp)
            h = float(geometry.view_heading(c.view_index))
        pos = graph.position(vp) if vp == "A" else None
        m.step(vp, h, graph.candidates(vp, h), position=pos)
    off, on = walk.arrays(), m.arrays()
    for k in off:
        np.testing.assert_allclose(on[k], off[k], atol=1e-6, err_msg=k)
    # and prefixes: the map at t=1 equals the online map after two steps
    m1 = TopoMap.from_path(graph, ["A", "B", "C"], t=1, heading=0.0, **SIZES)
    assert m1.vps == ["", "A", "B", "D", "G", "C", "E"] and m1.current == 2


def test_revisit_rewrites_visited_and_recounts_ghosts(graph):
    m = TopoMap.from_path(graph, ["A", "B", "A"], heading=0.0, **SIZES)
    a = m.arrays()
    assert a["node_step_ids"][1] == 3 and a["node_step_ids"][2] == 2
    np.testing.assert_array_equal(a["node_view_idx"][1, :36], np.arange(36) + 2 * K)
    # D seen from A at steps 0 and 2 (both through view 21): mean of the two tokens
    assert a["node_view_idx"][3, :2].tolist() == [21, 2 * K + 21]
    np.testing.assert_allclose(a["node_view_w"][3, :2], 0.5)


def test_limits_and_bad_paths(graph):
    with pytest.raises(DataError, match="maps.max_nodes"):
        TopoMap.from_path(graph, ["A", "B", "C"], **{**SIZES, "max_nodes": 6})
    with pytest.raises(DataError, match="maps.max_cands"):
        TopoMap.from_path(graph, ["A"], **{**SIZES, "max_cands": 2})
    with pytest.raises(DataError, match="maps.max_steps"):
        TopoMap.from_path(graph, ["A", "B", "C"], **{**SIZES, "max_steps": 2})
    with pytest.raises(DataError, match=r"toy.*A -> C"):
        TopoMap.from_path(graph, ["A", "C"], **SIZES)
    with pytest.raises(DataError, match="Q"):
        TopoMap.from_path(graph, ["A", "Q"], **SIZES)
    m = TopoMap(**SIZES)
    m.step("A", 0.0, graph.candidates("A", 0.0), position=graph.position("A"))
    with pytest.raises(DataError, match="not on its topo map"):
        m.step("F", 0.0, graph.candidates("F", 0.0))


def test_arrays_follow_the_batch_spec(graph):
    from bevbert_jax import batch
    from bevbert_jax.config import load as config_lib

    cfg = config_lib.load_config("tiny")
    spec = batch.batch_spec(cfg, targets=False)
    m = TopoMap.from_config(cfg, graph)
    m.step("A", 0.0, graph.candidates("A", 0.0))
    out = {**m.arrays(), **m.pano_arrays(cfg.maps.view_angle_frame, cfg.model.angle_feat_dim)}
    for k, v in out.items():
        assert v.shape == spec[k].shape and v.dtype == spec[k].dtype, k
