#!/usr/bin/env python
"""Collects ``bevbert-jax demo`` runs that differ only in their seed into one table: every
agent's val_seen / val_unseen SR, SPL, nDTW and NE as mean ± std over the runs, and the margin
of the demo's main agent over every other row on one split's SR, run by run.

    python launch/collect_seeds.py --runs workdirs/demo_s0 workdirs/demo_s1 workdirs/demo_s2 \
        [--split val_unseen] [--out seeds.md]

A run is a finished demo workdir (its ``results.json``). A trained agent's row gives one value
a run (mean ± std over the runs); a random baseline's row has several seeds within a run, and
the table pools them over the runs (mean ± std over every seed of every run), while its margin
in a run is taken against the mean of its seeds in that run. The margin of a run is the main
agent's SR minus the row's SR in that run, in points.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bevbert_jax import demo

MAIN_AGENT = demo.AGENTS[0][1]  # the demo's main agent's row
SPLITS = ("val_seen", "val_unseen")


class CollectError(RuntimeError):
    pass


def load(run: Path) -> list[dict]:
    """The rows of a finished demo run's results.json."""
    path = run / "results.json"
    if not path.is_file():
        raise CollectError(
            f"{run} has no results.json: not a finished demo run (run `bevbert-jax demo "
            f"--workdir {run}` to finish it)"
        )
    try:
        rows = json.loads(path.read_text())["rows"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CollectError(f"{path} is not a demo's results.json ({e})") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise CollectError(f"{path} is not a demo's results.json (its rows are not objects)")
    if not any(r.get("agent") == MAIN_AGENT for r in rows):
        raise CollectError(f"{path} has no row {MAIN_AGENT!r}")
    return rows


def load_stats(run: Path) -> dict:
    """The ``sr_stats`` of a demo run's results.json (``{}`` for a run from before the demo
    wrote them): per row, SR's standard error and the paired margin with its error."""
    try:
        got = json.loads((run / "results.json").read_text()).get("sr_stats", {})
    except (OSError, json.JSONDecodeError, AttributeError):
        return {}
    return got if isinstance(got, dict) else {}


def paired_section(runs: list[Path], split: str) -> str:
    """The main agent's paired margin over each row of the SR table, run by run (the same
    episodes; ± its standard error clustered by path), or ``''`` where no run has them."""
    stats = [load_stats(r) for r in runs]
    names = [n for n in (stats[0] if stats else {}) if n != MAIN_AGENT]
    if not names:
        return ""
    key = f"{split}/paired_diff"
    lines = [
        f"Paired margin of the main agent's {split} SR over each row, on the same episodes, "
        "in points ± its standard error (clustered by path), run by run:",
        "",
        "| row | " + " | ".join(f"run {j + 1}" for j in range(len(runs))) + " |",
        "|" + "---|" * (len(runs) + 1),
    ]
    for name in names:
        cells = []
        for st in stats:
            v = st.get(name, {})
            ok = key in v and v[key] is not None
            cells.append(f"{100 * v[key]:+.1f} ± {100 * v[key + '_se']:.1f}" if ok else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_run_value(v) -> float:
    """A row's value in one run: the value, or the mean over the row's seeds."""
    return float(np.mean(np.atleast_1d(np.asarray(v, np.float64))))


def collect(runs: list[Path], split: str = "val_unseen") -> tuple[str, str]:
    """(the table over the runs, the margins section), as markdown."""
    loaded = [load(r) for r in runs]
    names = [r["agent"] for r in loaded[0]]
    for run, rows in zip(runs[1:], loaded[1:], strict=True):
        got = [r["agent"] for r in rows]
        if got != names:
            raise CollectError(
                f"{run}'s agents ({', '.join(got)}) are not {runs[0]}'s ({', '.join(names)}); "
                "collect runs of the same demo"
            )
    table_rows, shown = [], []
    for i, name in enumerate(names):
        keys = [k for k in loaded[0][i] if k.startswith("eval/")]
        vals = {k: [per_run_value(rows[i][k]) for rows in loaded if k in rows[i]] for k in keys}
        table_rows.append((name, vals))
        # shown: a random baseline's seeds pooled over the runs (its spread over seeds)
        pooled = {
            k: [float(x) for rows in loaded if k in rows[i] for x in np.atleast_1d(rows[i][k])]
            for k in keys
        }
        shown.append((name, pooled))
    found = {k for _, v in table_rows for k in v}
    splits = [s for s in SPLITS if any(k.startswith(f"eval/{s}/") for k in found)]
    text = demo.table(shown, splits)
    key = f"eval/{split}/sr"
    main = dict(table_rows)[MAIN_AGENT].get(key)
    if not main:
        raise CollectError(f"the runs have no {key} of {MAIN_AGENT!r}")
    lines = [
        f"Margin of the main agent's {split} SR over each row, in points, run by run "
        f"({', '.join(str(r) for r in runs)}):",
        "",
        "| row | " + " | ".join(f"run {j + 1}" for j in range(len(runs))) + " | min | mean |",
        "|" + "---|" * (len(runs) + 3),
    ]
    for name, vals in table_rows:
        if name == MAIN_AGENT or key not in vals:
            continue
        m = 100.0 * (np.asarray(main) - np.asarray(vals[key]))
        cells = [f"{x:+.1f}" for x in m] + [f"{m.min():+.1f}", f"{m.mean():+.1f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return text, "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="demo workdirs")
    ap.add_argument("--split", default="val_unseen", help="the split of the margins")
    ap.add_argument("--out", type=Path, help="also write the markdown here")
    args = ap.parse_args(argv)
    if args.out and any(args.out.resolve() == (r / "results.json").resolve() for r in args.runs):
        print(f"collect_seeds: --out {args.out} is one of the runs' results.json", file=sys.stderr)
        return 2
    try:
        text, margins = collect(args.runs, args.split)
    except CollectError as e:
        print(f"collect_seeds: {e}", file=sys.stderr)
        return 2
    n = len(args.runs)
    md = f"{text}\n\nMean ± std over {n} run(s); SR, SPL, nDTW in %, NE in metres.\n\n{margins}\n"
    paired = paired_section(args.runs, args.split)
    if paired:
        md += f"\n{paired}\n"
    print(md)
    if args.out:
        if args.out.exists() and args.out.is_dir():
            print(f"collect_seeds: --out {args.out} is a folder; name a file", file=sys.stderr)
            return 2
        args.out.write_text(md)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
