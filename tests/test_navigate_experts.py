"""navigate.experts: the pseudo labels against hand computations on a hand-made grid, and
followed greedily on the tiny synthetic world (goal: reach the goal and stop there; fidelity:
reproduce the reference, nDTW 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.maps.topo import STOP, TopoMap
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.navigate.experts import fidelity_target, goal_target, ndtw, path_target
from bevbert_jax.world import scenes

# a 2 x 3 grid with 2 m edges and no D-E edge:   D   E - F
#                                                |   |   |
#                                                A - B - C
IDS = ["A", "B", "C", "D", "E", "F"]
POS = np.array([[0, 0, 1.5], [2, 0, 1.5], [4, 0, 1.5], [0, 2, 1.5], [2, 2, 1.5], [4, 2, 1.5]])
EDGES = [(0, 1), (1, 2), (0, 3), (1, 4), (2, 5), (4, 5)]
N = 8  # topo slots


@pytest.fixture(scope="module")
def grid():
    return scenes.parse_connectivity(scenes.to_connectivity(IDS, POS, EDGES), "grid")


def _topo(g, path):
    return TopoMap.from_path(g, path, max_nodes=N, max_cands=4, max_steps=8)


def _mask(*slots):
    m = np.zeros(N, bool)
    m[list(slots)] = True
    return m


def test_slots_of_the_hand_made_maps(grid):
    # slots follow first sight: the start, then each step's candidates in graph order
    assert _topo(grid, ["A"]).vps == ["", "A", "B", "D"]
    assert _topo(grid, ["A", "B"]).vps == ["", "A", "B", "D", "C", "E"]


def test_goal_target_by_hand(grid):
    at_a, at_b = _topo(grid, ["A"]), _topo(grid, ["A", "B"])
    # at A, goal F: B 2 + d(B, F) 4 = 6, D 2 + d(D, F) 8 = 10 -> B (slot 2)
    assert goal_target(at_a, grid, "F", _mask(0, 2, 3)) == 2
    # at A, goal D: B 2 + 4 = 6, D 2 + 0 = 2 -> D (slot 3)
    assert goal_target(at_a, grid, "D", _mask(0, 2, 3)) == 3
    # at B, goal F: D 4 + 8, C 2 + 2, E 2 + 2 -> tie C / E -> lowest slot, C (4)
    assert goal_target(at_b, grid, "F", _mask(0, 3, 4, 5)) == 4
    assert goal_target(at_b, grid, "F", _mask(0, 3, 5)) == 5
    # at B, goal D: D 4 + 0 = 4, C 2 + 6 = 8, E 2 + 6 = 8 -> D (3)
    assert goal_target(at_b, grid, "D", _mask(0, 3, 4, 5)) == 3
    # at B, goal E: D 4 + 6, C 2 + 4, E 2 + 0 -> E (5); visited A (1) is not choosable
    assert goal_target(at_b, grid, "E", _mask(0, 3, 4, 5)) == 5
    # at B, goal A with A choosable: A 2 + 0 -> A (1)
    assert goal_target(at_b, grid, "A", _mask(0, 1, 3, 4, 5)) == 1
    # on the goal: stop, whatever is choosable
    assert goal_target(at_b, grid, "B", _mask(0, 3, 4, 5)) == STOP
    # nothing but stop choosable, or only padding slots beyond the map's nodes: stop
    assert goal_target(at_b, grid, "F", _mask(0)) == STOP
    assert goal_target(at_a, grid, "F", _mask(0, 5, 6, 7)) == STOP


def test_goal_target_past_the_goal(grid):
    """Walked A -> B -> C past the goal B: the plain label leads on toward the goal's
    neighbours (B is visited, not choosable), ``past_goal_stop`` says stop there."""
    at_c = _topo(grid, ["A", "B", "C"])
    ok = ~np.isin(np.arange(N), [at_c.slot[v] for v in "ABC"]) & (np.arange(N) < at_c.num_nodes)
    # from C, goal B: D 6 + 4, E 4 + 2, F 2 + 4 -> tie E / F -> the lower slot
    want = min(at_c.slot["E"], at_c.slot["F"])
    assert goal_target(at_c, grid, "B", ok) == want
    assert goal_target(at_c, grid, "B", ok, past_goal_stop=True) == STOP
    # a goal not yet visited is unchanged by the flag: at C, goal E -> E
    assert goal_target(at_c, grid, "E", ok, past_goal_stop=True) == at_c.slot["E"]


def test_ndtw_by_hand(grid):
    ref = ["A", "B", "C", "F"]  # |R| = 4, threshold 3 m: nDTW = exp(-DTW / 12)
    got = ndtw(grid, [["A"], ["A", "B"], ["A", "D"], ref, ["A", "A", "B", "C", "F"]], ref)
    # [A]: 0 + 2 + 4 + 6 = 12; [A, B]: A-A, B-B, B-C 2, B-F 4 = 6;
    # [A, D]: A-A, A-B 2, A-C 4, D-F 8 = 14; the reference itself (repeats collapsed): 0
    np.testing.assert_allclose(
        got, [math.exp(-1), math.exp(-0.5), math.exp(-14 / 12), 1.0, 1.0], rtol=1e-12
    )
    # margin 2 m: exp(-DTW / 8)
    np.testing.assert_allclose(ndtw(grid, [["A"]], ref, margin=2.0), [math.exp(-12 / 8)])


def test_fidelity_target_by_hand(grid):
    at_a, at_b = _topo(grid, ["A"]), _topo(grid, ["A", "B"])
    ref = ["A", "B", "C", "F"]
    # at A: stop exp(-12/12), B exp(-6/12), D exp(-14/12) -> B (2)
    assert fidelity_target(at_a, grid, ["A"], ref, _mask(0, 2, 3)) == 2
    # at B: stop [A, B] 6; C [A, B, C] 0 + 0 + 0 + 2 = 2; E [A, B, E]: B-C 2, E-F 2 = 4 -> C (4)
    assert fidelity_target(at_b, grid, ["A", "B"], ref, _mask(0, 4, 5)) == 4
    # a reference that turns back: [A, B, A, D]. D is not adjacent to B: the walk is extended by
    # the shortest path B - A - D, which reproduces the reference (nDTW 1) -> D (3)
    back = ["A", "B", "A", "D"]
    assert fidelity_target(at_b, grid, ["A", "B"], back, _mask(0, 3, 4, 5)) == 3
    # without D the expert still does not stop off the goal (it stops only on the reference's
    # end, as the reference's _teacher_action_r4r): rows of d(walk, ref) for C are
    # [4, 2, 4, 6] and for E (E-B-A, E-B, E-B-A, E-B-A-D) also [4, 2, 4, 6], so [A, B, C] and
    # [A, B, E] both have DTW 0 + 0 + 2 + ... = 8 (rows A [0, 2, 0, 2], B [2, 0, 2, 4]) -> the
    # tie goes to the lowest slot, C (4)
    assert fidelity_target(at_b, grid, ["A", "B"], back, _mask(0, 4, 5)) == 4
    # at the end of the reference: stop (nDTW 1 cannot be beaten)
    at_f = _topo(grid, ref)
    assert fidelity_target(at_f, grid, ref, ref, _mask(0, 3, 5)) == STOP
    assert fidelity_target(at_b, grid, ["A", "B"], ref, _mask(0)) == STOP


def test_path_target_by_hand(grid):
    # slots at A: A 1, B 2, D 3; after A -> B: C 4, E 5
    at_a, at_b = _topo(grid, ["A"]), _topo(grid, ["A", "B"])
    ref = ["A", "B", "C", "F"]
    assert path_target(at_a, ref, 0, _mask(0, 2, 3)) == 2  # the next node, B
    assert path_target(at_b, ref, 1, _mask(0, 3, 4, 5)) == 4  # C
    # the end of the path: stop
    assert path_target(_topo(grid, ref), ref, 3, _mask(0, 3, 5)) == 0
    # off the path (the agent is not on ref[t]): -1, the caller asks the expert instead
    assert path_target(at_b, ref, 0, _mask(0, 3, 4, 5)) == -1
    # a path that returns to a visited node (A is visited at B): not choosable -> -1
    assert path_target(at_b, ["A", "B", "A", "D"], 1, _mask(0, 3, 4, 5)) == -1


# ---- followed on the synthetic world ----------------------------------------------------------
@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from bevbert_jax import synthetic

    root = tmp_path_factory.mktemp("expertworld") / "world"
    cfg = config_lib.load_config(
        "tiny",
        [
            *testing.TINY_WORLD,
            "world.val_seen_houses=0",
            "world.val_unseen_houses=0",
            f"data.root={root}",
        ],
    )
    synthetic.make_world(cfg, root, progress=False, log=None)
    return NavEnv.from_config(cfg)


def _follow(env, scan, start, heading, choose, max_decisions):
    """Greedy rollout: observe, choose a slot among stop + ghosts, move there along the agent's
    graph. Returns (trajectory viewpoints, number of moves, stopped)."""
    g = env.graph(scan)
    topo = TopoMap(graph=g, max_nodes=g.num_nodes + 1, max_cands=16, max_steps=64)
    obs = env.observe(scan, start, heading)
    topo.step(start, heading, obs.candidates)
    walked = [start]
    for k in range(max_decisions):
        mask = np.zeros(topo.max_nodes, bool)
        mask[topo.global_actions()] = True
        a = choose(topo, walked, mask)
        if a == STOP:
            return walked, k, True
        plan = topo.plan(a)
        traj = env.walk(scan, [topo.current_viewpoint, *plan], topo.heading)
        walked.extend(v for v, _, _ in traj)
        vp, h, _ = traj[-1]
        topo.step(vp, h, env.observe(scan, vp, h).candidates)
    return walked, max_decisions, False


def _pairs(env, count, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for scan in env.scenes:
        g = env.graph(scan)
        for _ in range(count):
            i, j = rng.choice(g.num_nodes, 2, replace=False)
            if np.isfinite(g.distances[i, j]):
                out.append((scan, g.ids[i], g.ids[j], float(rng.uniform(0, 2 * np.pi))))
    return out


def test_goal_expert_reaches_the_goal_and_stops(env):
    pairs = _pairs(env, 40)
    assert len(pairs) > 60
    for scan, start, goal, heading in pairs:
        g = env.graph(scan)
        hops = len(g.shortest_path(start, goal)) - 1
        walked, moves, stopped = _follow(
            env,
            scan,
            start,
            heading,
            lambda topo, walked, mask, goal=goal, g=g: goal_target(topo, g, goal, mask),
            max_decisions=hops + 3,
        )
        assert stopped and walked[-1] == goal, (scan, start, goal, walked)
        assert moves <= hops
        # the expert walks a shortest path
        assert g.path_length(walked) == pytest.approx(g.distance(start, goal), abs=1e-6)


def _tree(g):
    """The minimum spanning tree of a scan graph, as a NavGraph of the same viewpoints."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = g.num_nodes
    w = csr_matrix((g.weights, (g.edges[:, 0], g.edges[:, 1])), shape=(n, n))
    t = minimum_spanning_tree(w).tocoo()
    e = np.sort(np.stack([t.row, t.col], 1), axis=1).astype(np.int64)
    return scenes.NavGraph(g.scan, list(g.ids), g.positions, g.heights, e, t.data)


def test_fidelity_expert_reproduces_references_on_trees(env):
    """On a tree every detour from a geodesic reference only adds DTW cost and the next
    reference node always removes some, so the greedy expert walks the reference exactly."""
    trees = {}
    for scan in env.scenes:
        g = env.graph(scan)
        trees[scan] = _tree(g)
        assert len(trees[scan].edges) == g.num_nodes - 1  # the houses are connected
    tenv = NavEnv(trees, env.store)
    pairs = _pairs(tenv, 25, seed=1)
    assert len(pairs) > 40
    for scan, start, goal, heading in pairs:
        g = trees[scan]
        ref = g.shortest_path(start, goal)
        walked, moves, stopped = _follow(
            tenv,
            scan,
            start,
            heading,
            lambda topo, walked, mask, ref=ref, g=g: fidelity_target(topo, g, walked, ref, mask),
            max_decisions=len(ref) + 2,
        )
        assert stopped and walked == ref, (scan, ref, walked)
        assert moves == len(ref) - 1
        assert ndtw(g, [walked], ref)[0] == 1.0


def test_fidelity_expert_never_loses_fidelity(env):
    """On the houses' graphs (with cycles) the one-step expert need not reproduce a reference,
    but each move it makes raises the walk's nDTW (it stops rather than lose any) and it stops
    within a few moves."""
    pairs = _pairs(env, 25, seed=2)
    exact = 0
    for scan, start, goal, heading in pairs:
        g = env.graph(scan)
        ref = g.shortest_path(start, goal)
        history = []

        def choose(topo, walked, mask, ref=ref, g=g, history=history):
            history.append(ndtw(g, [walked], ref)[0])
            return fidelity_target(topo, g, walked, ref, mask)

        walked, moves, stopped = _follow(env, scan, start, heading, choose, len(ref) + 4)
        assert stopped and moves <= len(ref) + 1
        assert np.all(np.diff(history) > 0), (scan, ref, walked, history)
        exact += walked == ref
    assert exact >= 0.75 * len(pairs)
