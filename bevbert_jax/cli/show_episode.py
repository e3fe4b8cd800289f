"""``bevbert-jax show-episode``: draw one navigation episode (the agent's walk and map) as an image.

::

    bevbert-jax show-episode --episodes episodes.jsonl (--instr-id ID | --index K) \\
        [--config synthetic] [--out episode.png] [--dpi 120]
    bevbert-jax show-episode --export W2/best --split val_unseen --index 0

The second form runs a fine-tuned export's agent on that episode first (the export's config
gives the data paths unless ``--config`` names a fine-tuning config it fits).

``--episodes`` is an episode log, one JSON object per line as the rollout writes it (format in
the navigate spec); ``--instr-id`` picks an episode by id, ``--index`` by its 0-based line
among the episodes. The config's data paths give the scan's navigation graph
(``data.connectivity_dir``, default ``{data.root}/connectivity``) and, for the synthetic world,
the floor plan (``{data.root}/floorplans``). The image's format is the one ``--out``'s suffix
names (.png, .pdf, .svg, or .jpg with Pillow); the default is ``episode_<instr_id>.png``. The
drawing is :func:`bevbert_jax.navigate.plot.draw_episode`.

The module keeps where an episode comes from (:func:`load_episode`: a log file) apart from the
drawing (:func:`render`), so that another source (running the agent on one episode of a split)
only adds a loader beside it.
"""

from __future__ import annotations

import difflib
import json
import re
from pathlib import Path
from typing import Any

from bevbert_jax.cli.common import (
    DEFAULT_CONFIG,
    add_no_progress,
    image_out,
    nonnegative_int,
    positive_int,
    progress_overrides,
)
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError

REQUIRED = ("instr_id", "scan", "trajectory")
SHOWN_IDS = 5  # ids listed for an unknown --instr-id


def add_arguments(p) -> None:
    src = p.add_argument_group("where the episode comes from")
    src.add_argument(
        "--episodes", default=None, help="episode log (JSONL, one episode per line) to draw from"
    )
    src.add_argument(
        "--export",
        default=None,
        help="or an export (a fine-tuned agent): run it on the episode of --split first",
    )
    src.add_argument("--split", default=None, help="with --export: the split, e.g. val_unseen")
    pick = p.add_mutually_exclusive_group(required=True)
    pick.add_argument("--instr-id", default=None, help="the episode's instr_id, e.g. 4332_0")
    pick.add_argument(
        "--index", type=nonnegative_int, default=None, help="the episode's 0-based position"
    )
    p.add_argument(
        "--config",
        default=None,
        help="config file[:variant] for the data paths (graph, floor plan); default synthetic, "
        "with --export the export's own config",
    )
    p.add_argument(
        "--out",
        default=None,
        help="image to write, .png/.pdf/.svg/.jpg by its suffix (default episode_<instr_id>.png)",
    )
    p.add_argument("--dpi", type=positive_int, default=120, help="dots per inch (default 120)")
    add_no_progress(p)


# ---- the episode ------------------------------------------------------------------------------


def _check_fields(ep: dict, where: str) -> None:
    """DataError naming ``where`` (file:line) for a log entry the drawing cannot read."""
    traj = ep["trajectory"]
    if not isinstance(traj, list) or not traj:
        raise DataError(f"{where}: 'trajectory' must be a non-empty list of [vp, heading, elev]")
    for k, t in enumerate(traj):
        vp = t[0] if isinstance(t, list) and t else t
        if not isinstance(vp, str):
            raise DataError(
                f"{where}: trajectory entry {k} is {t!r}; expected [viewpoint, heading, elevation]"
            )
    if not isinstance(ep["scan"], str):
        raise DataError(f"{where}: 'scan' is {ep['scan']!r}, expected a scan id string")
    expert = ep.get("expert_path") or []
    if not isinstance(expert, list) or not all(isinstance(v, str) for v in expert):
        raise DataError(f"{where}: 'expert_path' must be a list of viewpoint ids")
    edges = ep.get("edges") or []
    if not isinstance(edges, list) or not all(
        isinstance(e, list) and len(e) == 2 and all(isinstance(v, str) for v in e) for e in edges
    ):
        raise DataError(f"{where}: 'edges' must be a list of [vp_a, vp_b] pairs")
    nodes = ep.get("nodes") or []
    if not isinstance(nodes, list):
        raise DataError(f"{where}: 'nodes' must be a list of {{vp, position, kind}} objects")
    for k, n in enumerate(nodes):
        if not isinstance(n, dict) or not isinstance(n.get("vp"), str):
            raise DataError(f"{where}: nodes entry {k} is not an object with a 'vp' id")
        p = n.get("position")
        if p is not None and not (
            isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) for x in p)
        ):
            raise DataError(
                f"{where}: nodes entry {k} ({n['vp']}) has position {p!r}, not [x, y, z]"
            )


def _close_ids(want: str, ids: list[str]) -> tuple[str, list[str]]:
    """('close ids' | 'its first ids', a few ids): the same path id first, then look-alikes."""
    prefix = want.split("_")[0]
    same = [i for i in ids if i.split("_")[0] == prefix]
    close = difflib.get_close_matches(want, ids, n=SHOWN_IDS, cutoff=0.6)
    picked = list(dict.fromkeys(same + close))[:SHOWN_IDS]
    return ("close ids", picked) if picked else ("its first ids", ids[:SHOWN_IDS])


def load_episode(path, instr_id: str | None = None, index: int | None = None) -> dict:
    """One episode of an episode log: the one with ``instr_id``, or the ``index``-th.

    Every line is parsed and checked for the required fields (``instr_id``, ``scan``,
    ``trajectory``), so a broken log is reported at its line whichever episode is asked for;
    blank lines are skipped and do not count for ``index``.

    Raises:
      DataError: the file is missing, a line is not a JSON object with the required fields
        (naming the line), the chosen episode's fields have the wrong types, ``instr_id`` is
        unknown (listing a few close ids) or ``index`` is out of range.
    """
    if (instr_id is None) == (index is None):
        raise ValueError("load_episode: give exactly one of instr_id and index")
    path = Path(path)
    if path.is_dir():
        raise DataError(f"--episodes {path} is a folder; give the episode log file itself")
    if not path.is_file():
        raise DataError(
            f"--episodes {path} does not exist; give an episode log (episodes.jsonl, one "
            "episode per line, as the rollout writes it)"
        )
    episodes: list[tuple[int, dict]] = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                ep: Any = json.loads(line)
            except json.JSONDecodeError as e:
                raise DataError(
                    f"{path}:{n}: not valid JSON ({e.msg} at column {e.colno}); an episode log "
                    "has one JSON object per line"
                ) from None
            if not isinstance(ep, dict):
                what = "a list (a predictions file?)" if isinstance(ep, list) else type(ep).__name__
                raise DataError(
                    f"{path}:{n}: {what}, not an episode object; show-episode reads the "
                    "rollout's episodes.jsonl"
                )
            missing = [k for k in REQUIRED if k not in ep]
            if missing:
                raise DataError(
                    f"{path}:{n}: the episode lacks {', '.join(missing)} (an episode log has "
                    f"{', '.join(REQUIRED)}, ...)"
                )
            episodes.append((n, ep))
    if not episodes:
        raise DataError(f"--episodes {path} holds no episodes (the file is empty)")
    if index is not None:
        if not 0 <= index < len(episodes):
            raise DataError(
                f"--index {index} is outside the {len(episodes)} episodes of {path} "
                f"(0..{len(episodes) - 1})"
            )
        n, ep = episodes[index]
    else:
        found = [(n, ep) for n, ep in episodes if str(ep["instr_id"]) == str(instr_id)]
        if not found:
            ids = [str(ep["instr_id"]) for _, ep in episodes]
            label, shown = _close_ids(str(instr_id), ids)
            raise DataError(
                f"--instr-id {instr_id}: no such episode in {path} ({len(ids)} episodes); "
                f"{label}: {', '.join(shown)}"
            )
        n, ep = found[0]
    _check_fields(ep, f"{path}:{n}")
    return ep


# ---- the picture ------------------------------------------------------------------------------


def default_out(instr_id: Any) -> str:
    return "episode_" + re.sub(r"[^A-Za-z0-9._-]+", "_", str(instr_id)) + ".png"


def run(args) -> int:
    if args.out is not None:
        image_out("--out", args.out)  # a bad --out fails before any work
    if bool(args.episodes) == bool(args.export):
        raise DataError(
            "say which episode to draw: --episodes FILE.jsonl (the rollout's episode log) or "
            "--export EXPORT --split NAME (run the agent), with --instr-id ID or --index K"
        )
    if args.export:
        from bevbert_jax.navigate import agent  # lazy: start-up

        if not args.split:
            raise DataError("--export needs --split NAME, the split of the episode")
        cfg = agent.agent_config(Path(args.export), args.config, progress_overrides(args))
        episode = agent.agent_episode(
            cfg, Path(args.export), args.split, instr_id=args.instr_id, index=args.index
        )
    else:
        cfg = config_lib.load_config(args.config or DEFAULT_CONFIG, progress_overrides(args))
        episode = load_episode(args.episodes, instr_id=args.instr_id, index=args.index)
    out, _ = image_out("--out", args.out or default_out(episode["instr_id"]))
    if args.episodes and out.resolve() == Path(args.episodes).resolve():
        raise DataError(f"--out {out} is the --episodes file; pass another --out")
    from bevbert_jax.navigate.plot import render_episode  # lazy: start-up

    out = render_episode(cfg, episode, out, dpi=args.dpi)
    print(f"wrote {out}")
    return 0
