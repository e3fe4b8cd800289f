"""Writes tests/data/metric_golden.npz: inputs and the maps an independent per-point loop gives.

The loop uses only ``math`` (float64, one point at a time, the paper's formulas written out), not
the library. Points within 1e-4 of a cell border or of the height threshold get depth 0, so a
float32 build cannot round them into another cell. Run it again only when the cases change:
``python tests/data/make_metric_golden.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

B, K, V, G, D, S, CELL, HEIGHT = 2, 3, 12, 14, 3, 11, 0.5, 0.5
EPS = 1e-4


def splat(z, r, c, view_heading, node, agent, heading):
    """(row, col) of one grid point, or None (dropped / too close to a border to be golden)."""
    x, y = (c + 0.5 - 7) / 7 * z, (r + 0.5 - 7) / 7 * z  # camera right, down (focal 7 cells)
    sh, ch = math.sin(view_heading), math.cos(view_heading)
    world = (
        node[0] + z * sh + x * ch,  # forward (sin h, cos h, 0), right (cos h, -sin h, 0)
        node[1] + z * ch - x * sh,
        node[2] - y,
    )
    rel = [w - a for w, a in zip(world, agent)]
    if abs(rel[2] - HEIGHT) < EPS:
        return "near"
    if rel[2] > HEIGHT:
        return None
    ahead = rel[0] * math.sin(heading) + rel[1] * math.cos(heading)
    right = rel[0] * math.cos(heading) - rel[1] * math.sin(heading)
    u, w = ahead / CELL + 0.5, right / CELL + 0.5
    if min(abs(u - round(u)), abs(w - round(w))) < EPS:
        return "near"
    row, col = S // 2 - math.floor(u), S // 2 + math.floor(w)
    return (row, col) if 0 <= row < S and 0 <= col < S else None


def main() -> None:
    rng = np.random.default_rng(2026)
    feats = rng.integers(-8, 9, (B, K, V, G, G, D)).astype(np.int8)
    depth = rng.uniform(0.0, 4.0, (B, K, V, G, G)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    hd = rng.uniform(0, 2 * np.pi, (B, K, 1)) + np.arange(V) * math.radians(30)
    pos = np.concatenate(
        [rng.uniform(-1.5, 1.5, (B, K, 2)) + [30.0, -20.0], rng.uniform(1.2, 1.8, (B, K, 1))],
        axis=-1,
    )
    heading = rng.uniform(0, 2 * np.pi, B)
    # the loop reads the float32 values the file stores
    hd, pos, heading = (np.float32(a).astype(np.float64) for a in (hd, pos, heading))
    sem = rng.integers(0, 42, (B, K, V, G, G)).astype(np.uint8)
    mask = np.ones((B, K), bool)
    mask[1, -1] = False  # a padded node: ignored, whatever it holds
    depth[1, -1, 0, 0, 0] = np.nan
    sums = np.zeros((B, S, S, D))
    counts = np.zeros((B, S, S), np.int32)
    labels = np.zeros((B, S, S, 40), bool)
    cells = np.full((B, K, V, G, G), S * S, np.int32)
    for b in range(B):
        agent = pos[b, 0]
        for k in range(K):
            for v in range(V):
                for r in range(G):
                    for c in range(G):
                        z = float(depth[b, k, v, r, c])
                        if not mask[b, k] or not z > 0:
                            continue
                        cell = splat(z, r, c, hd[b, k, v], pos[b, k], agent, heading[b])
                        if cell == "near":
                            depth[b, k, v, r, c] = 0.0
                            continue
                        if cell is None:
                            continue
                        row, col = cell
                        cells[b, k, v, r, c] = row * S + col
                        sums[b, row, col] += feats[b, k, v, r, c]
                        counts[b, row, col] += 1
                        if 1 <= sem[b, k, v, r, c] <= 40:
                            labels[b, row, col, sem[b, k, v, r, c] - 1] = True
    np.savez_compressed(
        Path(__file__).with_name("metric_golden.npz"),
        feats=feats,
        depth=depth,
        view_headings=np.float32(hd),
        positions=np.float32(pos),
        agent_heading=np.float32(heading),
        semantics=sem,
        node_mask=mask,
        cells=cells,
        means=(sums / np.maximum(counts, 1)[..., None]).astype(np.float32),
        counts=counts,
        labels=np.packbits(labels, axis=-1),
        map_scale=S,
        cell_size=CELL,
        height_threshold=HEIGHT,
    )


if __name__ == "__main__":
    main()
