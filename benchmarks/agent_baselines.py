"""Navigation scores of the agent beside model-free baselines: SR / SPL / nDTW (and TL, NE).

For each split (default val_seen and val_unseen) and method, the episodes are walked and the
trajectories scored by the project's scorer (:func:`bevbert_jax.evaluation.evaluate.evaluate`,
via :func:`bevbert_jax.navigate.agent.score`, as ``bevbert-jax finetune`` scores its
evaluations and ``bevbert-jax evaluate`` a submission):

- ``agent``: an export's agent (``--export``, a fine-tuning export such as ``W/best``),
  greedy (:func:`bevbert_jax.navigate.agent.run_agent`), as ``bevbert-jax evaluate
  --export`` runs it; or, with ``--random-agent``, the same agent with random parameters
  (a smoke test, and the untrained floor);
- ``random walk``: :func:`bevbert_jax.navigate.baselines.random_walk`, ``--walk-steps`` moves
  (default ``agent.max_steps``), each to a uniformly drawn neighbour;
- ``random node``: :func:`bevbert_jax.navigate.baselines.random_node`, the shortest path to a
  uniformly drawn reachable node.

Each baseline runs over ``--seeds`` seeds (episode ``i`` of seed ``s`` draws from
``default_rng([s, i])``, so an episode's walk does not depend on which others are scored) and
is reported as mean +- std over seeds (sample std; 0 with one seed). The agent is
deterministic: one run. Rates (SR, SPL, nDTW) are in %, TL and NE in metres. REVERIE configs
report RGS / RGSPL instead of nDTW (the baselines ground no object: predObjId -1).

Config: ``--config`` (default: with ``--export`` the export's own config, else
configs/synthetic.py; loaded with stage=finetune), ``--data-root`` (``data.root``; a missing
synthetic world is made there, as ``bevbert-jax finetune`` does), ``--override KEY=VALUE``.

Usage::

    python benchmarks/agent_baselines.py --export W2/best            # the fine-tuned agent
    python benchmarks/agent_baselines.py --random-agent --episodes 40    # no export yet
    python benchmarks/agent_baselines.py --data-root /tmp/world --seeds 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

DEFAULT_CONFIG = str(ROOT / "configs/synthetic.py")
R2R_COLUMNS = ("sr", "spl", "ndtw", "tl", "ne")
REVERIE_COLUMNS = ("sr", "spl", "rgs", "rgspl", "tl", "ne")
NAMES = {"sr": "SR", "spl": "SPL", "ndtw": "nDTW", "rgs": "RGS", "rgspl": "RGSPL"}
NAMES.update(tl="TL", ne="NE")
RATES = ("sr", "spl", "ndtw", "rgs", "rgspl")


def load_config(args):
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.navigate import agent as agent_lib

    over = list(args.override)
    if args.data_root:
        over.append(f"data.root={args.data_root}")
    if args.export:
        return agent_lib.agent_config(args.export, args.config, over)
    return config_lib.load_config(args.config or DEFAULT_CONFIG, over, stage="finetune")


def baseline_predictions(env, eps, method: str, seed: int, walk_steps: int, dataset: str):
    from bevbert_jax.evaluation.submission import Prediction
    from bevbert_jax.navigate import baselines

    out = []
    obj = -1 if dataset == "reverie" else None
    for i, ep in enumerate(eps):
        rng = np.random.default_rng([int(seed), i])
        if method == "random walk":
            traj = baselines.random_walk(env, ep, walk_steps, rng)
        else:
            traj = baselines.random_node(env, ep, rng)
        out.append(Prediction(ep.instr_id, [tuple(s) for s in traj], obj))
    return out


def mean_std(vals: list[float]) -> tuple[float, float]:
    a = np.asarray(vals, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def fmt(k: str, m: float, s: float | None) -> str:
    scale = 100.0 if k in RATES else 1.0
    if s is None:
        return f"{scale * m:.1f}" if k in RATES else f"{m:.2f}"
    return f"{scale * m:.1f} ± {scale * s:.1f}" if k in RATES else f"{m:.2f} ± {s:.2f}"


def run(args) -> list[dict]:
    from bevbert_jax import prepare
    from bevbert_jax.navigate import agent as agent_lib
    from bevbert_jax.navigate.env import NavEnv

    cfg = load_config(args)
    prepare.ensure_world(cfg, say=lambda m: print(f"  {m}", flush=True))
    dataset = agent_lib.scoring_dataset(cfg)
    walk_steps = int(args.walk_steps or cfg.agent.max_steps)
    agent = None
    if args.export:
        policy, params, env = agent_lib.load_agent(cfg, args.export)
        agent = ("agent", policy, params)
    else:
        env = NavEnv.from_config(cfg)
        if args.random_agent:
            import jax

            from bevbert_jax.models import bevbert

            model = bevbert.from_config(cfg)
            params = bevbert.init_params(model, cfg, jax.random.key(int(cfg.seed)))
            agent = ("agent (random params)", agent_lib.make_policy(cfg, model, env), params)
    rows = []
    for split in args.splits.split(","):
        items, eps = agent_lib.load_split(cfg, split)
        if args.episodes:
            items, eps = items[: args.episodes], eps[: args.episodes]
        if not agent_lib.has_paths(items):
            raise SystemExit(f"split {split} has no expert paths to score against")
        print(f"  [{split}] {len(eps)} episodes", flush=True)
        if agent is not None:
            name, policy, params = agent
            t = time.perf_counter()
            got = agent_lib.run_agent(policy, params, env, eps)
            agg = agent_lib.score(cfg, env, items, agent_lib.predictions(got, dataset), split)
            rows.append(dict(split=split, method=name, seeds=1, n=len(eps), mean=agg, std=None))
            print(f"  [{split}] {name}: {time.perf_counter() - t:.1f} s", flush=True)
        for method in ("random walk", "random node"):
            runs = []
            for seed in range(args.seeds):
                preds = baseline_predictions(env, eps, method, seed, walk_steps, dataset)
                runs.append(agent_lib.score(cfg, env, items, preds, split))
            keys = runs[0].keys()
            ms = {k: mean_std([r[k] for r in runs]) for k in keys}
            rows.append(
                dict(
                    split=split,
                    method=method,
                    seeds=args.seeds,
                    n=len(eps),
                    mean={k: v[0] for k, v in ms.items()},
                    std={k: v[1] for k, v in ms.items()},
                )
            )
    rows_cfg = dict(dataset=dataset, walk_steps=walk_steps, root=str(cfg.data.root))
    return rows, rows_cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument("--export", default=None, help="a fine-tuning export folder (W/best)")
    ap.add_argument(
        "--random-agent",
        action="store_true",
        help="without --export: an agent row with random parameters",
    )
    ap.add_argument(
        "--config",
        default=None,
        help="config file[:variant] (default: the export's own, else configs/synthetic.py)",
    )
    ap.add_argument("--data-root", default=None, help="data.root (the world / dataset folder)")
    ap.add_argument(
        "--override", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    ap.add_argument("--splits", default="val_seen,val_unseen")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per baseline")
    ap.add_argument("--episodes", type=int, default=0, help="first N episodes a split (0: all)")
    ap.add_argument(
        "--walk-steps", type=int, default=0, help="random-walk moves (default: agent.max_steps)"
    )
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        raise SystemExit("--seeds must be at least 1")
    rows, info = run(args)
    cols = REVERIE_COLUMNS if info["dataset"] == "reverie" else R2R_COLUMNS
    print()
    print(
        f"data.root={info['root']} (scored as {info['dataset']}); random walk: "
        f"{info['walk_steps']} moves; baselines: mean ± std over seeds"
    )
    print()
    print("| split | method | episodes | seeds | " + " | ".join(NAMES[c] for c in cols) + " |")
    print("|---|---|---|---|" + "---|" * len(cols))
    for r in rows:
        vals = [
            fmt(c, r["mean"][c], None if r["std"] is None else r["std"][c])
            for c in cols
            if c in r["mean"]
        ]
        print(
            f"| {r['split']} | {r['method']} | {r['n']} | {r['seeds']} | " + " | ".join(vals) + " |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(dict(info, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
