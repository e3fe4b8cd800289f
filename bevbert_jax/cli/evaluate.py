"""``bevbert-jax evaluate``: score a predictions file, write ``scores.json``, print a table.

::

    bevbert-jax evaluate --predictions preds.json --dataset r2r --split val_unseen \\
        [--annotations R2R_val_unseen.json] [--connectivity DIR] [--bboxes BBoxes.json.gz] \\
        [--out scores.json] [--lenient] [--spl shortest|expert] [--config synthetic]
    bevbert-jax evaluate --export W2/best --split val_unseen [--out scores.json] [--no-progress]

Data flags default to the config's data root (``data.root``; ``data.connectivity_dir``
defaults to ``{root}/connectivity``, the split's annotation file is found under ``{root}``
by the datasets' own file names, e.g. ``{root}/R2R/R2R_val_unseen.json``; ``data.annotations``,
when set, is that file or a folder to look in instead of the root). ``--out`` defaults to
``<predictions>.scores.json``. The output holds the aggregate metrics (rates as fractions), the
problems found (lenient mode) and one record per reference item; it is written atomically.
``--rgs at_stop`` (REVERIE) also requires the target to be visible from the stop viewpoint.
"""

from __future__ import annotations

import math
from pathlib import Path

from bevbert_jax import fileio
from bevbert_jax.cli.common import (
    DEFAULT_CONFIG,
    add_no_progress,
    progress_overrides,
    writable_file,
)
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.evaluation import evaluate as E
from bevbert_jax.evaluation import submission
from bevbert_jax.evaluation.evaluate import READER, format_table, load_references, split_label
from bevbert_jax.world import layout

CHOICES = ("r2r", "rxr", "reverie", "synthetic")
# other splits' files, for "the ids match val_seen" hints: (dataset, glob under root)
_ALT_GLOBS = (
    ("r2r", "R2R/R2R_*.json"),
    ("reverie", "REVERIE/REVERIE_*.json"),
    ("rxr", "RxR/rxr_*_guide.jsonl*"),
)


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", help="submission JSON (or JSONL) file to score")
    src.add_argument(
        "--export",
        help="an export folder (W/best of a finetune run, or bevbert-jax export): run the "
        "agent on --split, write the submission, then score it",
    )
    p.add_argument(
        "--submission",
        default=None,
        help="with --export: where the submission goes (default: beside --out, "
        "submission_<split>.json); episodes_<split>.jsonl (for show-episode) goes beside it",
    )
    p.add_argument(
        "--dataset", choices=CHOICES, default=None, help="default: the config's data.dataset"
    )
    p.add_argument(
        "--split",
        default=None,
        help="split name, e.g. val_unseen (picks the annotation file under the root)",
    )
    p.add_argument("--annotations", default=None, help="annotation file (overrides --split)")
    p.add_argument(
        "--connectivity",
        default=None,
        help="folder of {scan}_connectivity.json (default: from the config)",
    )
    p.add_argument(
        "--bboxes",
        default=None,
        help="REVERIE BBoxes.json[.gz] (default: {root}/REVERIE/BBoxes.json[.gz])",
    )
    p.add_argument("--out", default=None, help="scores file (default: <predictions>.scores.json)")
    p.add_argument(
        "--lenient",
        action="store_true",
        help="score the valid entries, count the rest as failures and list them",
    )
    p.add_argument(
        "--spl",
        choices=("shortest", "expert"),
        default=None,
        help="SPL's L: shortest start-goal distance or the expert path length "
        "(default: the config's eval.spl)",
    )
    p.add_argument(
        "--rgs",
        choices=("any", "at_stop"),
        default="any",
        help="REVERIE RGS: object id right (any, DUET's scorer) or also visible "
        "from the stop viewpoint (at_stop)",
    )
    p.add_argument(
        "--config",
        default=None,
        help="config file[:variant] for data paths (default: synthetic; with --export: the "
        "export's own config)",
    )
    add_no_progress(p)


def _alternatives(root: Path, current: Path):
    """Callable -> ``{"R2R val_seen": ids, ...}`` for the other annotation files under root
    and beside the current one (read only when a file does not match its references)."""

    def load():
        out = {}
        seen = {current.resolve()}
        for ds, pattern in _ALT_GLOBS:
            files = sorted(root.glob(pattern)) + sorted(current.parent.glob(Path(pattern).name))
            for f in files:
                if f.resolve() in seen or "_enc" in f.name:
                    continue
                seen.add(f.resolve())
                try:
                    ids = [it.instr_id for it in load_references(f, ds)]
                except DataError:
                    continue
                out[f"{ds.upper() if ds != 'rxr' else 'RxR'} {split_label(f)} ({f.name})"] = ids
        return out

    return load


def _input_file(flag: str, value: str) -> Path:
    p = Path(value)
    if p.is_dir():
        raise DataError(f"{flag} {p} is a folder; give the file itself")
    if not p.is_file():
        raise DataError(f"{flag} {p} does not exist; check the path")
    return p


def _resolve(args, cfg) -> dict:
    """The files to score with; ``notes`` says which of them came from defaults."""
    dataset = args.dataset or cfg.data.dataset
    if dataset not in CHOICES:
        raise DataError(f"dataset {dataset!r} cannot be scored; use --dataset r2r, rxr or reverie")
    _input_file("--predictions", args.predictions)
    root = Path(cfg.data.root)
    notes: list[str] = []
    world = ", which is a synthetic world" if (root / "world.json").is_file() else ""
    from_root = f"default under data.root={root}{world}"
    ann = _references(args, cfg, dataset, from_root, notes)
    if args.connectivity:
        conn = Path(args.connectivity)
    else:
        conn = layout.connectivity(cfg).candidates[0]
        where = "data.connectivity_dir" if cfg.data.connectivity_dir else from_root
        notes.append(f"connectivity: {conn} ({where}; --connectivity DIR picks another)")
    bboxes = _bboxes(args, cfg, root, ann, from_root, notes) if dataset == "reverie" else None
    out = writable_file(
        "--out",
        Path(args.out) if args.out else Path(str(args.predictions) + ".scores.json"),
        "scores.json",
    )
    _refuse_input_as_output(
        out, {"--predictions": Path(args.predictions), "--annotations": ann, "--bboxes": bboxes}
    )
    return dict(
        dataset=dataset,
        root=root,
        connectivity=conn,
        annotations=ann,
        bboxes=bboxes,
        spl=args.spl or cfg.eval.spl,
        split=args.split or _split_of(ann),
        out=out,
        notes=notes,
    )


def _references(args, cfg, dataset: str, from_root: str, notes: list[str]) -> Path:
    """The annotation file: ``--annotations``, else ``data.annotations`` (a file), else the
    ``--split``'s file under ``data.annotations`` (a folder) or the data root."""
    from bevbert_jax.world import instructions  # lazy: start-up
    from bevbert_jax.world.layout import check_data_root  # lazy: start-up

    root = Path(cfg.data.root)
    if args.annotations:
        return _input_file("--annotations", args.annotations)
    if cfg.data.annotations and Path(cfg.data.annotations).is_file():
        ann = Path(cfg.data.annotations)
        notes.append(f"references: {ann} (data.annotations; --annotations FILE picks another)")
        return ann
    if not args.split:
        raise DataError(
            "say which references to score against: --split NAME (a file under the "
            f"data root {root}) or --annotations FILE"
        )
    if cfg.data.annotations and Path(cfg.data.annotations).is_dir():
        ann_root = Path(cfg.data.annotations)
        where = f"under data.annotations={ann_root}"
    else:
        ann_root, where = check_data_root(root), from_root
    if ann_root == root:
        ann = layout.annotations(cfg, args.split, "finetune", READER[dataset]).get()
    else:
        ann = instructions.annotation_path(ann_root, READER[dataset], args.split)
    notes.append(
        f"references: {ann} (--split {args.split}, {where}; --annotations FILE picks another)"
    )
    return ann


def _bboxes(args, cfg, root: Path, ann: Path, from_root: str, notes: list[str]) -> Path:
    """REVERIE's BBoxes.json[.gz]: ``--bboxes``, else under ``{root}/REVERIE`` or beside the
    references."""
    if args.bboxes:
        return _input_file("--bboxes", args.bboxes)
    cands = list(layout.bboxes(cfg).candidates)
    cands += [ann.parent / n for n in ("BBoxes.json.gz", "BBoxes.json")]
    bboxes = next((c for c in cands if c.is_file()), None)
    if bboxes is None:
        raise DataError(
            "REVERIE scoring needs BBoxes.json[.gz]; pass --bboxes FILE "
            f"(not found at {', '.join(map(str, cands))})"
        )
    where = from_root if bboxes in layout.bboxes(cfg).candidates else "beside the references"
    notes.append(f"bboxes: {bboxes} ({where}; --bboxes FILE picks another)")
    return bboxes


def _refuse_input_as_output(out: Path, inputs: dict) -> None:
    """DataError if the scores file would replace one of the inputs (links resolved)."""
    target = out.resolve()
    for flag, p in inputs.items():
        if p is not None and p.resolve() == target:
            raise DataError(
                f"--out {out} is the {flag} file {p}: the scores would overwrite "
                "it; pass another --out (default: <predictions>.scores.json)"
            )
    if out.is_dir():
        raise DataError(f"--out {out} is a folder; pass a file name, e.g. --out scores.json")


def _split_of(path: Path) -> str:

    return split_label(path)


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


def write_scores(path: Path, payload: dict) -> None:
    """Writes JSON atomically (temp file + rename)."""

    fileio.write_json(path, _json_safe(payload), indent=1)


def run(args) -> int:

    if args.export:
        return run_export(args)
    cfg = config_lib.load_config(args.config or DEFAULT_CONFIG, progress_overrides(args))
    return score_file(args, cfg)


def run_export(args) -> int:
    """``--export E --split S``: the agent's greedy episodes on S -> submission (+ episode
    logs) -> scored as ``--predictions`` would score that file."""
    from bevbert_jax.navigate import agent  # lazy: start-up

    if not args.split:
        raise DataError("--export needs --split NAME, the split to run the agent on")
    if args.annotations:
        raise DataError("--export runs the agent on the config's --split; drop --annotations")
    exp = Path(args.export)
    cfg = agent.agent_config(exp, args.config, progress_overrides(args))
    out = writable_file(
        "--out",
        Path(args.out) if args.out else Path(f"scores_{args.split}.json"),
        "scores.json",
    )
    sub = writable_file(
        "--submission",
        Path(args.submission) if args.submission else out.parent / f"submission_{args.split}.json",
        "submission.json",
    )
    if sub.resolve() == out.resolve():
        raise DataError(f"--submission and --out are the same file {out}; give two names")
    episodes_file = sub.parent / f"episodes_{args.split}.jsonl"
    for flag, p in (("--out", out), ("--submission", sub), ("the episode log", episodes_file)):
        if exp.resolve() in p.resolve().parents:  # never write into the export
            raise DataError(f"{flag} {p} is inside the export {exp}; write the results elsewhere")
    result = agent.agent_on_split(cfg, exp, args.split, sub, episodes_file)
    print(f"wrote {sub} ({result['episodes']} episodes) and {episodes_file}")
    if not result["has_paths"]:
        print(f"{args.split} has no expert paths (a test split?): nothing to score")
        return 0
    args.predictions = str(sub)
    args.out = str(out)
    args.config = args.config or DEFAULT_CONFIG
    return score_file(args, cfg)


def score_file(args, cfg) -> int:
    from bevbert_jax.world import instructions, scenes  # lazy: start-up

    r = _resolve(args, cfg)
    for note in r["notes"]:  # before anything can fail: the files the defaults picked
        print(f"using {note}", flush=True)
    preds, parse_problems = submission.read_predictions(args.predictions)
    refs = load_references(r["annotations"], r["dataset"])
    bboxes = instructions.load_bboxes(r["bboxes"]) if r["bboxes"] else None
    graphs = scenes.Scenes(r["connectivity"])
    report: list = []
    agg, items = E.evaluate(
        preds,
        refs,
        graphs,
        r["dataset"],
        lenient=args.lenient,
        spl=r["spl"],
        rgs=args.rgs,
        bboxes=bboxes,
        source=str(args.predictions),
        split=r["split"],
        parse_problems=parse_problems,
        report=report,
        alternatives=_alternatives(r["root"], r["annotations"]),
    )
    groups = E.problems_by_kind(report)
    payload = {
        "dataset": r["dataset"],
        "split": r["split"],
        "predictions": str(args.predictions),
        "annotations": str(r["annotations"]),
        "connectivity": str(r["connectivity"]),
        "spl": r["spl"],
        "rgs": args.rgs if r["dataset"] == "reverie" else None,
        "lenient": bool(args.lenient),
        "aggregate": agg,
        "num_items": len(items),
        "num_valid": sum(i["valid"] for i in items),
        "problems": {k: [i for i, _ in v] for k, v in groups.items()},
        "items": items,
    }
    write_scores(r["out"], payload)
    title = (
        f"{r['dataset']} {r['split']}: {payload['num_valid']} of {len(items)} "
        f"trajectories valid (SPL: {r['spl']})"
    )
    print(format_table(agg, title))
    for k, v in groups.items():
        shown = ", ".join(i for i, _ in v[: E.SHOWN_IDS])
        more = (
            f" ... and {len(v) - E.SHOWN_IDS} more (all in {r['out']})"
            if len(v) > E.SHOWN_IDS
            else ""
        )
        print(f"counted as failures / ignored - {E.PROBLEMS[k]} [{len(v)}]: {shown}{more}")
    print(f"wrote {r['out']}")
    return 0
