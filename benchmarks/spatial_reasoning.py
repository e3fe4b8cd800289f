#!/usr/bin/env python
"""Spatial reasoning (paper Fig. 5): SR and SPL grouped by the number of spatial and numerical
tokens in the instruction, one column pair per run (e.g. the hybrid and the topo-only agents of
the map_variant ablation).

    python benchmarks/spatial_reasoning.py --runs runs/map_variant/map_variant=hybrid \
        runs/map_variant/map_variant=topo_names=mlm,hsap_ratios=5,5 [--split val_unseen] \
        [--buckets 0-1,2,3,4,5+] [--tokens paper|words] [--connectivity DIR] [--out FILE]

A run is a ``bevbert-jax demo`` workdir: its ``eval/episodes_<split>.jsonl`` (the fine-tuned
agent's greedy episodes; the demo writes val_unseen) and its ``config.json`` (the connectivity
folder: ``data.connectivity_dir``, default ``{data.root}/connectivity``; relative paths are
tried from here, then under the run). An episode succeeds when its last viewpoint is within
3 m of the expert path's last one (shortest-path distance on the scan graph, as SR); SPL is
success x shortest / max(walked, shortest). Episodes without an expert path are left out.

Tokens (``--tokens``):

- ``paper`` (default): the paper's templates (appendix "Spatial and Numerical Tokens", 25
  spatial phrases such as "on your left", "next to", "front of", and 24 numerical tokens,
  "first".."eighth", "one".."eight", "1".."8"), the same lists the synthetic instructions are
  generated with (``bevbert_jax.synthetic.language``);
- ``words``: a broader list of single spatial / numerical words (:data:`WORDS`: left, right,
  front, behind, past, through, toward(s), around, between, across, up, down, straight,
  forward, back, the ordinals and the numbers one..eight).

Matches are whole words, case-insensitive, longest phrase first and non-overlapping ("to your
left of" is one "to your left"; "nearest" is not also "near"). The paper groups by the count
and omits groups of fewer than 40 instructions; here every group is shown with its size
(``--min-episodes`` hides small ones). The default buckets fit the synthetic world (default
config, seed 0): its 216 val_unseen instructions hold 0 to 8 of the paper's tokens, so
``0-1,2,3,4,5+`` gives groups of 47 / 50 / 43 / 44 / 32 (the brief's ``0-1,2-3,4-5,6+`` would
leave 17 in the last); with ``--tokens words`` (1 to 10 a sentence) the default is
``0-2,3-4,5-6,7+`` (60 / 84 / 44 / 28).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

# the paper's appendix table "Templates of spatial and numerical tokens", which the synthetic
# instructions are written from: one list, in bevbert_jax/synthetic/language.py
from bevbert_jax.synthetic.language import NUMERICAL_TOKENS, SPATIAL_TOKENS

_ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth")
_NUMBERS = ("one", "two", "three", "four", "five", "six", "seven", "eight")
PAPER = SPATIAL_TOKENS + NUMERICAL_TOKENS
WORDS = (
    "left",
    "right",
    "front",
    "behind",
    "past",
    "through",
    "toward",
    "towards",
    "around",
    "between",
    "across",
    "up",
    "down",
    "straight",
    "forward",
    "back",
    *_ORDINALS,
    *_NUMBERS,
)
TOKEN_LISTS = {"paper": PAPER, "words": WORDS}
DEFAULT_BUCKETS = {"paper": "0-1,2,3,4,5+", "words": "0-2,3-4,5-6,7+"}
SUCCESS_RADIUS = 3.0  # metres, as SR (bevbert_jax.evaluation.metrics.ERROR_MARGIN)


class SpatialError(RuntimeError):
    """A run or an argument that cannot be used; the message says why, on one line."""


def token_pattern(tokens=PAPER) -> re.Pattern:
    """Whole-word matches of ``tokens``, the longest first (so that a phrase is one match)."""
    alts = sorted({t.lower() for t in tokens}, key=lambda t: (-len(t), t))
    return re.compile(r"\b(?:" + "|".join(re.escape(t) for t in alts) + r")\b")


_PATTERNS: dict[tuple[str, ...], re.Pattern] = {}


def count_tokens(text: str, tokens=PAPER) -> int:
    """How many of ``tokens`` ``text`` holds (case-insensitive, non-overlapping)."""
    key = tuple(tokens)
    if key not in _PATTERNS:
        _PATTERNS[key] = token_pattern(key)
    return len(_PATTERNS[key].findall(text.lower()))


def parse_buckets(text: str) -> list[tuple[int, int | None, str]]:
    """``"0-1,2-3,6+"`` -> ``[(0, 1, "0-1"), (2, 3, "2-3"), (6, None, "6+")]`` (inclusive);
    a bare ``k`` is ``k-k``. Buckets must be increasing and must not overlap."""
    out: list[tuple[int, int | None, str]] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if part.endswith("+"):
                lo, hi = int(part[:-1]), None
            elif "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
            else:
                lo = hi = int(part)
        except ValueError:
            raise SpatialError(
                f"--buckets {text!r}: {part!r} is not LO-HI, K or LO+ (e.g. 0-1,2,3,4,5+)"
            ) from None
        if lo < 0 or (hi is not None and hi < lo):
            raise SpatialError(f"--buckets {text!r}: {part!r} is empty or negative")
        if out and (out[-1][1] is None or lo <= out[-1][1]):
            raise SpatialError(f"--buckets {text!r}: {part!r} overlaps the bucket before it")
        out.append((lo, hi, part))
    if not out:
        raise SpatialError(f"--buckets {text!r}: no bucket")
    return out


def bucket_of(n: int, buckets) -> str | None:
    for lo, hi, label in buckets:
        if n >= lo and (hi is None or n <= hi):
            return label
    return None


def connectivity_dir(run: Path, override: str | None = None) -> Path:
    """The run's connectivity folder (``--connectivity``, else from its config.json)."""
    if override:
        p = Path(override)
        if not p.is_dir():
            raise SpatialError(f"--connectivity {override}: no such folder")
        return p
    cfg = run / "config.json"
    if not cfg.is_file():
        raise SpatialError(f"{run} is not a demo run (no config.json); pass a demo's --workdir")
    d = json.loads(cfg.read_text())
    data = d.get("finetune", d).get("data", {})
    root = Path(data.get("root", ""))
    conn = Path(data["connectivity_dir"]) if data.get("connectivity_dir") else root / "connectivity"
    for cand in (conn, run / conn, run / "world" / "connectivity"):
        if cand.is_dir():
            return cand
    raise SpatialError(
        f"{run}: its connectivity folder {conn} does not exist (from here or under the run); "
        "pass --connectivity DIR"
    )


def episodes(run: Path, split: str = "val_unseen") -> list[dict]:
    """The run's episode logs of ``split`` (the demo's ``eval/episodes_<split>.jsonl``)."""
    if not run.is_dir():
        raise SpatialError(f"--runs {run}: no such folder")
    path = run / "eval" / f"episodes_{split}.jsonl"
    if not path.is_file():
        raise SpatialError(
            f"{run} has no {path.relative_to(run)} (the demo writes it last: an unfinished "
            "run, or not a demo run)"
        )
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def outcomes(run: Path, split: str = "val_unseen", tokens=PAPER, connectivity=None):
    """Per episode ``(token count, success 0/1, SPL)``, and how many were left out (no expert
    path)."""
    from bevbert_jax.world import scenes

    eps = episodes(run, split)
    graphs = scenes.Scenes(connectivity_dir(run, connectivity))
    out, left_out = [], 0
    for e in eps:
        expert = e.get("expert_path") or []
        walk = [t[0] if isinstance(t, (list, tuple)) else t for t in e.get("trajectory") or []]
        if not expert or not walk:
            left_out += 1
            continue
        g = graphs[e["scan"]]
        success = float(g.distance(walk[-1], expert[-1]) <= SUCCESS_RADIUS)
        shortest = g.distance(walk[0], expert[-1])
        walked = g.path_length(walk)
        spl = success * shortest / max(walked, shortest) if max(walked, shortest) > 0 else success
        out.append((count_tokens(e.get("instruction", ""), tokens), success, spl))
    return out, left_out


def report(
    runs: list[Path],
    split: str = "val_unseen",
    buckets: str | None = None,
    tokens: str = "paper",
    connectivity: str | None = None,
    min_episodes: int = 0,
) -> tuple[str, list[str]]:
    """The markdown table (one row per bucket, then all episodes) and notes."""
    if tokens not in TOKEN_LISTS:
        raise SpatialError(f"--tokens {tokens!r}: use one of {', '.join(TOKEN_LISTS)}")
    bks = parse_buckets(buckets or DEFAULT_BUCKETS[tokens])
    names = [r.name for r in runs]
    if len(set(names)) < len(names):
        names = [str(r) for r in runs]
    notes: list[str] = []
    per_run = []
    for run, name in zip(runs, names):
        got, left = outcomes(run, split, TOKEN_LISTS[tokens], connectivity)
        if left:
            notes.append(f"{name}: {left} episodes without an expert path left out")
        outside = [n for n, _, _ in got if bucket_of(n, bks) is None]
        if outside:
            notes.append(
                f"{name}: {len(outside)} episodes outside every bucket (token counts "
                f"{sorted(set(outside))}); widen --buckets"
            )
        groups: dict[str, list[tuple[float, float]]] = {label: [] for *_, label in bks}
        for n, s, spl in got:
            label = bucket_of(n, bks)
            if label is not None:
                groups[label].append((s, spl))
        groups["all"] = [(s, spl) for _, s, spl in got]
        per_run.append(groups)
    labels = [label for *_, label in bks] + ["all"]
    sizes = {label: [len(g[label]) for g in per_run] for label in labels}
    same = all(len(set(v)) == 1 for v in sizes.values())
    head = [f"{tokens} tokens"] + (["episodes"] if same else [])
    for name in names:
        head += ([] if same else [f"{name} n"]) + [f"{name} SR", f"{name} SPL"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label in labels:
        if label != "all" and max(sizes[label]) < min_episodes:
            if max(sizes[label]):
                notes.append(f"group {label} hidden: {max(sizes[label])} < --min-episodes")
            continue
        cells = [label] + ([str(sizes[label][0])] if same else [])
        for groups in per_run:
            g = groups[label]
            if not same:
                cells.append(str(len(g)))
            if g:
                cells += [f"{100 * sum(s for s, _ in g) / len(g):.1f}"]
                cells += [f"{100 * sum(p for _, p in g) / len(g):.1f}"]
            else:
                cells += ["-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines), notes


def main(argv=None) -> int:
    from bevbert_jax.errors import DataError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="demo workdirs, one column each")
    p.add_argument("--split", default="val_unseen")
    p.add_argument(
        "--buckets",
        help="token-count groups, e.g. 0-1,2,3,4,5+ (the default; words: 0-2,3-4,5-6,7+)",
    )
    p.add_argument("--tokens", default="paper", choices=sorted(TOKEN_LISTS))
    p.add_argument("--connectivity", help="the scans' connectivity folder (default: the run's)")
    p.add_argument("--min-episodes", type=int, default=0, help="hide smaller groups")
    p.add_argument("--out", help="also write the table to this markdown file")
    a = p.parse_args(argv)
    try:
        text, notes = report(
            [Path(r) for r in a.runs], a.split, a.buckets, a.tokens, a.connectivity, a.min_episodes
        )
    except (SpatialError, DataError) as e:
        print(f"spatial_reasoning: error: {e}", file=sys.stderr)
        return 2
    what = {
        "paper": "the paper's spatial and numerical tokens",
        "words": "spatial and numerical words",
    }
    legend = (
        f"SR / SPL in % on {a.split}, grouped by the number of {what[a.tokens]} in the "
        f"instruction (--tokens {a.tokens})."
    )
    print(text + "\n\n" + legend)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    if a.out:
        Path(a.out).write_text(text + "\n\n" + legend + "\n" + "".join(f"\n- {n}" for n in notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
