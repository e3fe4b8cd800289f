"""Scoring speed: the full R2R val_unseen split (2,349 trajectories), every metric, one core.

    python benchmarks/bench_eval.py [--data ../shared/data] [--repeats 3] [--walk-steps 15]

Cases: the expert paths, and random walks from each start (uniform 1..walk-steps moves, no
immediate backtracking where avoidable; a second set at 3x the length stresses DTW). Columns:
the cold cost of loading the 11 graphs with their all-pairs distances, then the best of
``--repeats`` calls of ``evaluate`` on raw submission entries (parsing, checks, metrics).
Target: under 5 s per call.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bevbert_jax.evaluation.evaluate import evaluate, load_references  # noqa: E402
from bevbert_jax.world import scenes  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def random_walk(g, start: str, steps: int, rng: np.random.Generator) -> list[str]:
    path = [start]
    for _ in range(steps):
        nb = g.neighbors(path[-1])
        if not nb:
            break
        if len(path) > 1 and len(nb) > 1:
            nb = [v for v in nb if v != path[-2]]
        path.append(nb[int(rng.integers(len(nb)))])
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / ".." / "shared" / "data"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--walk-steps", type=int, default=15)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    data = Path(args.data)
    refs = load_references(data / "R2R" / "R2R_val_unseen.json", "r2r")

    t = time.perf_counter()
    cat = scenes.Scenes(data / "matterport" / "connectivity")
    for s in sorted({r.scan for r in refs}):
        cat[s].distances  # noqa: B018 - loads JSON and runs APSP
    t_load = time.perf_counter() - t

    rng = np.random.default_rng(0)
    cases = {"expert paths": [list(r.path) for r in refs]}
    for mult in (1, 3):
        n = args.walk_steps * mult
        cases[f"random walks 1..{n}"] = [
            random_walk(cat[r.scan], r.path[0], int(rng.integers(1, n + 1)), rng) for r in refs
        ]

    rows = []
    for name, paths in cases.items():
        preds = [
            {"instr_id": r.instr_id, "trajectory": [[v, 0.0, 0.0] for v in p]}
            for r, p in zip(refs, paths)
        ]
        best = float("inf")
        for _ in range(args.repeats):
            t = time.perf_counter()
            agg, items = evaluate(preds, refs, cat)
            best = min(best, time.perf_counter() - t)
        steps = np.mean([len(p) for p in paths])
        rows.append((name, len(items), steps, t_load, best, agg))

    print(
        f"R2R val_unseen scoring, one core ({len(refs)} trajectories, {len(cases)} cases); "
        f"target < 5 s per evaluate() call"
    )
    head = (
        f"{'case':<22} {'items':>5} {'mean len':>8} {'load s':>7} {'score s':>8} "
        f"{'items/s':>8} {'SR':>6} {'SPL':>6} {'nDTW':>6} {'CLS':>6}"
    )
    print(head)
    print("-" * len(head))
    for name, n, steps, tl, best, agg in rows:
        print(
            f"{name:<22} {n:>5} {steps:>8.1f} {tl:>7.2f} {best:>8.3f} {n / best:>8.0f} "
            f"{agg['sr']:>6.3f} {agg['spl']:>6.3f} {agg['ndtw']:>6.3f} {agg['cls']:>6.3f}"
        )


if __name__ == "__main__":
    main()
