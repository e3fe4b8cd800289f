"""Prediction (submission) files: R2R / RxR trajectories and REVERIE's predicted object.

The file is a JSON list with one entry per instruction::

    [{"instr_id": "4332_0", "trajectory": [[vp, heading, elevation], ...]}, ...]

with one trajectory entry per viewpoint the agent stood at, starting at the start viewpoint;
a planned move to a non-adjacent node is flattened into the viewpoints of the shortest path
that reaches it (:func:`expand_path`). REVERIE entries add an integer ``"predObjId"``.

Reading is forgiving about spelling but strict about meaning: a trajectory entry may be a bare
viewpoint string, ``[vp, heading, elevation]``, or a list of viewpoint strings (one planned
move, as DUET/BEVBert's agents record it), which is flattened; ``pred_objid`` is accepted for
``predObjId`` and a string of digits for an integer; a ``.jsonl`` file holds one entry per line.
Malformed entries are reported, not raised, so that the scorer can list every one at once.
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bevbert_jax import fileio, geometry
from bevbert_jax.errors import DataError

OBJ_KEYS = ("predObjId", "pred_objid", "pred_obj_id")


@dataclass
class Prediction:
    """One predicted episode.

    Attributes:
      instr_id: the instruction id of the reference item.
      trajectory: ``(viewpoint, heading, elevation)`` per step, start first.
      pred_obj_id: REVERIE's predicted object id (None when absent).
    """

    instr_id: str
    trajectory: list[tuple[str, float, float]] = field(default_factory=list)
    pred_obj_id: int | None = None

    @property
    def viewpoints(self) -> list[str]:
        return [t[0] for t in self.trajectory]

    def to_json(self, with_obj: bool = False) -> dict[str, Any]:
        """The submission-file entry (``predObjId`` only when ``with_obj``)."""
        out: dict[str, Any] = {
            "instr_id": self.instr_id,
            "trajectory": [[vp, float(h), float(e)] for vp, h, e in self.trajectory],
        }
        if with_obj:
            if self.pred_obj_id is None:
                raise DataError(
                    f"prediction {self.instr_id} has no pred_obj_id; a REVERIE "
                    "submission needs an integer predObjId for every entry"
                )
            out["predObjId"] = int(self.pred_obj_id)
        return out


def expand_path(graph, nodes: Sequence[str]) -> list[str]:
    """Flattens chosen nodes into the viewpoints walked, along shortest paths.

    Args:
      graph: the scan's NavGraph.
      nodes: the start viewpoint followed by each node the agent chose to move to (repeats,
        e.g. a final stop at the current node, are dropped).

    Returns:
      Viewpoints from the start to the last node, consecutive ones adjacent in ``graph``.
    """
    if not nodes:
        return []
    out = [graph.ids[graph.node(nodes[0])]]
    for vp in nodes[1:]:
        if vp == out[-1]:
            continue
        if graph.has_edge(out[-1], vp):
            out.append(vp)
        else:
            out.extend(graph.shortest_path(out[-1], vp)[1:])
    return out


def trajectory_from_nodes(
    graph,
    nodes: Sequence[str],
    start_heading: float = 0.0,
) -> list[tuple[str, float, float]]:
    """Submission trajectory for a sequence of chosen nodes.

    The first entry carries ``start_heading``; every later one the heading of the move that
    reached it (from the previous viewpoint's camera position), elevation 0.

    Args:
      graph: the scan's NavGraph.
      nodes: start viewpoint, then the chosen nodes (see :func:`expand_path`).
      start_heading: the episode's initial heading in radians.

    Returns:
      ``[(viewpoint, heading, elevation), ...]``.
    """
    vps = expand_path(graph, nodes)
    if not vps:
        return []
    out = [(vps[0], float(start_heading), 0.0)]
    for a, b in zip(vps[:-1], vps[1:]):
        h = float(geometry.heading_of(graph.position(b) - graph.position(a)))
        out.append((b, h, 0.0))
    return out


def make_prediction(
    graph,
    instr_id: str,
    nodes: Sequence[str],
    start_heading: float = 0.0,
    pred_obj_id: int | None = None,
) -> Prediction:
    """A :class:`Prediction` from the nodes an agent chose (flattened along shortest paths)."""
    return Prediction(
        str(instr_id),
        trajectory_from_nodes(graph, nodes, start_heading),
        None if pred_obj_id is None else int(pred_obj_id),
    )


def write_predictions(
    path: str | os.PathLike, predictions: Iterable[Prediction], dataset: str = "r2r"
) -> Path:
    """Writes a submission file atomically (REVERIE adds ``predObjId``); returns the path."""
    with_obj = dataset == "reverie"
    data = [p.to_json(with_obj) for p in predictions]
    return fileio.write_json(path, data)


# ---- reading -------------------------------------------------------------------------------
Problem = tuple[str, str, str]  # (instr_id or "entry K", problem key, detail)


def _parse_obj(entry: dict) -> tuple[bool, int | None, str | None]:
    """(key present, value, error) for the predicted object id of an entry."""
    for k in OBJ_KEYS:
        if k in entry and entry[k] is not None:
            v = entry[k]
            if isinstance(v, bool):
                return True, None, f"{k} must be an integer, got {v!r}"
            if isinstance(v, int):
                return True, v, None
            if isinstance(v, float) and v.is_integer():
                return True, int(v), None
            if isinstance(v, str) and v.strip().lstrip("-").isdigit():
                return True, int(v), None
            return True, None, f"{k} must be an integer, got {v!r}"
    return False, None, None


def _parse_step(step: Any) -> list[tuple[str, float, float]] | str:
    """One trajectory element -> entries, or an error string."""
    if isinstance(step, str):
        return [(step, 0.0, 0.0)]
    if isinstance(step, (list, tuple)) and step:
        if all(isinstance(x, str) for x in step):  # a planned move: several viewpoints
            return [(x, 0.0, 0.0) for x in step]
        if (
            isinstance(step[0], str)
            and len(step) <= 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in step[1:])
        ):
            h = float(step[1]) if len(step) > 1 else 0.0
            e = float(step[2]) if len(step) > 2 else 0.0
            return [(step[0], h, e)]
    return f"trajectory step {step!r} is not [viewpoint, heading, elevation]"


def parse_predictions(
    data: Any, source: str = "predictions"
) -> tuple[list[Prediction], list[Problem]]:
    """Parses a loaded submission (list of entries, or a dict of them).

    Args:
      data: the parsed JSON.
      source: name used in messages.

    Returns:
      ``(predictions, problems)``: entries that parsed, and ``(id, "malformed", detail)`` for
      each that did not (the id is ``"entry K"`` where the entry has no usable instr_id).

    Raises:
      DataError: if ``data`` is not a list (or dict) of entries at all.
    """
    if isinstance(data, dict):
        data = list(data.values())
    if not isinstance(data, list):
        raise DataError(
            f"{source}: expected a JSON list of {{instr_id, trajectory}} entries, "
            f"got {type(data).__name__}"
        )
    preds: list[Prediction] = []
    problems: list[Problem] = []
    for k, entry in enumerate(data):
        if not isinstance(entry, dict):
            problems.append((f"entry {k}", "malformed", "not a JSON object"))
            continue
        raw_id = entry.get("instr_id", entry.get("instruction_id"))
        if isinstance(raw_id, bool) or not isinstance(raw_id, (str, int)) or raw_id == "":
            problems.append((f"entry {k}", "malformed", "no instr_id"))
            continue
        iid = str(raw_id)
        traj = entry.get("trajectory", entry.get("path"))
        if not isinstance(traj, list):
            problems.append((iid, "malformed", "no trajectory list"))
            continue
        steps: list[tuple[str, float, float]] = []
        err = None
        for step in traj:
            parsed = _parse_step(step)
            if isinstance(parsed, str):
                err = parsed
                break
            steps.extend(parsed)
        if err:
            problems.append((iid, "malformed", err))
            continue
        _, obj, obj_err = _parse_obj(entry)
        if obj_err:
            problems.append((iid, "malformed", obj_err))
            continue
        preds.append(Prediction(iid, steps, obj))
    return preds, problems


def load_json_or_jsonl(path: str | os.PathLike) -> Any:
    """Reads ``.json`` / ``.jsonl`` (optionally ``.gz``); DataError names the file and line."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"predictions file {path} is a folder; give the JSON file of predictions")
    if not path.is_file():
        raise DataError(f"predictions file {path} does not exist")
    opener = gzip.open if path.suffix == ".gz" else open
    name = path.name[:-3] if path.suffix == ".gz" else path.name
    try:
        with opener(path, "rt", encoding="utf-8") as f:
            if name.endswith(".jsonl"):
                out = []
                for n, line in enumerate(f, 1):
                    if line.strip():
                        try:
                            out.append(json.loads(line))
                        except json.JSONDecodeError as e:
                            raise DataError(f"{path}:{n} is not valid JSON ({e})") from None
                return out
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(
            f"{path} is not valid JSON ({e}); expected a list of {{instr_id, trajectory}} entries"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read {path}: {e}") from None


def read_predictions(path: str | os.PathLike) -> tuple[list[Prediction], list[Problem]]:
    """Reads a submission file; returns ``(predictions, problems)`` (see parse_predictions)."""
    return parse_predictions(load_json_or_jsonl(path), source=str(path))
