"""A built sample's metric map beside its topo map, as an image (``bevbert-jax show-map``).

Left: the egocentric metric map, each observed cell coloured by the most frequent mpcat40
class of the points that fell into it (light grey: observed but unlabelled; white: empty), the
agent as a red triangle in the centre cell pointing forward (up), and the current node's
navigable candidates as circles in their cells, labelled with their node slots; a candidate
beyond the map's window sits in the edge cell the model sees it in (a dashed orange circle) and
is drawn where it really is, outside the window, joined to that cell by a dotted line. Right:
the topo map in the same egocentric frame (forward up): visited nodes blue, the current node
red, ghosts hollow, the edges the agent has observed, the metric map's extent as a dashed square.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.patches import Patch, Polygon, Rectangle

from bevbert_jax import fileio, geometry
from bevbert_jax.world import classes


def semantic_argmax(rec: dict, store, map_scale: int):
    """Most frequent mpcat40 class (1..40) per cell [S, S]; 0 where no labelled point fell."""

    m = map_scale * map_scale
    cells = np.asarray(rec["point_cells"]).reshape(-1).astype(np.int64)
    if "semantics" not in store.fields:
        return np.zeros((map_scale, map_scale), np.int64)
    sem = np.concatenate(
        [
            np.asarray(store.get(rec["scan"], vp, fields=("semantics",))["semantics"]).reshape(-1)
            for vp in rec["kappa_vps"]
        ]
    )
    ok = (cells < m) & (sem >= 1) & (sem <= classes.NUM_CLASSES)
    hist = np.zeros((m, classes.NUM_CLASSES + 1), np.int64)
    np.add.at(hist, (cells[ok], sem[ok].astype(np.int64)), 1)
    best = hist.argmax(axis=1)
    return np.where(hist.sum(axis=1) > 0, best, 0).reshape(map_scale, map_scale)


def clipped_candidates(
    node_cell, positions, current: int, heading: float, map_scale: int, cell_size: float
):
    """The local-action-space nodes (``node_cell >= 0``, not stop) that lie beyond the map's
    window, as ``{slot: (row, col)}`` of their true (unclamped, fractional) cell coordinates."""

    pos = np.asarray(positions, np.float64)
    fwd, right, _ = geometry.egocentric(pos, pos[current], heading)
    c = map_scale // 2
    out = {}
    for s in np.flatnonzero(np.asarray(node_cell) >= 0):
        if s == 0 or s >= len(pos):
            continue
        row, col = c - fwd[s] / cell_size, c + right[s] / cell_size
        if not (-0.5 <= row < map_scale - 0.5 and -0.5 <= col < map_scale - 0.5):
            out[int(s)] = (float(row), float(col))
    return out


def render(ds, index: int, path: str | os.PathLike, dpi: int = 120, fmt: str | None = None) -> Path:
    """Draws sample ``index`` of a :class:`bevbert_jax.maps.dataset.MapsDataset` to ``path``
    in ``fmt`` (default: the format ``path``'s suffix names, e.g. png, pdf, svg, jpg)."""
    import matplotlib  # lazy: start-up (Agg is chosen before pyplot loads)

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # lazy: start-up

    x, meta = ds[index], ds.meta(index)
    rec = ds.record(meta["record"])
    S = int(ds.sizes["S"])
    cell = float(ds.manifest["maps"]["cell_size"])
    pos = np.asarray(meta["node_positions"], np.float64)  # [n, 3], row 0 = stop
    cur = int(np.flatnonzero(x["node_step_ids"] == x["node_step_ids"].max())[0])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6))
    _draw_metric(ax0, plt, x, meta, rec, ds.store, S, cell, pos, cur)
    _draw_topo(ax1, x, meta, S, cell, pos, cur)
    fig.suptitle(
        f"{meta['instr_id']}  scan {meta['scan']}  step {meta['t'] + 1}/"
        f"{meta['path_len']}  at {meta['vps'][-1]}",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = fileio.tmp_path(out)
    fig.savefig(tmp, dpi=dpi, format=fmt or out.suffix.lstrip(".").lower() or "png")
    plt.close(fig)
    fileio.commit(tmp, out)
    return out


def _draw_metric(ax0, plt, x, meta, rec, store, S: int, cell: float, pos, cur: int) -> None:
    """The metric map: cells by class, the agent, its candidates (those beyond the window too)."""
    sem = semantic_argmax(rec, store, S)
    palette = plt.get_cmap("tab20")(np.arange(20))
    palette = np.concatenate([palette, plt.get_cmap("tab20b")(np.arange(20))])  # [40, 4]
    img = np.ones((S, S, 3))
    img[x["map_mask"]] = 0.85
    labelled = sem > 0
    img[labelled] = palette[sem[labelled] - 1, :3]
    ax0.imshow(img, interpolation="nearest", extent=(-0.5, S - 0.5, S - 0.5, -0.5))
    ax0.set_xticks(np.arange(-0.5, S, 1), minor=True)
    ax0.set_yticks(np.arange(-0.5, S, 1), minor=True)
    ax0.grid(which="minor", color="0.7", lw=0.3)
    ax0.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    c = S // 2
    ax0.add_patch(
        Polygon([(c, c - 0.45), (c - 0.35, c + 0.35), (c + 0.35, c + 0.35)], color="red", zorder=3)
    )
    node_cell = x["node_cell"]
    clipped = clipped_candidates(node_cell, pos, cur, meta["heading"], S, cell)
    _draw_candidates(ax0, node_cell, clipped, S)
    if clipped:
        rows = [r for r, _ in clipped.values()] + [-0.5, S - 0.5]
        cols = [q for _, q in clipped.values()] + [-0.5, S - 0.5]
        ax0.set_xlim(min(cols) - 0.7, max(cols) + 0.7)
        ax0.set_ylim(max(rows) + 0.7, min(rows) - 0.7)
        ax0.add_patch(Rectangle((-0.5, -0.5), S, S, fill=False, color="0.3", lw=1))
        ax0.set_facecolor("0.93")  # outside the window
    present = sorted(set(sem[labelled].tolist()))
    names = classes.mpcat40()
    ax0.legend(
        handles=[Patch(color=palette[k - 1], label=names[k]) for k in present],
        loc="upper left",
        bbox_to_anchor=(1.0, 1.0),
        fontsize=7,
        frameon=False,
    )
    title = f"metric map {S}x{S} x {cell:g} m (kappa nodes: {len(rec['kappa_vps'])})"
    if clipped:
        title += f"\norange: beyond the window ({', '.join(map(str, clipped))})"
    ax0.set_title(title)


def _draw_candidates(ax0, node_cell, clipped, S: int) -> None:
    """Circles in the candidates' cells; one beyond the window also where it really is."""
    for s in np.flatnonzero(node_cell >= 0):
        if s == 0:
            continue
        r, q = divmod(int(node_cell[s]), S)
        if s in clipped:  # in the edge cell the model sees it in, and where it really is
            tr, tq = clipped[s]
            ax0.scatter(
                [q],
                [r],
                s=160,
                facecolors="none",
                edgecolors="tab:orange",
                lw=1.5,
                ls="--",
                zorder=4,
            )
            ax0.plot([q, tq], [r, tr], ls=":", color="tab:orange", lw=1, zorder=3, clip_on=False)
            ax0.scatter(
                [tq],
                [tr],
                s=160,
                facecolors="none",
                edgecolors="tab:orange",
                lw=1.5,
                zorder=4,
                clip_on=False,
            )
            ax0.annotate(
                str(s),
                (tq, tr),
                ha="center",
                va="center",
                fontsize=7,
                zorder=5,
                annotation_clip=False,
            )
            continue
        ax0.scatter([q], [r], s=160, facecolors="none", edgecolors="black", lw=1.5, zorder=4)
        ax0.annotate(str(s), (q, r), ha="center", va="center", fontsize=7, zorder=5)


def _draw_topo(ax1, x, meta, S: int, cell: float, pos, cur: int) -> None:
    """The topo map in the agent's frame, with the metric map's extent."""
    fwd, right, _ = geometry.egocentric(pos, pos[cur], meta["heading"])
    for a, b in np.asarray(meta["edges"], np.int64):
        ax1.plot([right[a], right[b]], [fwd[a], fwd[b]], color="0.6", lw=1, zorder=1)
    n = int(x["node_mask"].sum())
    visited = x["node_visited"]
    for s in range(1, n):
        if s == cur:
            style = dict(s=140, color="red", edgecolors="black")
        elif visited[s]:
            style = dict(s=110, color="tab:blue", edgecolors="black")
        else:
            style = dict(s=110, facecolors="white", edgecolors="0.3")
        ax1.scatter([right[s]], [fwd[s]], zorder=3, **style)
        ax1.annotate(
            str(s),
            (right[s], fwd[s]),
            ha="center",
            va="center",
            fontsize=7,
            zorder=4,
            color="white" if visited[s] else "black",
        )
    half = S * cell / 2
    ax1.add_patch(Rectangle((-half, -half), 2 * half, 2 * half, fill=False, ls="--", color="0.4"))
    ax1.arrow(
        0,
        0,
        0,
        0.6 * cell * max(1, S // 7),
        width=0.03 * half,
        color="red",
        zorder=5,
        length_includes_head=True,
    )
    ax1.set_aspect("equal")
    ax1.set_xlabel("right (m)")
    ax1.set_ylabel("forward (m)")
    ax1.set_title("topo map: current red, visited blue, ghosts hollow")
