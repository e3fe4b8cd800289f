"""SR of a scripted reader of the synthetic world's instructions, beside the blind bound.

The reader (:mod:`bevbert_jax.navigate.reader`) parses an instruction into the world's
template grammar, keeps the goals of the path prior whose shortest paths contradict the text
least, and stops at the node within 3 m of most of them (likelier ones weigh more). It reads
the episode's scan, start, heading and text only. Each split reports, scored by the project's
scorer (:func:`bevbert_jax.navigate.agent.score_items`: success = the stop within 3 m, graph
distance, of the goal):

- ``reader SR, full text``: the reader on the whole instruction;
- ``reader SR, cut text``: on the text the model reads, the instruction cut to
  ``model.max_text_len`` word pieces (decoded from the episode's token ids);
- ``blind bound SR``: the stop of an agent that knows the graph and the prior but not the
  text (:func:`bevbert_jax.navigate.baselines.best_blind_stop`, as ``blind_bound.py``).

Each SR is given with its standard error clustered by path (the instructions of one path,
``instr_id`` ``{path_id}_{k}``, are not independent draws). A second table says how much the
cut takes: the instructions it shortens, those that lose the stop clause whole (none of its
words left) and the reader's SR on those.

Usage::

    python benchmarks/scripted_reader.py --data-root workdirs/demo/world
    python benchmarks/scripted_reader.py --data-root W/world --override model.max_text_len=64
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def measure(cfg, splits, lo: int, hi: int) -> list[dict]:
    """One row a split (see the module doc)."""
    from bevbert_jax.evaluation import stats
    from bevbert_jax.evaluation.submission import Prediction
    from bevbert_jax.navigate import agent, baselines, reader
    from bevbert_jax.navigate.env import NavEnv
    from bevbert_jax.world.tokenizers import tokenizer_from_config

    env = NavEnv.from_config(cfg)
    tok = tokenizer_from_config(cfg)
    rd = reader.from_config(cfg, env, lo, hi)
    max_len = int(cfg.model.max_text_len)
    rows = []
    for split in splits:
        items, eps = agent.load_split(cfg, split)
        if not eps:
            raise ValueError(f"split {split} of {cfg.data.root} has no instructions")
        cut_text = [reader.model_text(ep, tok) for ep in eps]
        walks: dict[str, list] = {"full": [], "cut": [], "blind": []}
        for ep, text in zip(eps, cut_text):
            walks["full"].append(rd.trajectory(env, ep))
            walks["cut"].append(rd.trajectory(env, ep, text))
            walks["blind"].append(baselines.blind_stop(env, ep, lo, hi))
        clusters = [stats.path_of(ep.instr_id) for ep in eps]
        row: dict = dict(split=split, episodes=len(eps), paths=len(set(clusters)))
        success = {}
        for name, trajs in walks.items():
            preds = [Prediction(ep.instr_id, list(t)) for ep, t in zip(eps, trajs)]
            _, per = agent.score_items(cfg, env, items, preds, split)
            success[name] = np.array([bool(p["sr"]) for p in per])
            row[name] = _pct(stats.clustered_mean(success[name], clusters))
        # what the cut takes: the instructions it shortens, those left without a stop clause
        long = np.array([len(tok.encode(ep.instruction)) > max_len for ep in eps])
        lost = np.array([not _has_stop(reader.parse(t)) for t in cut_text])
        row.update(
            n_cut=int(long.sum()),
            n_lost=int(lost.sum()),
            lost_sr=_pct(stats.clustered_mean(success["cut"][lost], np.array(clusters)[lost])),
            max_len=max_len,
        )
        rows.append(row)
    return rows


def _pct(v: tuple[float, float]) -> tuple[float, float]:
    return 100 * v[0], 100 * v[1]


def _has_stop(reading) -> bool:
    from bevbert_jax.navigate.reader import STOP_KEYS

    return any(c.only(STOP_KEYS) for c in reading.clauses)


def _sr(v: tuple[float, float]) -> str:
    return "-" if not np.isfinite(v[0]) else f"{v[0]:.1f} ± {v[1]:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True, help="the synthetic world (W/world of a demo)")
    ap.add_argument("--config", default=str(ROOT / "configs/synthetic.py"))
    ap.add_argument("--splits", default="val_seen,val_unseen")
    ap.add_argument(
        "--override", action="append", default=[], metavar="KEY=VALUE", help="a config override"
    )
    args = ap.parse_args(argv)
    from blind_bound import path_prior

    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError, DataError

    try:
        over = [*args.override, f"data.root={args.data_root}"]
        cfg = config_lib.load_config(args.config, over, stage="finetune")
        lo, hi = path_prior(cfg)
        rows = measure(cfg, [s for s in args.splits.split(",") if s], lo, hi)
    except (ConfigError, DataError, FileNotFoundError, ValueError) as e:
        print(f"scripted_reader: {e}", file=sys.stderr)
        return 2
    n = rows[0]["max_len"]
    print(f"paths of {lo}..{hi} edges; cut text: the first {n} word pieces (model.max_text_len)\n")
    print(
        "| split | episodes | paths | reader SR, full text | reader SR, cut text | blind bound SR |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['split']} | {r['episodes']} | {r['paths']} | {_sr(r['full'])} | "
            f"{_sr(r['cut'])} | {_sr(r['blind'])} |"
        )
    print("\n| split | cut instructions | stop clause lost | reader SR on those, cut text |")
    print("|---|---:|---:|---:|")
    for r in rows:
        e = r["episodes"]
        print(
            f"| {r['split']} | {r['n_cut']} ({100 * r['n_cut'] / e:.1f} %) | "
            f"{r['n_lost']} ({100 * r['n_lost'] / e:.1f} %) | {_sr(r['lost_sr'])} |"
        )
    print("\nSR in % ± standard error clustered by path; success: the stop within 3 m (graph")
    print("distance) of the goal, by the project's scorer (benchmarks/scripted_reader.py).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
