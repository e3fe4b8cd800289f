"""The scorer: predictions + reference items + graphs -> aggregate and per-item metrics.

:func:`evaluate` is the one function both the ``bevbert-jax evaluate`` command and the training
loops' validation call. It checks every prediction first and reports all problems at once,
grouped by kind (missing / unknown / duplicated ids, unknown viewpoints, a trajectory that does
not start at the start or jumps between non-adjacent viewpoints, REVERIE entries without
``predObjId``). With ``lenient=True`` it scores the valid ones and counts the others as
failures (every rate 0; they are left out of the TL / NE means) and lists them per item.

Metric definitions are in :mod:`bevbert_jax.evaluation.metrics`.
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter, defaultdict
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.evaluation import metrics as M
from bevbert_jax.evaluation.metrics import RATE_METRICS
from bevbert_jax.evaluation.submission import Prediction, Problem, parse_predictions
from bevbert_jax.world import instructions
from bevbert_jax.world.instructions import object_viewpoints
from bevbert_jax.world.scenes import Scenes

DATASETS = ("r2r", "rxr", "reverie", "synthetic")

# problem key -> heading used in messages (in reporting order)
PROBLEMS = {
    "malformed": "malformed entry",
    "missing": "missing instr_id (no prediction for a reference item)",
    "unknown_id": "unknown instr_id (not in the references)",
    "duplicated": "duplicated instr_id",
    "empty": "empty trajectory",
    "unknown_viewpoint": "unknown viewpoint",
    "wrong_start": "trajectory does not start at the start viewpoint",
    "not_adjacent": "jump between non-adjacent viewpoints",
    "missing_obj": "no predObjId (REVERIE needs an integer predObjId)",
}


@dataclass(frozen=True)
class Reference:
    """What the scorer needs of a reference item (an ``InstrItem`` has all of it)."""

    instr_id: str
    scan: str
    path: tuple[str, ...]
    obj_id: int | None = None
    alias: str | None = None  # another id a submission may use (RxR's bare instruction_id)


def as_reference(item: Any) -> Reference:
    """An InstrItem, a Reference or a dict with instr_id, scan, path [, obj_id / objId].

    An RxR InstrItem's ``extra['instruction_id']`` becomes the alias, so that official RxR
    submissions keyed by the bare ``instruction_id`` match ``{path_id}_{instruction_id}``.
    """
    if isinstance(item, Reference):
        return item
    get = item.get if isinstance(item, Mapping) else (lambda k, d=None: getattr(item, k, d))
    iid, scan, path = get("instr_id"), get("scan"), get("path")
    obj = get("obj_id", None)
    if obj is None:
        obj = get("objId", None)
    if iid is None or scan is None or path is None:
        raise DataError(f"reference item {item!r:.80} lacks instr_id, scan or path")
    extra = get("extra", None) or {}
    alias = extra.get("instruction_id") if isinstance(extra, Mapping) else None
    alias = None if alias is None or str(alias) == str(iid) else str(alias)
    return Reference(str(iid), str(scan), tuple(path), None if obj is None else int(obj), alias)


def goal_viewpoints(bboxes: Mapping[str, Mapping[str, Any]]) -> dict[str, list[str]]:
    """``"{scan}_{obj_id}" -> viewpoints that see it`` from REVERIE's ``BBoxes.json``.

    An object counts as visible from a viewpoint only when its ``visible_pos`` is non-empty, as
    REVERIE's and DUET's scorers count it (:func:`instructions.object_viewpoints`).
    """
    return object_viewpoints(bboxes)


SHOWN_IDS = 10  # ids listed per kind of problem in a message; the rest are counted


def _fmt_ids(entries: Sequence[tuple[str, str]], limit: int | None = SHOWN_IDS) -> str:
    """``id (detail); ...``: the first ``limit`` entries and how many more there are."""
    shown = entries if limit is None else entries[:limit]
    text = "; ".join(f"{i} ({d})" if d else i for i, d in shown)
    if len(entries) > len(shown):
        text += f"; ... and {len(entries) - len(shown)} more"
    return text


def _first(ids: Sequence[str], limit: int = SHOWN_IDS) -> str:
    more = f" ... and {len(ids) - limit} more" if len(ids) > limit else ""
    return ", ".join(ids[:limit]) + more


def _id_shape(ids: Iterable[str]) -> str:
    """'a_b' / 'a_b_c' / 'n' style of instr_ids (majority), for dataset hints."""
    shapes = Counter()
    for i in ids:
        parts = i.split("_")
        shapes[len(parts) if all(p.isdigit() for p in parts) else 0] += 1
    if not shapes:
        return ""
    n = shapes.most_common(1)[0][0]
    return {
        1: "{instruction_id} (RxR)",
        2: "{path_id}_{k} (R2R)",
        3: "{path_id}_{objId}_{k} (REVERIE)",
    }.get(n, "")


def _hints(
    preds: Sequence[Prediction], refs: Sequence[Reference], dataset: str, split: str, alternatives
) -> list[str]:
    out = []
    n = len(preds)
    if not n:
        return out
    with_obj = sum(p.pred_obj_id is not None for p in preds)
    shape = _id_shape(p.instr_id for p in preds)
    if dataset != "reverie" and with_obj > n // 2:
        out.append(
            f"{with_obj} of {n} entries have predObjId and ids look like {shape or '?'}: "
            "a REVERIE file? (dataset reverie)"
        )
    if dataset == "reverie" and with_obj == 0:
        out.append(
            f"no entry has predObjId and ids look like {shape or '?'}: not a REVERIE "
            "file? (dataset r2r / rxr)"
        )
    ids = {p.instr_id for p in preds}
    ref_ids = {r.instr_id for r in refs} | {r.alias for r in refs if r.alias}
    here = len(ids & ref_ids)
    if here < len(ids) and alternatives is not None:
        alts = alternatives() if callable(alternatives) else alternatives
        scored = sorted(((len(ids & set(v)), k) for k, v in alts.items()), reverse=True)
        if scored and scored[0][0] > here:
            k, label = scored[0]
            name = {"r2r": "R2R", "rxr": "RxR", "reverie": "REVERIE"}.get(dataset, dataset)
            out.append(
                f"the ids match {label} ({k} of {len(ids)}), not "
                f"{name + ' ' + split if split else 'these references'} "
                f"({here} of {len(ids)})"
            )
    return out


def _graph_lookup(graphs):
    if isinstance(graphs, (str, os.PathLike)):
        return Scenes(graphs)
    return graphs


def evaluate(
    predictions: Sequence[Prediction] | Sequence[Mapping] | Any,
    references: Sequence[Any],
    graphs: Any,
    dataset: str = "r2r",
    *,
    lenient: bool = False,
    spl: str = "shortest",
    rgs: str = "any",
    bboxes: Mapping[str, Mapping] | None = None,
    goals: Mapping[str, Collection[str]] | None = None,
    margin: float = M.ERROR_MARGIN,
    source: str = "predictions",
    split: str = "",
    alternatives: Mapping[str, Collection[str]] | Callable[[], Mapping] | None = None,
    parse_problems: Sequence[Problem] = (),
    report: list[Problem] | None = None,
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Scores predictions against reference items.

    Args:
      predictions: :class:`Prediction` objects or raw submission entries (dicts).
      references: InstrItem-like items (instr_id, scan, path [, obj_id]), one per instruction.
      graphs: ``scan -> NavGraph`` (a dict or ``scenes.Scenes``) or a connectivity folder.
      dataset: "r2r", "rxr", "synthetic" (R2R metrics) or "reverie".
      lenient: score what is valid and count the rest as failures instead of raising.
      spl: "shortest" (default; L = d(start, goal)) or "expert" (L = reference path length,
        the BEVBert / DUET scorer's choice).
      rgs: REVERIE: "any" (default, DUET's scorer: the object id is right) or "at_stop" (and
        the object is visible from where the agent stopped).
      bboxes: REVERIE ``BBoxes.json`` content (``load_bboxes``); or give ``goals``.
      goals: REVERIE ``"{scan}_{obj_id}" -> viewpoints that see the object``.
      margin: success radius / DTW threshold in metres (3.0).
      source: file name for messages.
      split: split name for messages.
      alternatives: ``label -> instr_ids`` of other splits / datasets (or a callable returning
        it, called only on error) so that a wrong split or dataset says which one it looks like.
      parse_problems: problems found while reading the file (``read_predictions``).
      report: if given, extended with every problem found, ``(instr_id, key, detail)`` (the
        lenient mode's list of what it counted as failures, unknown ids included).

    Returns:
      ``(aggregate, per_item)``: aggregate metrics (rates as fractions, tl / ne in metres,
      only those that apply to ``dataset``) and one dict per reference item, in reference
      order, with instr_id, scan, valid, problems and its metrics (None where undefined).

    Raises:
      DataError: bad references / graphs, or (unless ``lenient``) any bad prediction; the
        message lists every offending id grouped by problem.
    """
    _check_modes(dataset, spl, rgs)
    reverie = dataset == "reverie"
    graphs = _graph_lookup(graphs)
    preds, problems = _collect(predictions, parse_problems, source)
    refs = [as_reference(r) for r in references]
    graph_of = _check_references(refs, graphs, reverie, split, source)
    goal_nodes = _goal_nodes(refs, graph_of, goals, bboxes) if reverie else []
    by_ref = _match(preds, refs, problems)
    pred_nodes = _check_trajectories(by_ref, refs, graph_of, reverie, problems)
    if report is not None:
        report.extend(problems)
    if problems and not lenient:
        raise DataError(
            _problem_message(problems, preds, refs, dataset, split, source, alternatives)
        )
    full, valid, names = _score(
        refs, graph_of, pred_nodes, by_ref, goal_nodes, reverie, spl=spl, rgs=rgs, margin=margin
    )
    agg = M.aggregate(full, names, valid)
    return agg, _per_item(refs, full, valid, problems, by_ref, reverie)


def _check_modes(dataset: str, spl: str, rgs: str) -> None:
    if dataset not in DATASETS:
        raise DataError(f"unknown dataset {dataset!r}; use one of {', '.join(DATASETS)}")
    if spl not in M.SPL_MODES:
        raise DataError(f"spl={spl!r}; use one of {', '.join(M.SPL_MODES)} (eval.spl / --spl)")
    if rgs not in M.RGS_MODES:
        raise DataError(f"rgs={rgs!r}; use one of {', '.join(M.RGS_MODES)}")


def _collect(predictions, parse_problems, source: str) -> tuple[list[Prediction], list[Problem]]:
    """The predictions as :class:`Prediction` s, and the problems found reading them."""
    problems: list[Problem] = list(parse_problems)
    raw = list(predictions)
    preds = [p for p in raw if isinstance(p, Prediction)]
    if len(preds) < len(raw):  # raw submission entries: parse them, collecting problems
        parsed, more = parse_predictions([p for p in raw if not isinstance(p, Prediction)], source)
        preds.extend(parsed)
        problems.extend(more)
    return preds, problems


def _check_references(refs: Sequence[Reference], graphs, reverie: bool, split: str, source: str):
    """``scan -> graph`` of the references' scans, after checking the references can be scored."""
    if not refs:
        raise DataError(f"no reference items to score {source} against")
    dup_refs = [i for i, c in Counter(r.instr_id for r in refs).items() if c > 1]
    if dup_refs:
        raise DataError(
            f"the references repeat instr_ids {_first(dup_refs)}; check the annotation file"
        )
    if all(len(r.path) < 2 for r in refs) and not reverie:
        raise DataError(
            f"the references of {split or 'this split'} have no goal (every path "
            "holds the start only: a test split?); score a split with ground truth"
        )
    if reverie and any(r.obj_id is None for r in refs):
        raise DataError(
            f"the references of {split or 'this split'} have no target objId (a test "
            "split?); score a split with ground truth"
        )
    scans = sorted({r.scan for r in refs})
    try:
        graph_of = {s: graphs[s] for s in scans}
    except KeyError as e:
        where = getattr(graphs, "directory", None)
        raise DataError(
            f"no navigation graph for scan {e.args[0]} of the references"
            f"{f' in {where}' if where else ''}; pass the connectivity folder "
            "holding it (--connectivity DIR)"
        ) from None
    bad_refs = [
        r.instr_id for r in refs if not r.path or any(v not in graph_of[r.scan] for v in r.path)
    ]
    if bad_refs:
        raise DataError(
            f"reference paths of {_first(bad_refs)} name viewpoints not in "
            "their scan's graph (or are empty): annotations and connectivity "
            "folder do not match"
        )
    return graph_of


def _goal_nodes(refs: Sequence[Reference], graph_of, goals, bboxes) -> list[list[int]]:
    """REVERIE: per reference, the graph nodes its target object is visible from."""
    if goals is None:
        if bboxes is None:
            raise DataError("REVERIE scoring needs the BBoxes.json file (--bboxes)")
        goals = goal_viewpoints(bboxes)
    goal_nodes: list[list[int]] = []
    no_goal = []
    for r in refs:
        g = graph_of[r.scan]
        vps = goals.get(f"{r.scan}_{r.obj_id}", ())
        goal_nodes.append([g.index[v] for v in vps if v in g.index])
        if not goal_nodes[-1]:
            no_goal.append(f"{r.instr_id} (object {r.obj_id})")
    if no_goal:
        raise DataError(
            f"no viewpoint sees the target object of {_first(no_goal)}"
            ": is the BBoxes file the one "
            "for these annotations?"
        )
    return goal_nodes


def _match(
    preds: Sequence[Prediction], refs: Sequence[Reference], problems: list[Problem]
) -> dict[int, Prediction]:
    """Reference index -> its one prediction; appends missing / unknown / duplicated ids."""
    ref_index = {r.instr_id: k for k, r in enumerate(refs)}
    for k, r in enumerate(refs):
        if r.alias is not None:
            ref_index.setdefault(r.alias, k)
    # an entry keyed by an alias counts as its reference's id
    canon = [
        refs[ref_index[p.instr_id]].instr_id if p.instr_id in ref_index else p.instr_id
        for p in preds
    ]
    counts = Counter(canon)
    for iid in sorted(counts):
        if counts[iid] > 1:
            problems.append((iid, "duplicated", f"{counts[iid]} entries"))
    by_ref: dict[int, Prediction] = {}
    for p, iid in zip(preds, canon):
        k = ref_index.get(iid)
        if k is None:
            problems.append((iid, "unknown_id", ""))
            continue
        if counts[iid] > 1:
            continue
        by_ref[k] = p
    malformed_ids = {i for i, key, _ in problems if key == "malformed"}
    for k, r in enumerate(refs):
        if (
            k not in by_ref
            and counts[r.instr_id] <= 1
            and not ({r.instr_id, r.alias} & malformed_ids)
        ):
            problems.append((r.instr_id, "missing", ""))
    return by_ref


def _trajectory_problems(p: Prediction, r: Reference, g, reverie: bool) -> list[Problem]:
    """What is wrong with one matched prediction's trajectory (and object), in report order."""
    item_problems = []
    vps = M.collapse_repeats(p.viewpoints)
    if not vps:
        item_problems.append((r.instr_id, "empty", ""))
    unknown = sorted({v for v in vps if v not in g.index})
    if unknown:
        item_problems.append(
            (r.instr_id, "unknown_viewpoint", f"{_first(unknown, 3)} not in scan {r.scan}")
        )
    if vps and vps[0] != r.path[0]:
        item_problems.append((r.instr_id, "wrong_start", f"starts at {vps[0]}, not {r.path[0]}"))
    if vps and not unknown:
        jumps = [
            (t, a, b) for t, (a, b) in enumerate(zip(vps[:-1], vps[1:])) if not g.has_edge(a, b)
        ]
        if jumps:
            t, a, b = jumps[0]
            more = f" and {len(jumps) - 1} more" if len(jumps) > 1 else ""
            item_problems.append((r.instr_id, "not_adjacent", f"step {t}: {a} -> {b}{more}"))
    if reverie and p.pred_obj_id is None:
        item_problems.append((r.instr_id, "missing_obj", ""))
    return item_problems


def _check_trajectories(by_ref, refs, graph_of, reverie: bool, problems: list[Problem]):
    """Reference index -> the node path of each valid prediction; appends the others' problems."""
    pred_nodes: dict[int, list[int]] = {}
    for k, p in sorted(by_ref.items()):
        r, g = refs[k], graph_of[refs[k].scan]
        item_problems = _trajectory_problems(p, r, g, reverie)
        problems.extend(item_problems)
        if not item_problems:
            pred_nodes[k] = [g.index[v] for v in M.collapse_repeats(p.viewpoints)]
    return pred_nodes


def _score(refs, graph_of, pred_nodes, by_ref, goal_nodes, reverie: bool, *, spl, rgs, margin):
    """Per-reference metric arrays (NaN / 0 for invalid items), the valid mask, metric names."""
    table = M.DistanceTable(graph_of)
    valid_k = sorted(pred_nodes)
    scan_idx = np.array([table.scan_index[refs[k].scan] for k in valid_k], dtype=np.int64)
    ref_nodes = [[graph_of[refs[k].scan].index[v] for v in refs[k].path] for k in valid_k]
    if reverie:
        scores = M.reverie_scores(
            table,
            scan_idx,
            [pred_nodes[k] for k in valid_k],
            ref_nodes,
            [goal_nodes[k] for k in valid_k],
            [by_ref[k].pred_obj_id for k in valid_k],
            [refs[k].obj_id for k in valid_k],
            spl=spl,
            rgs=rgs,
        )
        names = M.REVERIE_METRICS
    else:
        scores = M.navigation_scores(
            table, scan_idx, [pred_nodes[k] for k in valid_k], ref_nodes, spl=spl, margin=margin
        )
        names = M.R2R_METRICS
    n = len(refs)
    full = {name: np.zeros(n) for name in scores}
    for name in scores:
        if name not in M.RATE_METRICS:
            full[name][:] = np.nan
        full[name][valid_k] = scores[name]
    valid = np.zeros(n, bool)
    valid[valid_k] = True
    return full, valid, names


def _per_item(refs, full, valid, problems, by_ref, reverie: bool) -> list[dict[str, Any]]:
    """One dict per reference item, in reference order (:func:`evaluate`'s ``per_item``)."""
    per_problem: dict[str, list[str]] = defaultdict(list)
    for iid, key, _ in problems:
        per_problem[iid].append(key)
    per_item = []
    for k, r in enumerate(refs):
        item: dict[str, Any] = {"instr_id": r.instr_id, "scan": r.scan, "valid": bool(valid[k])}
        if not valid[k]:
            keys = per_problem.get(r.instr_id, []) + per_problem.get(r.alias or "", [])
            item["problems"] = sorted(set(keys or ["missing"]))
        for name in full:
            v = float(full[name][k])
            item[name] = v if np.isfinite(v) else None
        if reverie:
            p = by_ref.get(k)
            item["pred_obj_id"] = None if p is None else p.pred_obj_id
            item["obj_id"] = r.obj_id
        per_item.append(item)
    return per_item


def problems_by_kind(problems: Iterable[Problem]) -> dict[str, list[tuple[str, str]]]:
    """Groups ``(id, key, detail)`` problems by key, in :data:`PROBLEMS` order."""
    groups: dict[str, list[tuple[str, str]]] = defaultdict(list)
    for iid, key, detail in problems:
        groups[key].append((iid, detail))
    return {k: groups[k] for k in PROBLEMS if k in groups}


def _problem_message(problems, preds, refs, dataset, split, source, alternatives) -> str:
    groups = problems_by_kind(problems)
    bad = len({i for i, _, _ in problems})
    lines = [
        f"{source}: {bad} instr_id(s) cannot be scored against {len(refs)} reference "
        f"items{' of ' + split if split else ''} ({dataset}); fix them or pass --lenient "
        "to score the rest and count these as failures:"
    ]
    for h in _hints(preds, refs, dataset, split, alternatives):  # first: they explain the rest
        lines.append(f"  hint: {h}")
    for key, entries in groups.items():
        lines.append(f"  {PROBLEMS[key]} [{len(entries)}]: {_fmt_ids(entries)}")
    return "\n".join(lines)


def split_label(path: str | os.PathLike) -> str:
    """A readable split name from an annotation file name (``R2R_val_unseen.json`` ->
    ``val_unseen``)."""
    name = os.path.basename(str(path))
    name = re.sub(r"(\.json|\.jsonl)(\.gz)?$", "", name)
    name = re.sub(r"^(R2R|REVERIE|RxR|rxr|synthetic)_", "", name)
    return re.sub(r"(_enc|_guide)$", "", name)


READER = {"r2r": "r2r", "synthetic": "r2r", "rxr": "rxr", "reverie": "reverie"}


class _IdsOnly:
    """A tokenizer stand-in: the scorer needs ids and paths, never the token ids."""

    def encode_batch(self, texts, max_len=None):
        return [[] for _ in texts]


def load_references(path, dataset: str):
    """Reference items of an annotation file, without tokenizing (ids and paths only)."""
    fmt = READER[dataset]
    return instructions.load_annotations(path, fmt, tokenizer=_IdsOnly(), max_len=None)


def format_table(aggregate: dict, title: str = "") -> str:
    """A two-column table: rates in percent, distances in metres."""
    rows = []
    for k, v in aggregate.items():
        if k in RATE_METRICS:
            rows.append((k.upper(), "n/a" if math.isnan(v) else f"{100 * v:6.2f} %"))
        else:
            rows.append((k.upper(), "n/a" if math.isnan(v) else f"{v:6.2f} m"))
    w = max([len(r[0]) for r in rows] + [6])
    lines = [title] if title else []
    lines += [f"{'metric':<{w}}  value", f"{'-' * w}  {'-' * 9}"]
    lines += [f"{k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)
