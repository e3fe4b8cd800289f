"""Drawing a synthetic house: floor plan, rooms, furniture, navigation graph and a path."""

from __future__ import annotations

import csv
import functools
import textwrap
from collections.abc import Sequence
from importlib import resources

import numpy as np
from matplotlib.patches import Circle, Rectangle

from bevbert_jax.synthetic.house import House

ROOM_COLOURS = {
    "hallway": "#eeeeee",
    "living room": "#fde9c9",
    "kitchen": "#d9f0d3",
    "bedroom": "#dbe5f7",
    "bathroom": "#d3f0f0",
    "dining room": "#f7e1d7",
    "office": "#ece2f4",
    "laundry room": "#e5e5cc",
    "family room": "#fbe0e8",
    "gym": "#e0e0f0",
    "library": "#efe6d2",
}


@functools.lru_cache(maxsize=1)
def _class_colours() -> dict[int, str]:
    """mpcat40 index -> its colour in the packaged mpcat40.tsv."""
    text = resources.files("bevbert_jax").joinpath("assets/mpcat40.tsv").read_text()
    return {
        int(r["mpcat40index"]): r["hex"] for r in csv.DictReader(text.splitlines(), delimiter="\t")
    }


def draw_house(
    house: House,
    path: Sequence[str] | None = None,
    title: str = "",
    instruction: str = "",
    ax=None,
    label_objects: bool = True,
    show_graph: bool = True,
):
    """Draws ``house`` on a matplotlib axis (made if ``None``); returns the figure.

    Args:
      house: the floor plan with viewpoints and edges.
      path: viewpoint ids of an expert path to draw over the graph (start yellow, goal green).
      title: figure title.
      instruction: wrapped under the title.
      ax: an existing axis.
      label_objects: write each object's name beside it.
      show_graph: draw the viewpoints and edges (off: the caller draws its own graph on top).
    """
    import matplotlib  # lazy: start-up (Agg is chosen before pyplot loads)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: start-up

    if ax is None:
        fig, ax = plt.subplots(figsize=(13, 11))
    else:
        fig = ax.figure
    _draw_rooms(ax, house)
    _draw_objects(ax, house, label_objects)
    pos = house.vp_pos
    if show_graph:
        for a, b in house.edges:
            ax.plot(pos[[a, b], 0], pos[[a, b], 1], color="#4a7bd0", lw=0.8, alpha=0.7, zorder=5)
        ax.scatter(pos[:, 0], pos[:, 1], s=14, color="#1f4fa0", zorder=6)
    if path:
        _draw_path(ax, house, path)
    rects = np.array([r.rect for r in house.rooms])
    ax.set_xlim(rects[:, 0].min() - 0.5, rects[:, 2].max() + 0.5)
    ax.set_ylim(rects[:, 1].min() - 0.5, rects[:, 3].max() + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    text = title
    if instruction:
        text += "\n" + "\n".join(textwrap.wrap(instruction, 110))
    ax.set_title(text, fontsize=9, loc="left")
    return fig


def _draw_rooms(ax, house: House) -> None:
    """Room floors with their names, then the walls (lintels over doors light)."""
    for r in house.rooms:
        x0, y0, x1, y1 = r.rect
        ax.add_patch(
            Rectangle((x0, y0), x1 - x0, y1 - y0, color=ROOM_COLOURS.get(r.type, "#fff"), zorder=0)
        )
        ax.text(
            (x0 + x1) / 2,
            (y0 + y1) / 2,
            r.type.upper(),
            ha="center",
            va="center",
            fontsize=9,
            color="#555",
            alpha=0.8,
            zorder=1,
            fontweight="bold",
        )
    for b in house.walls:
        colour = "#222" if b[2] < 0.5 else "#bbb"  # lintels over doors drawn light
        ax.add_patch(
            Rectangle(
                (b[0], b[1]), b[3] - b[0], b[4] - b[1], color=colour, zorder=3 if b[2] < 0.5 else 2
            )
        )


def _draw_objects(ax, house: House, label_objects: bool) -> None:
    """Each object's footprint (cylinder and boxes) in its class colour, optionally named."""
    for o in house.objects:
        colour = _class_colours().get(o.cls, "#7f7f7f")
        if o.cyl is not None:
            ax.add_patch(
                Circle(
                    o.cyl[:2],
                    o.cyl[2],
                    facecolor=colour,
                    edgecolor="#333",
                    lw=0.5,
                    zorder=4,
                    alpha=0.9,
                )
            )
        for b in o.boxes:
            ax.add_patch(
                Rectangle(
                    (b[0], b[1]),
                    b[3] - b[0],
                    b[4] - b[1],
                    facecolor=colour,
                    edgecolor="#333",
                    lw=0.5,
                    zorder=4 + (o.support >= 0),
                    alpha=0.9,
                )
            )
        if label_objects and o.kind not in ("curtain", "door"):
            c = o.centre
            ax.text(
                c[0], c[1], o.kind, fontsize=5.5, ha="center", va="center", zorder=8, color="#111"
            )


def _draw_path(ax, house: House, path: Sequence[str]) -> None:
    """The expert path as arrows, its start yellow and its goal green."""
    idx = {v: k for k, v in enumerate(house.vp_ids)}
    p = house.vp_pos[[idx[v] for v in path]]
    ax.plot(p[:, 0], p[:, 1], color="#d62728", lw=2.8, zorder=7)
    for k in range(len(p) - 1):
        ax.annotate(
            "",
            xy=p[k + 1, :2],
            xytext=p[k, :2],
            zorder=7,
            arrowprops=dict(arrowstyle="->", color="#d62728", lw=2.0),
        )
    ax.scatter(p[:1, 0], p[:1, 1], s=160, color="#ffd92f", edgecolor="k", zorder=9, label="start")
    ax.scatter(p[-1:, 0], p[-1:, 1], s=160, color="#2ca02c", edgecolor="k", zorder=9, label="goal")
    ax.legend(loc="upper right", fontsize=8)
