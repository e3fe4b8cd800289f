"""Pseudo-label experts for student forcing (paper appendix; numpy only).

Both pick a slot of the agent's :class:`~bevbert_jax.maps.topo.TopoMap` among ``choosable``
(bool ``[max_nodes]`` over topo slots, slot 0 = stop; slots beyond the map's nodes are
ignored) using the scan's navigation graph: the expert knows the whole house.

- :func:`goal_target` (R2R / REVERIE, goal-oriented): stop on the goal, else the node ``v``
  minimising ``d(current, v) + d(v, goal)``.
- :func:`fidelity_target` (RxR, fidelity-oriented): the action maximising the nDTW, against the
  expert path, of the walked path extended by the shortest path to the node (stop: not
  extended).

Scores within :data:`TIE_TOL` of the best count as ties (sums of float edge lengths along
different paths of equal length differ in the last bits); ties go to stop, then the lowest
slot.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bevbert_jax.evaluation import metrics
from bevbert_jax.maps.topo import STOP, TopoMap
from bevbert_jax.world.scenes import NavGraph

TIE_TOL = 1e-6


def _slots(topo: TopoMap, choosable: np.ndarray) -> list[int]:
    """The choosable non-stop slots that are real nodes of the map, ascending."""
    c = np.asarray(choosable, bool).reshape(-1)
    n = min(len(c), topo.num_nodes)
    return [s for s in range(1, n) if c[s]]


def goal_target(
    topo: TopoMap, graph: NavGraph, goal: str, choosable: np.ndarray, past_goal_stop: bool = False
) -> int:
    """The goal-oriented pseudo label (R2R / REVERIE).

    Args:
      topo: the agent's map (its current node is where the agent stands).
      graph: the scan's navigation graph (distances in metres).
      goal: the goal viewpoint (the expert path's last).
      choosable: bool ``[max_nodes]`` over slots (slot 0 = stop).
      past_goal_stop: stop too once the goal is a visited node (a walk past it): an agent that
        ends at its visited node of highest stop probability (``agent.stop_at_best``) goes back.

    Returns:
      0 (stop) on the goal (or past it, with ``past_goal_stop``); else the choosable non-stop
      slot ``s`` minimising ``d(current, vps[s]) + d(vps[s], goal)`` (ties: lowest slot); 0
      when there is none.
    """
    cur = topo.current_viewpoint
    if cur == goal:
        return STOP
    if past_goal_stop and topo.slot.get(goal) in set(topo.visited()):
        return STOP
    slots = _slots(topo, choosable)
    if not slots:
        return STOP
    d = graph.distances
    i, g = graph.node(cur), graph.node(goal)
    cost = np.array([d[i, graph.node(topo.vps[s])] + d[graph.node(topo.vps[s]), g] for s in slots])
    best = cost.min()
    return int(slots[int(np.flatnonzero(cost <= best + TIE_TOL)[0])])


def ndtw(
    graph: NavGraph,
    paths: Sequence[Sequence[str]],
    reference: Sequence[str],
    margin: float = metrics.ERROR_MARGIN,
) -> np.ndarray:
    """nDTW [len(paths)] of each path against ``reference``, with the conventions of
    :mod:`bevbert_jax.evaluation.metrics` (graph distances as cost, consecutive repeats
    collapsed, ``exp(-DTW / (|R| * margin))``)."""
    ref = [graph.node(v) for v in metrics.collapse_repeats(list(reference))]
    pred = [[graph.node(v) for v in metrics.collapse_repeats(list(p))] for p in paths]
    if not pred:
        return np.zeros(0)
    pp, pl = metrics.pad_paths(pred)  # [B, P]
    rr = np.asarray(ref, np.int64)  # [R]
    cost = graph.distances[pp[:, :, None], rr[None, None, :]]  # [B, P, R]
    rl = np.full(len(pred), len(ref), np.int64)
    d = metrics.dtw(cost, pl, rl)
    return np.exp(-d / (len(ref) * float(margin)))


def fidelity_target(
    topo: TopoMap,
    graph: NavGraph,
    walked: Sequence[str],
    reference: Sequence[str],
    choosable: np.ndarray,
    margin: float = 3.0,
) -> int:
    """The fidelity-oriented pseudo label (RxR).

    Args:
      topo: the agent's map.
      graph: the scan's navigation graph.
      walked: every viewpoint walked so far, start first, ending on the current node.
      reference: the expert path.
      choosable: bool ``[max_nodes]`` over slots (slot 0 = stop).
      margin: the nDTW threshold in metres.

    Returns:
      Stop (0) when the agent stands on the reference's last viewpoint (as the reference's
      ``_teacher_action_r4r``: the fidelity expert stops only at the goal); otherwise the
      choosable non-stop slot ``s`` maximising ``nDTW(walked + shortest_path(current,
      vps[s])[1:], reference)`` on the scan graph (ties: the lowest slot); stop when no other
      slot is choosable.
    """
    walked = list(walked)
    cur = topo.current_viewpoint
    if cur == reference[-1]:
        return STOP
    if not walked or walked[-1] != cur:
        walked = walked + [cur]
    slots = _slots(topo, choosable)
    if not slots:
        return STOP
    paths = [walked + graph.shortest_path(cur, topo.vps[s])[1:] for s in slots]
    score = ndtw(graph, paths, reference, margin)
    first = int(np.flatnonzero(score >= score.max() - TIE_TOL)[0])
    return int(slots[first])


def path_target(topo: TopoMap, reference: Sequence[str], t: int, choosable: np.ndarray) -> int:
    """Teacher forcing's label (the reference's imitation learning): at decision ``t`` of an
    agent that has followed the expert path, the slot of ``reference[t + 1]`` (stop at its
    end); -1 when that node cannot be chosen (a path that returns to a visited node), for the
    caller to fall back on the expert of :func:`goal_target` / :func:`fidelity_target`."""
    if topo.current_viewpoint != reference[min(t, len(reference) - 1)]:
        return -1
    if t >= len(reference) - 1:
        return STOP
    s = topo.slot.get(reference[t + 1])
    if s is None or not choosable[s]:
        return -1
    return int(s)
