"""Standard errors of success rates, and paired differences between two agents.

The episodes of one path are not independent: a split has ``instructions_per_path``
instructions a path, and an instruction-blind agent walks all of them the same way. So every
standard error here treats the path as the unit (the cluster-robust standard error of a mean:
the spread of the paths' sums about the mean, with the ``G / (G - 1)`` small-sample factor),
which is the binomial ``sqrt(p (1 - p) / n)`` when every path has one episode.

A paired difference compares two agents on the same episodes (the same ``instr_id``s): its
standard error is that of the per-episode differences, far smaller than the two separate
errors combined when the agents succeed on many of the same episodes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def path_of(instr_id: str) -> str:
    """The path an ``instr_id`` ``{path_id}_{k}`` belongs to (the id itself without ``_k``)."""
    head, sep, tail = str(instr_id).rpartition("_")
    return head if sep and tail.isdigit() else str(instr_id)


def clustered_mean(values: Sequence[float], clusters: Sequence[str]) -> tuple[float, float]:
    """``(mean, standard error)`` of ``values`` whose entries group into ``clusters`` (one
    label per value); the standard error is NaN with fewer than 2 clusters."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    labels, group = np.unique(np.asarray(clusters, object).astype(str), return_inverse=True)
    g = len(labels)
    mean = float(v.mean())
    if g < 2:
        return mean, float("nan")
    resid = np.bincount(group, weights=v - mean, minlength=g)
    se = float(np.sqrt(g / (g - 1) * np.sum(resid**2)) / v.size)
    return mean, se


def paired_difference(a: Mapping[str, float], b: Mapping[str, float]) -> tuple[float, float, int]:
    """``(mean of a - b, its standard error, episodes)`` over the ``instr_id``s both hold,
    clustered by path (:func:`path_of`)."""
    ids = sorted(set(a) & set(b))
    diff = [float(a[i]) - float(b[i]) for i in ids]
    mean, se = clustered_mean(diff, [path_of(i) for i in ids])
    return mean, se, len(ids)
