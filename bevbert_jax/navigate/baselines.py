"""Model-free baselines for the results table (numpy only, seeded).

- :func:`random_walk`: from the start, ``max_steps`` moves, each to a uniformly drawn
  neighbour of the current viewpoint (stops early on a node without neighbours).
- :func:`random_node`: the shortest path on the scan graph to a uniformly drawn other node
  reachable from the start (the start alone when there is none).

Both return benchmark trajectories ``[(vp, heading, elevation), ...]`` starting with the start
viewpoint at the start heading, the moves' headings those of :meth:`NavEnv.walk`.

- :func:`best_blind_stop`: not an agent but a bound. The stop node that an instruction-blind
  agent that knows the house's graph and the generator's path prior would pick: the node within
  the success radius of the most goals the prior allows from the start (the synthetic world
  draws its paths uniformly from the shortest paths of ``path_min_edges..path_max_edges``
  edges, so a start's goals are uniform over those ends). Its SR over a split is the best SR
  any instruction-blind agent can expect there (``benchmarks/blind_bound.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bevbert_jax.evaluation.metrics import ERROR_MARGIN
from bevbert_jax.navigate.env import Episode, NavEnv, Trajectory
from bevbert_jax.world.scenes import path_ends


def _rng(rng) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def random_walk(env: NavEnv, ep: Episode, max_steps: int, rng) -> Trajectory:
    """A random walk of ``max_steps`` moves from the episode's start.

    Args:
      env: the environment.
      ep: the episode (its start and heading are used).
      max_steps: moves to make.
      rng: a numpy Generator or a seed.
    """
    rng = _rng(rng)
    env.check_episode(dataclasses.replace(ep, path=(ep.start,)))  # the start only
    g = env.graph(ep.scan)
    vps = [ep.start]
    for _ in range(int(max_steps)):
        nb = g.neighbors(vps[-1])
        if not nb:
            break
        vps.append(nb[int(rng.integers(len(nb)))])
    return [(ep.start, float(ep.heading), 0.0)] + env.walk(ep.scan, vps, ep.heading)


def random_node(env: NavEnv, ep: Episode, rng) -> Trajectory:
    """The shortest path from the start to a uniformly drawn other reachable node.

    Args:
      env: the environment.
      ep: the episode.
      rng: a numpy Generator or a seed.
    """
    rng = _rng(rng)
    env.check_episode(dataclasses.replace(ep, path=(ep.start,)))  # the start only
    g = env.graph(ep.scan)
    i = g.node(ep.start)
    others = [j for j in np.flatnonzero(np.isfinite(g.distances[i])) if j != i]
    vps = [ep.start]
    if others:
        vps = g.shortest_path(ep.start, g.ids[int(others[int(rng.integers(len(others)))])])
    return [(ep.start, float(ep.heading), 0.0)] + env.walk(ep.scan, vps, ep.heading)


def prior_goals(graph, start: int, min_edges: int, max_edges: int) -> np.ndarray:
    """Node indices a path from ``start`` can end at under the synthetic world's prior: every
    node whose shortest path (by length) from ``start`` has ``min_edges..max_edges`` edges (the
    generator's own rule, :func:`bevbert_jax.world.scenes.path_ends`)."""
    return path_ends(graph, start, min_edges, max_edges)


def best_blind_stop(
    graph, start: int, min_edges: int, max_edges: int, radius: float = ERROR_MARGIN
) -> tuple[int, float]:
    """(node, its success probability): the node within ``radius`` metres (graph distance,
    as NE; strictly less, as SR) of the largest share of :func:`prior_goals` of ``start``, the
    lowest index among ties; (start, 0.0) when the prior allows no goal."""
    goals = prior_goals(graph, start, min_edges, max_edges)
    if not len(goals):
        return start, 0.0
    cover = (graph.distances[:, goals] < radius).mean(axis=1)
    v = int(np.argmax(cover))
    return v, float(cover[v])


def blind_stop(env: NavEnv, ep: Episode, min_edges: int, max_edges: int) -> Trajectory:
    """The blind bound as a trajectory: the shortest path from the start to
    :func:`best_blind_stop` (the start alone where that is the start)."""
    g = env.graph(ep.scan)
    v, _ = best_blind_stop(g, g.node(ep.start), min_edges, max_edges)
    head = [(ep.start, float(ep.heading), 0.0)]
    if v == g.node(ep.start):
        return head
    return head + env.walk(ep.scan, g.shortest_path(ep.start, g.ids[v]), ep.heading)


def blind_bound_all_pairs(
    graph, min_edges: int, max_edges: int, radius: float = ERROR_MARGIN
) -> tuple[float, int]:
    """(expected blind-bound SR, pairs) over every (start, goal) pair the prior allows in a
    house: the SR a split of uniformly drawn paths of this house expects, free of which
    paths were drawn. Each start weighs as many pairs as it has goals (the generator draws
    among the pairs)."""
    hits, pairs = 0.0, 0
    for s in range(graph.num_nodes):
        goals = prior_goals(graph, s, min_edges, max_edges)
        if not len(goals):
            continue
        _, p = best_blind_stop(graph, s, min_edges, max_edges, radius)
        hits += p * len(goals)
        pairs += len(goals)
    return (hits / pairs if pairs else float("nan")), pairs
