"""Where reading starts: SR and the shuffled-text gap against the HSAP samples a pre-training saw.

For every checkpoint a pre-training run kept (``--config.ckpt.max_to_keep=0`` keeps them all),
the checkpoint is run as the agent, zero-shot (greedy, no fine-tuning), on a validation split
twice: with the instructions and with blank ones (``agent.blind``). Beside it, the run's own
validation at that step (``metrics.jsonl``): HSAP fused accuracy with the sample's instruction
and with another path's (``shuffled_text_fused_acc``). The x axis is the HSAP samples seen
(the steps whose drawn task was HSAP, times the batch). Prints a markdown table and writes a
PNG of both curves.

Usage::

    bevbert-jax pretrain --workdir W/pretrain --config.data.root=W/world \\
        --config.schedule.total_steps=6400 --config.eval.every=800 \\
        --config.ckpt.every=800 --config.ckpt.max_to_keep=0
    python benchmarks/learning_curve.py --run W/pretrain --out docs/learning_curve.png
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def hsap_samples(cfg, step: int) -> int:
    """HSAP rows of the first ``step`` steps of a run with ``cfg``'s seed, tasks and batch."""
    from bevbert_jax.pretrain.tasks import task_for_step

    names, ratios = tuple(cfg.tasks.names), tuple(cfg.tasks.ratios)
    n = sum(task_for_step(int(cfg.seed), s, names, ratios) == "hsap" for s in range(step))
    return int(n) * int(cfg.batch_size)


def run_eval(run: Path) -> dict[int, dict[str, float]]:
    out: dict[int, dict[str, float]] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        ev = {k: v for k, v in row.items() if k.startswith("eval/")}
        if ev:
            out.setdefault(int(row["step"]), {}).update(ev)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a pre-training workdir with its checkpoints")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--data-root", help="data.root (default: the run's)")
    ap.add_argument("--config", default=str(ROOT / "configs/synthetic.py") + ":stage=finetune")
    ap.add_argument("--out", help="PNG to write (default: none)")
    ap.add_argument("--steps", help="only these checkpoint steps, e.g. 3200,4800 (default: all)")
    ap.add_argument("--save-rows", help="also write the table's rows to this JSON file")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an agent config override the run was made with, e.g. model.hidden_size=64 "
        "(repeatable)",
    )
    ap.add_argument(
        "--rows",
        nargs="+",
        help="no walking: print and plot the rows of earlier --save-rows files, merged by step",
    )
    args = ap.parse_args(argv)

    from bevbert_jax import checkpoint
    from bevbert_jax import export as export_lib
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.demo import episode_sr
    from bevbert_jax.errors import ConfigError, DataError
    from bevbert_jax.evaluation import stats
    from bevbert_jax.navigate import agent

    run = Path(args.run)
    if args.rows:
        merged = {r["step"]: r for f in args.rows for r in json.loads(Path(f).read_text())}
        show(sorted(merged.values(), key=lambda r: r["step"]), args.split, run, args.out)
        return 0
    try:
        pre = config_lib.from_json_dict(json.loads((run / "config.json").read_text()))
        root = args.data_root or str(pre.data.root)
        ck = checkpoint.Checkpoints(checkpoint.checkpoint_dir(run))
        steps = sorted(ck.all_steps())
        ck.close()
        if args.steps:
            want = {int(x) for x in args.steps.split(",") if x}
            if want - set(steps):
                raise ValueError(f"{run} kept no checkpoint of step {sorted(want - set(steps))}")
            steps = sorted(want)
        evals = run_eval(run)
    except (ConfigError, DataError, OSError, ValueError) as e:
        print(f"learning_curve: {e}", file=sys.stderr)
        return 2
    if not steps:
        print(f"learning_curve: {run} kept no checkpoints", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in steps:
            exp = export_lib.export(run, Path(tmp) / str(step), step=step)
            row = dict(step=step, hsap_samples=hsap_samples(pre, step))
            for blind in (False, True):
                cfg = agent.agent_config(
                    exp, args.config, [f"data.root={root}", *args.set, f"agent.blind={blind}"]
                )
                policy, params, env = agent.load_agent(cfg, exp)
                items, eps = agent.load_split(cfg, args.split)
                got = agent.run_agent(policy, params, env, eps)
                sr = episode_sr(cfg, env, items, got, args.split)
                key = "blind" if blind else "text"
                row[f"sr_{key}"], row[f"sr_{key}_se"] = stats.clustered_mean(
                    list(sr.values()), [stats.path_of(i) for i in sr]
                )
                row[f"per_{key}"] = sr
            row["margin"], row["margin_se"], _ = stats.paired_difference(
                row.pop("per_text"), row.pop("per_blind")
            )
            ev = evals.get(step, {})
            row["fused"] = ev.get(f"eval/{args.split}/hsap/fused_acc", float("nan"))
            row["shuffled"] = ev.get(f"eval/{args.split}/hsap/shuffled_text_fused_acc", np.nan)
            rows.append(row)
            print(f"step {step}: SR {100 * row['sr_text']:.1f}", file=sys.stderr)
    if args.save_rows:
        Path(args.save_rows).write_text(json.dumps(rows, indent=1))
    show(rows, args.split, run, args.out)
    return 0


def show(rows: list[dict], split: str, run: Path, out: str | None) -> None:
    """Prints the table of ``rows`` and writes their PNG to ``out`` (where given)."""
    print(f"{split}, zero-shot greedy agents of {run}'s checkpoints\n")
    print(
        "| step | HSAP samples | SR | SR, blank text | margin (paired) | fused acc | "
        "another path's text | gap |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['step']} | {r['hsap_samples']} | {100 * r['sr_text']:.1f} ± "
            f"{100 * r['sr_text_se']:.1f} | {100 * r['sr_blind']:.1f} ± "
            f"{100 * r['sr_blind_se']:.1f} | {100 * r['margin']:+.1f} ± {100 * r['margin_se']:.1f}"
            f" | {r['fused']:.3f} | {r['shuffled']:.3f} | {r['fused'] - r['shuffled']:+.3f} |"
        )
    if out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        x = [r["hsap_samples"] for r in rows]
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
        for key, label in (("text", "with the instruction"), ("blind", "blank instruction")):
            y = np.array([100 * r[f"sr_{key}"] for r in rows])
            e = np.array([100 * r[f"sr_{key}_se"] for r in rows])
            a.errorbar(x, y, yerr=e, marker="o", capsize=3, label=label)
        a.set(xlabel="HSAP samples seen", ylabel=f"{split} SR (%)", title="zero-shot agent")
        a.legend()
        b.plot(x, [r["fused"] for r in rows], marker="o", label="own instruction")
        b.plot(x, [r["shuffled"] for r in rows], marker="o", label="another path's")
        b.set(xlabel="HSAP samples seen", ylabel="HSAP fused accuracy", title=split)
        b.legend()
        fig.tight_layout()
        fig.savefig(out, dpi=100)
        print(f"\nwrote {out}")


if __name__ == "__main__":
    raise SystemExit(main())
