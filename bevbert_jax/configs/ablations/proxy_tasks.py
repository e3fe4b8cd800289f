"""Paper Table 6, pre-training proxy tasks: none / MLM / MLM + HSAP / MLM + HSAP + MSI.

Usage::

    python launch/sweep.py --config configs/ablations/proxy_tasks.py --command demo \
        --workdir runs/proxy_tasks --run
    python launch/collect_ablations.py --runs runs/proxy_tasks

``tasks.*`` reach the demo's pre-training only (the agent always fine-tunes on its navigation
task). The "none" row is the same agent fine-tuned without pre-training: the MLM + HSAP + MSI run
turns the demo's baseline agents back on (``demo.baseline_agents=True``), so its results.json
holds it as 'same agent, no pre-training' (and an instruction-blind agent), and
collect_ablations.py reads it from there as the row "none".

Every row keeps its best pre-training checkpoint by val_unseen MLM accuracy (the only task all
rows train; configs/synthetic.py's own choice, HSAP fused accuracy, does not exist for the MLM
row), so the fine-tuned agents start from checkpoints picked the same way.
"""

from bevbert_jax.config import overlays as common
from bevbert_jax.configs import synthetic

STAGES = ("pretrain", "finetune")  # `bevbert-jax demo` loads both stages from this file


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **synthetic.WORDS)
    c = synthetic.ablation_config(v)
    if v.stage == "pretrain":
        c.eval.best_metric = "eval/val_unseen/mlm/acc"
    return common.finish(c, v)


def sweep(add):
    add(**{"tasks.names": ("mlm",), "tasks.ratios": (1,)})
    add(**{"tasks.names": ("mlm", "hsap"), "tasks.ratios": (5, 5)})
    add(
        **{
            "tasks.names": ("mlm", "hsap", "msi"),
            "tasks.ratios": (5, 5, 1),
            "demo.baseline_agents": True,
        }
    )
