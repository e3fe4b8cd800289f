"""Drawing one navigation episode: where the agent went, what it mapped, where it should have gone.

:func:`draw_episode` reads an episode log (the dict the rollout writes, one per line of
``episodes.jsonl``; the format is in the navigate spec) and draws, in the scan's horizontal
plane: the floor plan when a synthetic house is known (:func:`find_house`), the scan's
navigation graph lightly, the agent's topo map at the end of the episode (visited and ghost
nodes, the edges it observed), the walked trajectory (arrowed, each viewpoint numbered by the
steps that stood on it), the expert path, start / goal / stop markers, the instruction as the
title and a caption with the outcome (the stop's distance to the goal against the 3 m success
radius). :func:`check_episode` is the log-against-graph check it runs first.
"""

from __future__ import annotations

import json
import os
import re
import textwrap
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from bevbert_jax import fileio, synthetic
from bevbert_jax.errors import DataError
from bevbert_jax.evaluation.metrics import ERROR_MARGIN
from bevbert_jax.synthetic.plot import draw_house
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import layout

if TYPE_CHECKING:
    from bevbert_jax.synthetic.house import House
    from bevbert_jax.world.scenes import NavGraph

FIGSIZE = (10.0, 10.0)  # inches; fixed so that the image is FIGSIZE * dpi pixels
TITLE_WIDTH = 110  # characters per title line
TITLE_LINES = 8  # instruction lines kept (RxR instructions run to hundreds of words)
VIEW_MARGIN = 3.0  # metres around the episode's extent on a real scan (no floor plan)
MIN_HALF_VIEW = 6.0  # metres: at least a 12 m square
FLOOR_BAND = 1.5  # metres above / below the episode's viewpoints that count as its floors

# colours
GRAPH = "#b8b8b8"
MAP_EDGE = "#ff7f0e"
VISITED = "#1f77b4"
WALKED = "#d62728"
EXPERT = "#2ca02c"
START = "#ffd92f"


def _vp(entry: Any) -> Any:
    """The viewpoint of a trajectory entry (``[vp, heading, elevation]`` or a bare id)."""
    return entry[0] if isinstance(entry, (list, tuple)) and entry else entry


def walked(episode: dict) -> list[str]:
    """The viewpoints of the episode's trajectory, start first."""
    return [_vp(t) for t in episode.get("trajectory") or []]


def check_episode(episode: dict, graph: NavGraph) -> None:
    """DataError (naming the episode, the field and the viewpoint) if the log does not fit
    ``graph``: another scan, a trajectory or expert viewpoint that is not a node, a walked step
    that is not an edge, or a map node with neither a position nor a place in the graph."""
    name = f"episode {episode.get('instr_id')!r}"
    where = f"scan {graph.scan}" + (f" ({graph.source})" if graph.source else "")
    if episode.get("scan") != graph.scan:
        raise DataError(f"{name} is on scan {episode.get('scan')!r}, the graph is of {where}")
    vps = walked(episode)
    if not vps:
        raise DataError(f"{name}: empty trajectory; a log starts with the start viewpoint")
    for field, path in (("trajectory", vps), ("expert_path", episode.get("expert_path") or [])):
        for k, vp in enumerate(path):
            if vp not in graph:
                raise DataError(
                    f"{name}: {field} step {k} viewpoint {vp!r} is not a node of {where}; "
                    "was the log written for another connectivity folder (data.root / "
                    "data.connectivity_dir)?"
                )
    for k, (a, b) in enumerate(zip(vps[:-1], vps[1:])):
        if a != b and not graph.has_edge(a, b):
            raise DataError(
                f"{name}: trajectory step {k + 1} {a} -> {b} is not an edge of {where}; "
                "a trajectory lists every viewpoint walked"
            )
    for node in episode.get("nodes") or []:
        if not isinstance(node, dict) or not isinstance(node.get("vp"), str):
            raise DataError(f"{name}: map node {node!r} is not an object with a 'vp'")
        if node.get("position") is None and node.get("vp") not in graph:
            raise DataError(
                f"{name}: map node {node.get('vp')!r} has no position and is not a node of {where}"
            )


def find_house(root: str | os.PathLike, scan: str, graph: NavGraph | None = None) -> House | None:
    """The synthetic house of ``scan`` under a data root, or None (real data: no floor plan).

    The world's own ``floorplans/{scan}.json`` first; else, where the root is a synthetic world
    (``world.json`` with its config) and the scan one of its ``synNNNN`` houses, the house is
    rebuilt from that config (house ``i`` depends only on the seed and ``i``). A rebuilt house
    whose viewpoints differ from ``graph``'s is not used.
    """
    root = Path(root)
    if (root / "floorplans" / f"{scan}.json").is_file():
        return synthetic.load_floorplan(root, scan)
    m = re.fullmatch(r"syn(\d{4,})", scan)
    manifest = root / "world.json"
    if m is None or not manifest.is_file():
        return None
    try:
        wc = json.loads(manifest.read_text())["config"]
        house = synthetic.build_house(SimpleNamespace(**wc), int(m.group(1)))
    except Exception:  # a picture without a floor plan beats no picture
        return None
    if graph is not None and list(house.vp_ids) != list(graph.ids):
        return None
    return house


def outcome(episode: dict, graph: NavGraph) -> dict[str, Any]:
    """The numbers of the caption: stop viewpoint, its distance to the goal (None without an
    expert path), success (strictly under the 3 m radius, as the scorer), path length, steps."""
    vps = walked(episode)
    expert = episode.get("expert_path") or []
    stop = vps[-1]
    d_goal = graph.distance(stop, expert[-1]) if expert else None
    return dict(
        stop=stop,
        goal=expert[-1] if expert else None,
        distance=d_goal,
        success=None if d_goal is None else bool(d_goal < ERROR_MARGIN),
        length=graph.path_length(vps),
        moves=sum(a != b for a, b in zip(vps[:-1], vps[1:])),
        decisions=len(episode.get("decisions") or []),
    )


def _caption(episode: dict, o: dict[str, Any], house_shown: bool) -> str:
    if o["distance"] is None:
        result = f"stopped at {o['stop']}; no expert path (a test split): no goal to score"
    else:
        verdict = "SUCCESS" if o["success"] else "FAILURE"
        result = (
            f"{verdict}: stopped at {o['stop']}, {o['distance']:.2f} m from the goal "
            f"{o['goal']} (success < {ERROR_MARGIN:g} m)"
        )
    parts = [f"walked {o['length']:.1f} m in {o['moves']} moves"]
    if o["decisions"]:
        parts.append(f"{o['decisions']} decisions")
    if episode.get("stop_reason"):
        parts.append(f"ended by {episode['stop_reason']}")
    p_stop = (episode.get("stop_probs") or {}).get(o["stop"])
    if p_stop is not None:
        parts.append(f"stop prob {float(p_stop):.2f}")
    if episode.get("pred_obj_id") is not None:
        parts.append(f"predicted object {episode['pred_obj_id']}")
    if not house_shown:
        parts.append("no floor plan (not a synthetic house)")
    return result + "\n" + "; ".join(parts)


def _title(episode: dict) -> str:
    head = f"{episode.get('instr_id')}  |  scan {episode.get('scan')}"
    lines = textwrap.wrap(str(episode.get("instruction") or ""), TITLE_WIDTH)
    if len(lines) > TITLE_LINES:
        lines = lines[:TITLE_LINES]
        lines[-1] += " ..."
    return "\n".join([head, *lines])


def _image_format(path: Path) -> str:
    suffix = path.suffix.lower().lstrip(".")
    return "jpg" if suffix == "jpeg" else (suffix or "png")


def _episode_floors(graph: NavGraph, vps: Sequence[str]) -> np.ndarray:
    """bool [N]: the graph nodes within FLOOR_BAND of the heights the episode walks at."""
    z = graph.positions[[graph.node(v) for v in vps], 2]
    zs = graph.positions[:, 2]
    return (zs >= z.min() - FLOOR_BAND) & (zs <= z.max() + FLOOR_BAND)


def _visit_labels(vps: Sequence[str]) -> dict[str, list[int]]:
    """Viewpoint -> the trajectory positions (0 = start) that stood on it."""
    out: dict[str, list[int]] = {}
    for k, vp in enumerate(vps):
        out.setdefault(vp, []).append(k)
    return out


def draw_episode(
    episode: dict,
    graph: NavGraph,
    out_path: str | os.PathLike,
    *,
    house: House | None = None,
    dpi: int = 120,
) -> Path:
    """Draws one episode log over its scan and writes the image atomically.

    Args:
      episode: an episode log (navigate spec: ``instr_id``, ``scan``, ``instruction``,
        ``trajectory``, ``nodes``, ``edges``, ``expert_path``, ...); only ``scan`` and
        ``trajectory`` are required, the rest is drawn where present.
      graph: the navigation graph of ``episode["scan"]``.
      out_path: the image; its suffix picks the format (.png, .pdf, .svg, .jpg).
      house: the synthetic house of the scan (:func:`find_house`) for the floor plan.
      dpi: dots per inch; the image is ``FIGSIZE * dpi`` pixels.

    Returns:
      ``out_path`` as a Path.

    Raises:
      DataError: the log does not fit the graph (:func:`check_episode`).
    """
    matplotlib.use("Agg")
    check_episode(episode, graph)
    vps = walked(episode)
    expert = list(episode.get("expert_path") or [])
    fig = plt.figure(figsize=FIGSIZE, layout="constrained")
    try:
        grid = fig.add_gridspec(2, 1, height_ratios=[12, 1])
        ax = fig.add_subplot(grid[0])
        foot = fig.add_subplot(grid[1])
        foot.axis("off")
        if house is not None:
            draw_house(house, ax=ax, label_objects=False, show_graph=False)
        _draw_scan_graph(ax, graph, [*vps, *expert])
        node_xy = _draw_topo_map(ax, episode, graph)
        walk = _draw_paths(ax, graph, vps, expert)
        _draw_markers(ax, graph, walk, expert)
        if house is None:  # a real scan: the episode's surroundings, not the whole building
            _frame_surroundings(ax, graph, walk, node_xy, expert)
        ax.set_title(_title(episode), fontsize=9, loc="left")
        _draw_footer(foot, episode, outcome(episode, graph), house is not None)
        return _save(fig, Path(out_path), dpi)
    finally:
        plt.close(fig)


def _draw_scan_graph(ax, graph: NavGraph, vps: Sequence[str]) -> None:
    """The scan graph, lightly: the floors the episode is on (Matterport scans have several)."""
    pos = graph.positions
    shown = _episode_floors(graph, vps)
    e = graph.edges[shown[graph.edges].all(-1)]
    ax.add_collection(LineCollection(pos[e][..., :2], colors=GRAPH, lw=0.7, zorder=5))
    ax.scatter(pos[shown, 0], pos[shown, 1], s=8, color=GRAPH, zorder=5)


def _draw_topo_map(ax, episode: dict, graph: NavGraph) -> dict[str, np.ndarray]:
    """The agent's topo map at the episode's end (edges, visited and ghost nodes); returns
    where each of its nodes was drawn."""
    node_xy: dict[str, np.ndarray] = {}
    for n in episode.get("nodes") or []:
        p = n.get("position")
        node_xy[n["vp"]] = np.asarray(p if p is not None else graph.position(n["vp"]))[:2]
    for a, b in episode.get("edges") or []:
        pa = node_xy.get(a, graph.position(a)[:2] if a in graph else None)
        pb = node_xy.get(b, graph.position(b)[:2] if b in graph else None)
        if pa is not None and pb is not None:
            ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color=MAP_EDGE, lw=1.4, ls="--", zorder=6)
    for kind, style in (
        ("ghost", dict(s=60, facecolor="white", edgecolor=VISITED, linestyle="--", lw=1.2)),
        ("visited", dict(s=60, color=VISITED, edgecolor="k", lw=0.6)),
    ):
        xy = [node_xy[n["vp"]] for n in episode.get("nodes") or [] if n.get("kind") == kind]
        if xy:
            xy = np.array(xy)
            ax.scatter(xy[:, 0], xy[:, 1], zorder=7, **style)
    return node_xy


def _draw_paths(ax, graph: NavGraph, vps: Sequence[str], expert: Sequence[str]) -> np.ndarray:
    """The expert path under the walked one (arrowed, each viewpoint numbered by the steps
    that stood on it); returns the walk's positions [T, 3]."""
    pos = graph.positions
    if expert:
        p = pos[[graph.node(v) for v in expert]]
        ax.plot(p[:, 0], p[:, 1], color=EXPERT, lw=6, alpha=0.45, zorder=8)
    w = pos[[graph.node(v) for v in vps]]
    ax.plot(w[:, 0], w[:, 1], color=WALKED, lw=2.0, zorder=9)
    for k in range(len(w) - 1):
        if vps[k] != vps[k + 1]:
            ax.annotate(
                "",
                xy=w[k + 1, :2],
                xytext=w[k, :2],
                zorder=9,
                arrowprops=dict(arrowstyle="-|>", color=WALKED, lw=1.6, mutation_scale=14),
            )
    for vp, steps in _visit_labels(vps).items():
        ax.annotate(
            ",".join(map(str, steps)),
            xy=graph.position(vp)[:2],
            xytext=(5, 5),
            textcoords="offset points",
            fontsize=8,
            fontweight="bold",
            color=WALKED,
            zorder=12,
            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75),
        )
    return w


def _draw_markers(ax, graph: NavGraph, walk: np.ndarray, expert: Sequence[str]) -> None:
    """Start, goal (with the success radius) and stop."""
    ax.scatter(*walk[0, :2], s=260, marker="*", color=START, edgecolor="k", zorder=11)
    if expert:
        g = graph.position(expert[-1])
        ax.scatter(*g[:2], s=260, marker="*", color=EXPERT, edgecolor="k", zorder=11)
        ax.add_patch(Circle(g[:2], ERROR_MARGIN, fill=False, ec=EXPERT, ls=":", lw=1.2, zorder=10))
    ax.scatter(*walk[-1, :2], s=140, marker="X", color=WALKED, edgecolor="k", zorder=11)


def _frame_surroundings(ax, graph: NavGraph, walk, node_xy: dict, expert: Sequence[str]) -> None:
    """Limits the axes to the episode's extent plus VIEW_MARGIN (at least MIN_HALF_VIEW)."""
    xy = np.concatenate(
        [
            walk[:, :2],
            np.array(list(node_xy.values())).reshape(-1, 2),
            graph.positions[[graph.node(v) for v in expert], :2].reshape(-1, 2),
        ]
    )
    mid = (xy.min(0) + xy.max(0)) / 2
    half = max(float((xy.max(0) - xy.min(0)).max()) / 2 + VIEW_MARGIN, MIN_HALF_VIEW)
    lo, hi = mid - half, mid + half
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.2)


def _draw_footer(foot, episode: dict, o: dict, house_shown: bool) -> None:
    """The legend and the caption with the outcome."""

    def mark(**kw):
        return Line2D([], [], ls="", **kw)

    handles = [
        (Line2D([], [], color=GRAPH, lw=1), "scan graph"),
        (Line2D([], [], color=MAP_EDGE, lw=1.4, ls="--"), "agent's map edges"),
        (mark(marker="o", color=VISITED, mec="k", ms=8), "visited node"),
        (mark(marker="o", mfc="white", mec=VISITED, ms=8), "ghost node"),
        (Line2D([], [], color=WALKED, lw=2, marker=">", ms=6), "walked (numbered)"),
        (Line2D([], [], color=EXPERT, lw=6, alpha=0.45), "expert path"),
        (mark(marker="*", color=START, mec="k", ms=14), "start"),
        (mark(marker="*", color=EXPERT, mec="k", ms=14), f"goal ({ERROR_MARGIN:g} m ring)"),
        (mark(marker="X", color=WALKED, mec="k", ms=10), "stop"),
    ]
    foot.legend(
        *zip(*handles), loc="upper center", ncol=5, fontsize=8, frameon=False, borderaxespad=0
    )
    foot.text(0.5, 0.0, _caption(episode, o, house_shown), ha="center", va="bottom", fontsize=9)


def _save(fig, out: Path, dpi: int) -> Path:
    """Writes the figure atomically (a temp file renamed over ``out``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = fileio.tmp_path(out)
    try:
        fig.savefig(tmp, dpi=dpi, format=_image_format(out))
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return fileio.commit(tmp, out)


def render_episode(cfg, episode: dict, out, *, dpi: int = 120) -> Path:
    """Draws ``episode`` over its scan's graph (and floor plan, in the synthetic world).

    Args:
      cfg: a config; its data paths give the graph and the synthetic house.
      episode: an episode log dict (from :func:`load_episode` or a rollout).
      out: the image path (its suffix picks the format).
      dpi: dots per inch.

    Returns:
      The written image's path.
    """
    graph = inputs_lib.load_graph(cfg, episode["scan"])
    house = find_house(layout.data_paths(cfg)["root"], episode["scan"], graph)
    return draw_episode(episode, graph, out, house=house, dpi=dpi)
