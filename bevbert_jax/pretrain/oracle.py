"""The text-free oracle of HSAP: which expert decisions can be made without the instruction.

An agent that knows the house's graph and how paths are drawn, but not the instruction, can
still make most of an expert's decisions: expert paths are shortest paths whose number of
edges lies in a known range (the synthetic world draws them uniformly among such pairs; R2R's
are 4-6 edges). At step ``t`` of a path from ``start`` the goals still possible are those whose
shortest path from ``start`` begins with the walked prefix; each votes for its next node (or
stop, where it is the current node), and the oracle takes the decision with the most votes.
Where that is the expert's decision, the label teaches layout; where it is not, only the
instruction can tell (the decisions that reward reading).

:func:`text_free_hits` scores every sample of a maps split this way. Pre-training uses it to
draw the samples the oracle gets wrong more often (``tasks.hsap_text_repeat``,
:class:`~bevbert_jax.pretrain.input.TrainPipeline`). The edge range is the split's own: the
fewest and most edges of its expert paths.
"""

from __future__ import annotations

import functools

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.world.scenes import path_ends

STOP = -1


def decision(graph, prefix: list[int], lo: int, hi: int, ends=None) -> int:
    """The oracle's decision after walking ``prefix`` (node indices, the start first): the next
    node most of the still possible goals' shortest paths take, or :data:`STOP`; ties and an
    empty goal set give ``-2`` (no decision: the oracle would guess)."""
    start, t = prefix[0], len(prefix) - 1
    ends = path_ends(graph, start, lo, hi) if ends is None else ends
    votes: dict[int, int] = {}
    for g in ends:
        p = graph.shortest_path_indices(start, int(g))
        if p[: t + 1] != prefix:
            continue
        nxt = STOP if len(p) == t + 1 else p[t + 1]
        votes[nxt] = votes.get(nxt, 0) + 1
    if not votes:
        return -2
    best = max(votes.values())
    top = [k for k, v in votes.items() if v == best]
    return top[0] if len(top) == 1 else -2


def text_free_hits(ds, items, graph_of) -> np.ndarray:
    """bool ``[M]``: for every sample of a maps split, whether the text-free oracle makes the
    expert's decision there.

    Args:
      ds: the split's :class:`~bevbert_jax.maps.dataset.MapsDataset` (samples table rows
        ``(instruction, record, t, L)``).
      items: the split's instruction items (:func:`bevbert_jax.world.inputs.load_items`).
      graph_of: ``scan -> NavGraph``.
    """
    by_id = {str(it.instr_id): it for it in items}
    ids = ds.instr_ids()
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise DataError(
            f"{ds.directory}: {len(missing)} instructions of the maps (e.g. {missing[0]}) are "
            "not in the split's annotations; rebuild the maps from these annotations"
        )
    edges = [len(by_id[i].path) - 1 for i in ids]
    lo, hi = min(edges), max(edges)

    @functools.cache
    def ends(scan: str, start: int) -> np.ndarray:
        return path_ends(graph_of(scan), start, lo, hi)

    @functools.cache
    def hit(instr: int, t: int) -> bool:
        it = by_id[ids[instr]]
        g = graph_of(it.scan)
        path = [g.node(v) for v in it.path]
        expert = STOP if t == len(path) - 1 else path[t + 1]
        return decision(g, path[: t + 1], lo, hi, ends(it.scan, path[0])) == expert

    table = np.asarray(ds.samples)
    return np.array([hit(int(r[0]), int(r[2])) for r in table], bool)
