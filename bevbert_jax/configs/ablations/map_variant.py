"""Paper Table 5, map variants: topo-only / metric-only / hybrid maps on the synthetic world.

Usage::

    python launch/sweep.py --config configs/ablations/map_variant.py --command demo \
        --workdir runs/map_variant --run
    python launch/collect_ablations.py --runs runs/map_variant

A variant pre-trains the tasks its maps can run: topo-only has no metric map, hence no MSI
(MLM + HSAP at 5:5); metric-only and hybrid pre-train MLM + HSAP + MSI (5:5:1). The paper's
depth rows (sensing / estimated) have no counterpart: the metric maps project the synthetic
world's rendered depth. The hybrid and topo-only agents side by side (paper Fig. 5)::

    python benchmarks/spatial_reasoning.py --runs runs/map_variant/map_variant=hybrid \
        runs/map_variant/map_variant=topo_names=mlm,hsap_ratios=5,5
"""

from bevbert_jax.config import overlays as common
from bevbert_jax.configs import synthetic

STAGES = ("pretrain", "finetune")  # `bevbert-jax demo` loads both stages from this file


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **synthetic.WORDS)
    return common.finish(synthetic.ablation_config(v), v)


def sweep(add):
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (5, 5)})
    add(**{"model.map_variant": "metric"})
    add(**{"model.map_variant": "hybrid"})
