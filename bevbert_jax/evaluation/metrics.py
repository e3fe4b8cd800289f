"""Vectorised VLN metrics: TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS (R2R / RxR) and REVERIE's
SR, OSR, SPL, RGS, RGSPL.

Conventions (those of the reference evaluators, see the project's data notes):

- every distance is a shortest-path distance on the scan's navigation graph (``NavGraph
  .distances``); the trajectory length TL sums them over consecutive viewpoints of the
  trajectory (for a valid trajectory these are its edge lengths);
- navigation error NE = d(final viewpoint, goal), goal = last viewpoint of the reference path;
  success SR = NE < 3.0 m (strict); oracle success OSR = min over visited viewpoints < 3.0 m;
- SPL = S * L / max(TL, L). ``spl="shortest"`` (default, the R2R / REVERIE papers' definition):
  L = d(start, goal). ``spl="expert"`` (the BEVBert / DUET scorer): L = the reference path's
  length. When TL = L = 0 the ratio is taken as 1 (nothing to walk, nothing walked);
- nDTW = exp(-DTW(P, R) / (|R| * 3.0)) with the graph distance as the DTW cost (Ilharco et
  al. 2019); SDTW = SR * nDTW;
- CLS = PC * LS (Jain et al. 2019, d_th = 3.0): PC = mean over reference nodes r of
  exp(-min_p d(r, p) / d_th); EPL = PC * PL(R); LS = EPL / (EPL + |EPL - PL(P)|) (1 when both
  are 0); PL = path length;
- REVERIE: success = the final viewpoint is one of the viewpoints from which the target object
  is visible (a ``BBoxes.json`` entry with a non-empty ``visible_pos``); OSR = any visited
  viewpoint is; RGS = predicted object id == target id. ``rgs="any"`` (default) counts it
  wherever the agent stopped, as DUET's / BEVBert's REVERIE scorer does; their agents choose the
  object among those seen at the stop viewpoint, so for them RGS implies navigation success.
  A file that never moves but names the right id would score RGS 1 that way: ``rgs="at_stop"``
  also requires the target to be visible from the final viewpoint (RGS <= SR per item; equal
  numbers for agents that ground only what they see). RGSPL = RGS * L / max(TL, L) with the
  same L as SPL.

Trajectories here are *collapsed*: consecutive repeats of a viewpoint (a turn in place, a stop
entry) are removed before scoring, so a trajectory is the sequence of viewpoints the agent
stood at. This changes only DTW-based scores of files that repeat viewpoints.

Everything works on padded integer batches: ``pred [B, P]`` / ``ref [B, R]`` node indices into
each item's scan graph plus lengths. A :class:`DistanceTable` concatenates the all-pairs
distance matrices of the scans involved into one flat array, so any batch of (scan, a, b)
triples is looked up with one gather, and DTW runs as one anti-diagonal dynamic programme over
the whole batch.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

ERROR_MARGIN = 3.0  # metres: success radius, nDTW / CLS threshold
SPL_MODES = ("shortest", "expert")
RGS_MODES = ("any", "at_stop")
R2R_METRICS = ("tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls")
REVERIE_METRICS = ("tl", "ne", "sr", "osr", "spl", "rgs", "rgspl")
# metrics averaged as rates (fractions in [0, 1]); the others are metres
RATE_METRICS = ("sr", "osr", "spl", "ndtw", "sdtw", "cls", "rgs", "rgspl")


class DistanceTable:
    """All-pairs shortest-path distances of several scans in one flat array.

    Args:
      graphs: ``scan -> NavGraph`` (anything with ``.distances [N, N]``) for the scans needed.
    """

    def __init__(self, graphs: Mapping[str, object]):
        self.scans = list(graphs)
        self.scan_index = {s: k for k, s in enumerate(self.scans)}
        mats = [np.asarray(graphs[s].distances, dtype=np.float64) for s in self.scans]
        self.sizes = np.array([m.shape[0] for m in mats], dtype=np.int64)  # [S]
        sq = self.sizes * self.sizes
        self.offsets = np.concatenate([[0], np.cumsum(sq)[:-1]]).astype(np.int64)  # [S]
        self.flat = np.concatenate([m.ravel() for m in mats]) if mats else np.zeros(0)  # [sum N^2]

    def lookup(self, scan: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """d(a, b) in scan, broadcasting ``scan``, ``a`` and ``b`` (integer arrays)."""
        scan = np.asarray(scan, dtype=np.int64)
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        return self.flat[self.offsets[scan] + a * self.sizes[scan] + b]


def pad_paths(paths: Sequence[Sequence[int]], min_len: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pads integer paths into ``([B, T], lengths [B])``; padding repeats the last node.

    Repeating the last node (instead of a sentinel) keeps every padded entry a valid index, so
    lookups need no masking before the gather; reductions still mask by length.
    """
    lengths = np.array([len(p) for p in paths], dtype=np.int64)
    if np.any(lengths < min_len):
        raise ValueError(f"paths must have at least {min_len} node(s)")
    t = int(lengths.max()) if len(paths) else 1
    out = np.zeros((len(paths), max(t, 1)), dtype=np.int64)
    for k, p in enumerate(paths):
        n = len(p)
        if n:
            out[k, :n] = p
            out[k, n:] = p[-1]
    return out, lengths


def collapse_repeats(path: Sequence) -> list:
    """Drops consecutive repeats: ``[a, a, b, b, a] -> [a, b, a]``."""
    out = []
    for x in path:
        if not out or out[-1] != x:
            out.append(x)
    return out


def dtw(cost: np.ndarray, p_len: np.ndarray, r_len: np.ndarray) -> np.ndarray:
    """Batched dynamic time warping distance.

    ``D[i, j] = cost[i-1, j-1] + min(D[i-1, j], D[i, j-1], D[i-1, j-1])`` with ``D[0, 0] = 0``
    and ``D = inf`` elsewhere on the borders; the result is ``D[p_len, r_len]``. The recurrence
    is evaluated one anti-diagonal (i + j = k) at a time, vectorised over the batch and the
    diagonal; padded cells (beyond an item's lengths) never feed the cells that are read back.

    Args:
      cost: [B, P, R] step costs.
      p_len: [B] prediction lengths (>= 1, <= P).
      r_len: [B] reference lengths (>= 1, <= R).

    Returns:
      [B] DTW distances.
    """
    b, p, r = cost.shape
    d = np.full((b, p + 1, r + 1), np.inf)  # [B, P+1, R+1]
    d[:, 0, 0] = 0.0
    for k in range(2, p + r + 1):
        i = np.arange(max(1, k - r), min(p, k - 1) + 1)
        j = k - i
        best = np.minimum(np.minimum(d[:, i - 1, j], d[:, i, j - 1]), d[:, i - 1, j - 1])
        d[:, i, j] = cost[:, i - 1, j - 1] + best
    return d[np.arange(b), p_len, r_len]


def _path_length(
    table: DistanceTable, scan: np.ndarray, path: np.ndarray, length: np.ndarray
) -> np.ndarray:
    """Sum of d(path[t], path[t+1]) for t < length - 1 -> [B]."""
    if path.shape[1] < 2:
        return np.zeros(path.shape[0])
    steps = table.lookup(scan[:, None], path[:, :-1], path[:, 1:])  # [B, T-1]
    valid = np.arange(path.shape[1] - 1)[None, :] < (length[:, None] - 1)
    return np.where(valid, steps, 0.0).sum(axis=1)


def _spl_like(success: np.ndarray, tl: np.ndarray, ell: np.ndarray) -> np.ndarray:
    denom = np.maximum(tl, ell)
    ratio = np.divide(ell, denom, out=np.ones_like(ell), where=denom > 0)
    return success * ratio


def _check_spl(spl: str) -> None:
    if spl not in SPL_MODES:
        raise ValueError(f"spl={spl!r}; use one of {', '.join(SPL_MODES)}")


def _chunks(order: np.ndarray, size: int) -> Iterable[np.ndarray]:
    for s in range(0, len(order), size):
        yield order[s : s + size]


def navigation_scores(
    table: DistanceTable,
    scan: np.ndarray,
    pred: Sequence[Sequence[int]],
    ref: Sequence[Sequence[int]],
    *,
    spl: str = "shortest",
    margin: float = ERROR_MARGIN,
    chunk: int = 512,
) -> dict[str, np.ndarray]:
    """Per-trajectory R2R / RxR metrics.

    Args:
      table: distances of the scans named by ``scan``.
      scan: [B] scan index of each item in ``table``.
      pred: B predicted node-index paths (collapsed, starting at the start node).
      ref: B reference node-index paths (start ... goal).
      spl: "shortest" (L = d(start, goal)) or "expert" (L = reference path length).
      margin: success radius and DTW / CLS threshold in metres.
      chunk: items per DTW batch (items are sorted by length first to limit padding).

    Returns:
      ``{name: [B] float64}`` for tl, ne, oe (oracle error), sr, osr, spl, dtw, ndtw, sdtw, cls.
    """
    _check_spl(spl)
    scan = np.asarray(scan, dtype=np.int64)
    n = len(pred)
    if len(ref) != n or len(scan) != n:
        raise ValueError("scan, pred and ref must have the same length")
    out = {
        k: np.zeros(n) for k in ("tl", "ne", "oe", "sr", "osr", "spl", "dtw", "ndtw", "sdtw", "cls")
    }
    if n == 0:
        return out
    p_all = np.array([len(x) for x in pred])
    r_all = np.array([len(x) for x in ref])
    # sort by (pred, ref) length so each chunk pads little
    order = np.lexsort((r_all, p_all))
    for idx in _chunks(order, chunk):
        s = scan[idx]
        pp, pl = pad_paths([pred[k] for k in idx])  # [b, P]
        rr, rl = pad_paths([ref[k] for k in idx])  # [b, R]
        rows = np.arange(len(idx))
        start, goal = rr[:, 0], rr[rows, rl - 1]
        cost = table.lookup(s[:, None, None], pp[:, :, None], rr[:, None, :])  # [b, P, R]
        pmask = np.arange(pp.shape[1])[None, :] < pl[:, None]  # [b, P]
        rmask = np.arange(rr.shape[1])[None, :] < rl[:, None]  # [b, R]

        tl = _path_length(table, s, pp, pl)
        ref_len = _path_length(table, s, rr, rl)
        to_goal = table.lookup(s[:, None], pp, goal[:, None])  # [b, P]
        ne = to_goal[rows, pl - 1]
        oe = np.where(pmask, to_goal, np.inf).min(axis=1)
        sr = (ne < margin).astype(np.float64)
        osr = (oe < margin).astype(np.float64)
        ell = table.lookup(s, start, goal) if spl == "shortest" else ref_len
        d = dtw(cost, pl, rl)
        ndtw = np.exp(-d / (rl * margin))
        # CLS: coverage of each reference node by its nearest predicted node
        nearest = np.where(pmask[:, :, None], cost, np.inf).min(axis=1)  # [b, R]
        pc = np.where(rmask, np.exp(-nearest / margin), 0.0).sum(axis=1) / rl
        epl = pc * ref_len
        denom = epl + np.abs(epl - tl)
        ls = np.divide(epl, denom, out=np.ones_like(epl), where=denom > 0)

        out["tl"][idx] = tl
        out["ne"][idx] = ne
        out["oe"][idx] = oe
        out["sr"][idx] = sr
        out["osr"][idx] = osr
        out["spl"][idx] = _spl_like(sr, tl, ell)
        out["dtw"][idx] = d
        out["ndtw"][idx] = ndtw
        out["sdtw"][idx] = sr * ndtw
        out["cls"][idx] = pc * ls
    return out


def reverie_scores(
    table: DistanceTable,
    scan: np.ndarray,
    pred: Sequence[Sequence[int]],
    ref: Sequence[Sequence[int]],
    goals: Sequence[Iterable[int]],
    pred_obj: Sequence[int | None],
    obj: Sequence[int],
    *,
    spl: str = "shortest",
    rgs: str = "any",
    chunk: int = 2048,
) -> dict[str, np.ndarray]:
    """Per-trajectory REVERIE metrics.

    Args:
      table: distances of the scans named by ``scan``.
      scan: [B] scan index of each item in ``table``.
      pred: B predicted node-index paths (collapsed, starting at the start node).
      ref: B reference node-index paths (start ... the annotated goal viewpoint).
      goals: for each item the node indices from which the target object is visible.
      pred_obj: [B] predicted object ids (None counts as wrong).
      obj: [B] target object ids.
      spl: "shortest" (L = d(start, reference goal)) or "expert" (L = reference path length).
      rgs: "any" (object id right, DUET's scorer) or "at_stop" (and visible from the stop).
      chunk: items per batch.

    Returns:
      ``{name: [B] float64}`` for tl, ne (to the reference goal), sr, osr, spl, rgs, rgspl.
    """
    _check_spl(spl)
    if rgs not in RGS_MODES:
        raise ValueError(f"rgs={rgs!r}; use one of {', '.join(RGS_MODES)}")
    scan = np.asarray(scan, dtype=np.int64)
    n = len(pred)
    if not (len(ref) == len(goals) == len(pred_obj) == len(obj) == len(scan) == n):
        raise ValueError("scan, pred, ref, goals, pred_obj and obj must have the same length")
    out = {k: np.zeros(n) for k in ("tl", "ne", "sr", "osr", "spl", "rgs", "rgspl")}
    if n == 0:
        return out
    right = np.array(
        [p is not None and int(p) == int(o) for p, o in zip(pred_obj, obj)], dtype=np.float64
    )
    for idx in _chunks(np.argsort([len(x) for x in pred], kind="stable"), chunk):
        s = scan[idx]
        rows = np.arange(len(idx))
        pp, pl = pad_paths([pred[k] for k in idx])  # [b, P]
        rr, rl = pad_paths([ref[k] for k in idx])  # [b, R]
        pmask = np.arange(pp.shape[1])[None, :] < pl[:, None]
        # goal membership with one isin on (row, node) keys
        width = int(table.sizes[s].max())  # node indices are < width
        goal_keys = np.array(
            [r * width + int(v) for r, k in enumerate(idx) for v in goals[k]], dtype=np.int64
        )
        in_goal = np.isin(rows[:, None] * width + pp, goal_keys) & pmask  # [b, P]
        tl = _path_length(table, s, pp, pl)
        start, goal = rr[:, 0], rr[rows, rl - 1]
        ell = table.lookup(s, start, goal) if spl == "shortest" else _path_length(table, s, rr, rl)
        sr = in_goal[rows, pl - 1].astype(np.float64)
        out["tl"][idx] = tl
        out["ne"][idx] = table.lookup(s, pp[rows, pl - 1], goal)
        out["sr"][idx] = sr
        out["osr"][idx] = in_goal.any(axis=1).astype(np.float64)
        out["spl"][idx] = _spl_like(sr, tl, ell)
        grounded = right[idx] * sr if rgs == "at_stop" else right[idx]
        out["rgs"][idx] = grounded
        out["rgspl"][idx] = _spl_like(grounded, tl, ell)
    return out


def aggregate(
    per_item: Mapping[str, np.ndarray], names: Sequence[str], valid: np.ndarray | None = None
) -> dict[str, float]:
    """Means of per-item scores.

    Rates (sr, osr, spl, ndtw, sdtw, cls, rgs, rgspl) average over every item, so an invalid
    item, which scores 0, counts as a failure; distances (tl, ne) average over ``valid`` items
    only (an unscorable trajectory has no length).

    Args:
      per_item: ``{name: [B]}``.
      names: metric names to aggregate.
      valid: [B] bool, items that were scored (default all).

    Returns:
      ``{name: float}``; NaN for a distance when no item is valid.
    """
    out = {}
    for k in names:
        v = np.asarray(per_item[k], dtype=np.float64)
        if k in RATE_METRICS:
            out[k] = float(np.where(np.isfinite(v), v, 0.0).mean()) if len(v) else float("nan")
        else:
            m = np.ones(len(v), bool) if valid is None else np.asarray(valid, bool)
            out[k] = float(v[m].mean()) if m.any() else float("nan")
    return out
