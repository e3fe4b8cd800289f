#!/usr/bin/env python
"""Collects ``bevbert-jax demo`` runs (an ablation sweep's) into a markdown table in the paper's
layout: the swept keys first, then val_seen and val_unseen SR / SPL / nDTW / NE.

    python launch/collect_ablations.py --runs runs/kappa [--runs RUN_OR_SWEEP ...] [--out table.md]
        [--keys maps.kappa,...]

``--runs`` names a demo run (a folder with the demo's ``config.json``) or a sweep's workdir (a
folder of them, as ``launch/sweep.py --workdir`` makes); every run found goes into one table. A
run's numbers are its main agent's row of ``results.json`` (the demo's last file); a run without
it whose ``finetune/metrics.jsonl`` holds the final validation (fine-tuning done, the demo's
evaluation not) is read from there; any other run is skipped with a note. The key columns are
the config keys (from each run's resolved ``config.json``; ``tasks.*`` from its pretrain stage)
whose values differ between the runs found, unfinished ones included, or ``--keys``. Where the
proxy tasks are a column, a run whose results.json has the demo's 'same agent, no pre-training'
row (demo.baseline_agents on) adds it as the row "none" (paper Table 6, row 1). The best value
of each metric column is in bold (unless every run has it).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SPLITS = ("val_seen", "val_unseen")
METRICS = ("sr", "spl", "ndtw", "ne")
MAIN_AGENT = "BEVBert agent (pre-trained + fine-tuned)"  # bevbert_jax.demo.AGENTS
SCRATCH_AGENT = "same agent, no pre-training"
# the ablations' keys, in the paper's column order, with their column titles
KNOWN_KEYS = {
    "model.map_variant": "map",
    "tasks.names": "proxy tasks",
    "maps.map_scale": "scale",
    "maps.cell_size": "cell size",
    "maps.kappa": "κ",
}
VARIANT_ORDER = ("topo", "metric", "hybrid")  # paper Table 5's row order
# keys never shown as a column: where things are, how they are logged, and keys that only
# follow another one (tasks.ratios goes with tasks.names)
IGNORED = (
    "data.root",
    "data.maps_dir",
    "data.connectivity_dir",
    "data.observations",
    "data.annotations",
    "data.objects",
    "data.vocab",
    "data.augmentation",
    "ckpt.",
    "log.",
    "demo.",
    "tasks.ratios",
    "stage",
)


class CollectError(RuntimeError):
    """A --runs folder that cannot be read; the message says why, on one line."""


@dataclass
class Run:
    path: Path
    config: dict[str, Any]  # flat: tasks.* from the pretrain stage, the rest from finetune
    rows: dict[str, dict[str, Any]] = field(default_factory=dict)  # agent label -> metrics
    source: str = ""  # where the metrics came from; "" while unfinished


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CollectError(f"{path} cannot be read: {e}") from None


def is_demo_run(folder: Path) -> bool:
    """Whether ``folder`` holds a demo's config.json (both stages' resolved configs)."""
    p = folder / "config.json"
    if not p.is_file():
        return False
    d = _read_json(p)
    return isinstance(d, dict) and {"pretrain", "finetune"} <= set(d)


def find_runs(paths: list[str]) -> tuple[list[Path], list[str]]:
    """The demo runs under ``paths`` (each a run or a folder of runs) and notes on the
    sub-folders skipped; a path that is neither is a CollectError."""
    runs, notes = [], []
    for name in paths:
        p = Path(name)
        if not p.exists():
            raise CollectError(f"--runs {name}: no such folder")
        if not p.is_dir():
            raise CollectError(f"--runs {name}: not a folder (give a demo run's workdir)")
        if (p / "config.json").is_file():
            if not is_demo_run(p):
                raise CollectError(
                    f"--runs {name}: not a demo run (its config.json has no 'pretrain' and "
                    "'finetune' stages; bevbert-jax demo writes both)"
                )
            runs.append(p)
            continue
        subs = sorted(q for q in p.iterdir() if q.is_dir())
        found = [q for q in subs if is_demo_run(q)]
        if not found:
            raise CollectError(
                f"--runs {name}: not a demo run (no config.json) nor a folder of demo runs"
            )
        runs += found
        notes += [
            f"skipped {q}: not a demo run (no demo config.json)" for q in subs if q not in found
        ]
    return runs, notes


def _final_finetune_eval(run: Path, total: int) -> dict[str, float] | None:
    """The fine-tuning run's validation at its last step (``total``), or None."""
    path = run / "finetune" / "metrics.jsonl"
    if not path.is_file():
        return None
    out: dict[str, float] = {}
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line
        if row.get("step") == total:
            out.update({k: v for k, v in row.items() if k.startswith("eval/")})
    return out or None


def load_run(path: Path) -> Run:
    """A run's flat config and, when it has finished, its agents' metrics."""
    d = _read_json(path / "config.json")
    pre, ft = _flat(d["pretrain"]), _flat(d["finetune"])
    config = {k: v for k, v in ft.items() if not k.startswith("tasks.")}
    config.update({k: v for k, v in pre.items() if k.startswith("tasks.")})
    run = Run(path, config)
    res = path / "results.json"
    if res.is_file():
        payload = _read_json(res)
        rows = payload.get("rows") if isinstance(payload, dict) else None
        if not isinstance(rows, list):
            raise CollectError(f"{res} is not a demo's results.json (no 'rows' list)")
        run.rows = {r.get("agent", ""): r for r in rows if isinstance(r, dict)}
        if MAIN_AGENT not in run.rows:
            raise CollectError(f"{res} has no row {MAIN_AGENT!r}")
        run.source = "results.json"
        return run
    got = _final_finetune_eval(path, int(ft.get("schedule.total_steps", -1)))
    if got is not None:
        run.rows = {MAIN_AGENT: got}
        run.source = "finetune/metrics.jsonl"
    return run


def swept_keys(runs: list[Run]) -> list[str]:
    """The config keys whose values differ between ``runs``: the ablations' keys first (in
    the paper's order), then any other, sorted; of keys with equal values in every run (one
    FieldReference, e.g. model.map_scale and maps.map_scale) only the first is kept."""
    keys = set().union(*(r.config for r in runs))
    differ = [
        k
        for k in keys
        if not any(k == i or (i.endswith(".") and k.startswith(i)) for i in IGNORED)
        and len({repr(r.config.get(k)) for r in runs}) > 1
    ]
    differ.sort(key=lambda k: (list(KNOWN_KEYS).index(k) if k in KNOWN_KEYS else 99, k))
    out, seen = [], set()
    for k in differ:
        sig = tuple(repr(r.config.get(k)) for r in runs)
        if sig not in seen:
            seen.add(sig)
            out.append(k)
    if not out:  # one run (or identical configs): the known keys named in the folder names
        out = [k for k in KNOWN_KEYS if any(f"{k.split('.')[-1]}=" in r.path.name for r in runs)]
    return out


def cell_text(key: str, value: Any) -> str:
    if key == "tasks.names":
        return " + ".join(str(t).upper() for t in value) if value else "none"
    if key == "maps.map_scale":
        return f"{value}×{value}"
    if key == "maps.cell_size":
        return f"{value:g} m"
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return str(value)


def _sort_value(key: str, value: Any):
    if key == "model.map_variant" and value in VARIANT_ORDER:
        return (0, VARIANT_ORDER.index(value), "")
    if key == "tasks.names":
        return (0, len(value or ()), repr(value))
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (0, float(value), "")
    return (1, 0.0, repr(value))


def metric_value(vals: dict[str, Any], split: str, metric: str) -> float | None:
    v = vals.get(f"eval/{split}/{metric}")
    if v is None:
        return None
    if isinstance(v, list):  # several seeds (the demo's random baselines)
        return sum(v) / len(v) if v else None
    return float(v)


def table(runs: list[Run], keys: list[str] | None = None) -> tuple[str, list[str]]:
    """The markdown table of the finished ``runs`` and the notes on the others."""
    keys = swept_keys(runs) if keys is None else keys
    notes = [
        f"skipped {r.path}: unfinished (no results.json, no final validation in "
        "finetune/metrics.jsonl)"
        for r in runs
        if not r.source
    ]
    rows: list[tuple[list[Any], dict[str, Any], str]] = []
    for r in runs:
        if not r.source:
            continue
        cols = [r.config.get(k) for k in keys]
        where = str(r.path) + ("" if r.source == "results.json" else f" ({r.source})")
        rows.append((cols, r.rows[MAIN_AGENT], where))
        if "tasks.names" in keys and SCRATCH_AGENT in r.rows:
            none = [() if k == "tasks.names" else c for k, c in zip(keys, cols)]
            rows.append((none, r.rows[SCRATCH_AGENT], f"{r.path} ({SCRATCH_AGENT})"))
    rows.sort(key=lambda row: [_sort_value(k, v) for k, v in zip(keys, row[0])])
    size = "maps.map_scale" in keys or "maps.cell_size" in keys
    head = ["#"] + [KNOWN_KEYS.get(k, k) for k in keys] + (["map size"] if size else [])
    head += [f"{s} {m.upper() if m != 'ndtw' else 'nDTW'}" for s in SPLITS for m in METRICS]
    head.append("run")
    values = [[metric_value(v, s, m) for s in SPLITS for m in METRICS] for _, v, _ in rows]
    best = []
    for j, (_, m) in enumerate((s, m) for s in SPLITS for m in METRICS):
        col = [v[j] for v in values if v[j] is not None]
        # no bold where every run has the same value
        best.append(None if len(set(col)) < 2 else (min(col) if m == "ne" else max(col)))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, ((cols, _, where), vals) in enumerate(zip(rows, values)):
        cells = [str(i + 1)] + [cell_text(k, c) for k, c in zip(keys, cols)]
        if size:
            c = dict(zip(keys, cols))
            scale = c.get("maps.map_scale", runs[0].config.get("maps.map_scale"))
            cell = c.get("maps.cell_size", runs[0].config.get("maps.cell_size"))
            cells.append(f"{float(scale) * float(cell):g} m")
        for j, ((_, m), v) in enumerate(zip(((s, m) for s in SPLITS for m in METRICS), vals)):
            if v is None:
                cells.append("-")
                continue
            text = f"{v:.2f} m" if m == "ne" else f"{100 * v:.1f}"
            cells.append(f"**{text}**" if best[j] is not None and v == best[j] else text)
        cells.append(where)
        lines.append("| " + " | ".join(cells) + " |")
    if not rows:
        notes.append("no finished run: the table is empty")
    return "\n".join(lines), notes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--runs",
        action="append",
        required=True,
        help="a demo run's workdir or a sweep's (a folder of runs); repeat for more",
    )
    p.add_argument("--out", help="also write the table (and the notes) to this markdown file")
    p.add_argument(
        "--keys", help="the key columns, comma-separated (default: the keys the runs differ in)"
    )
    a = p.parse_args(argv)
    try:
        paths, notes = find_runs(a.runs)
        runs = [load_run(q) for q in paths]
        keys = [k.strip() for k in a.keys.split(",") if k.strip()] if a.keys else None
        text, more = table(runs, keys)
    except CollectError as e:
        print(f"collect_ablations: error: {e}", file=sys.stderr)
        return 2
    notes += more
    legend = (
        "SR, SPL, nDTW in %, NE in metres (greedy agents, each run's final validation); "
        "best in bold."
    )
    print(text)
    print("\n" + legend)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        body = text + "\n\n" + legend + "\n" + "".join(f"\n- {n}" for n in notes)
        out.write_text(body + "\n")
        print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
