"""The best SR an instruction-blind agent can reach on the synthetic world's splits.

An agent that ignores the instruction can still know the house's graph and how the world
draws its paths: uniformly from the shortest paths of ``world.path_min_edges..path_max_edges``
edges, so from a given start every such end is equally likely. The best it can do is stop at
the node within 3 m of the most of those ends
(:func:`bevbert_jax.navigate.baselines.best_blind_stop`). Over a split this gives:

- ``blind bound SR``: the share of episodes whose real goal is within 3 m of that node (the
  number to set beside the agents' SR: the instruction-blind agent cannot expect more);
- ``expected``: the same bound as the mean success probability under the prior;
- ``all pairs``: the bound's expected SR over every (start, goal) pair the prior allows in
  the split's houses, free of which paths were drawn
  (:func:`bevbert_jax.navigate.baselines.blind_bound_all_pairs`);
- ``random node SR``: the share of a house's nodes within 3 m of the goal, averaged over the
  episodes (what a stop at a uniformly drawn node expects; the demo's 'shortest path to a
  random node' draws among the other reachable nodes).

Usage::

    python benchmarks/blind_bound.py --data-root workdirs/demo/world
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def path_prior(cfg) -> tuple[int, int]:
    """(min, max) edges of the world's paths: from the world's own ``world.json`` (the settings
    it was made with), else from the config's ``world`` group."""
    import json

    made = Path(str(cfg.data.root)) / "world.json"
    try:
        w = json.loads(made.read_text()).get("config", {}) if made.is_file() else {}
    except (ValueError, AttributeError):
        raise ValueError(
            f"{made} is not a world.json of make-world; make the world again"
        ) from None
    lo = w.get("path_min_edges", cfg.world.path_min_edges)
    return int(lo), int(w.get("path_max_edges", cfg.world.path_max_edges))


def bound(cfg, splits, lo: int, hi: int) -> list[dict]:
    """One row a split: the blind bound for paths of ``lo``..``hi`` edges (see the module doc)."""
    from bevbert_jax.evaluation.metrics import ERROR_MARGIN as R
    from bevbert_jax.navigate import agent, baselines
    from bevbert_jax.navigate.env import NavEnv

    env = NavEnv.from_config(cfg)
    rows = []
    for split in splits:
        _, eps = agent.load_split(cfg, split)
        hit, expect, near = [], [], []
        for ep in eps:
            g = env.graph(ep.scan)
            goal = g.node(ep.goal)
            v, p = baselines.best_blind_stop(g, g.node(ep.start), lo, hi)
            hit.append(g.distances[v, goal] < R)
            expect.append(p)
            near.append(float((g.distances[:, goal] < R).mean()))
        hits = pairs = 0.0
        for scan in sorted({ep.scan for ep in eps}):
            p, n = baselines.blind_bound_all_pairs(env.graph(scan), lo, hi)
            hits, pairs = hits + p * n, pairs + n
        rows.append(
            dict(
                split=split,
                episodes=len(eps),
                all_pairs=100 * hits / max(pairs, 1),
                bound=100 * float(np.mean(hit)),
                expected=100 * float(np.mean(expect)),
                random_node=100 * float(np.mean(near)),
            )
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True, help="the synthetic world (W/world of a demo)")
    ap.add_argument("--config", default=str(ROOT / "configs/synthetic.py"))
    ap.add_argument("--splits", default="val_seen,val_unseen")
    args = ap.parse_args(argv)
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError, DataError

    try:
        cfg = config_lib.load_config(args.config, [f"data.root={args.data_root}"], stage="finetune")
        lo, hi = path_prior(cfg)
        rows = bound(cfg, [s for s in args.splits.split(",") if s], lo, hi)
    except (ConfigError, DataError, FileNotFoundError, ValueError) as e:
        print(f"blind_bound: {e}", file=sys.stderr)
        return 2
    print(f"paths of {lo}..{hi} edges\n")
    print("| split | episodes | blind bound SR | expected | all pairs | random node SR |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['split']} | {r['episodes']} | {r['bound']:.1f} | {r['expected']:.1f} | "
            f"{r['all_pairs']:.1f} | {r['random_node']:.1f} |"
        )
    print("\nSR in %: the best stop of an agent that knows the graph and the path prior, not the")
    print("instruction (benchmarks/blind_bound.py).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
