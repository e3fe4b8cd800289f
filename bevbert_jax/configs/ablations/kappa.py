"""Paper Table 8, multi-step integration of the metric map: kappa 0 / 1 / 2 on the synthetic world.

Usage::

    python launch/sweep.py --config configs/ablations/kappa.py --command demo \
        --workdir runs/kappa --run
    python launch/collect_ablations.py --runs runs/kappa

kappa = 0 builds the metric map from the current node's panorama only; kappa = k adds the
visited nodes within k hops (``maps.max_kappa_nodes`` = 6 of configs/synthetic.py holds them).
"""

from bevbert_jax.config import overlays as common
from bevbert_jax.configs import synthetic

STAGES = ("pretrain", "finetune")  # `bevbert-jax demo` loads both stages from this file


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **synthetic.WORDS)
    return common.finish(synthetic.ablation_config(v), v)


def sweep(add):
    for kappa in (0, 1, 2):
        add(**{"maps.kappa": kappa})
