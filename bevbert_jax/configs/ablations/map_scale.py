"""Paper Table 7, scale and cell size of the metric map on the synthetic world.

Usage::

    python launch/sweep.py --config configs/ablations/map_scale.py --command demo \
        --workdir runs/map_scale --run
    python launch/collect_ablations.py --runs runs/map_scale

The paper sweeps 11 x 11 cells of 0.5 m and 1.0 m, and 21 and 31 cells of 0.5 m (its default
21 x 21 at 0.5 m). The synthetic world's rooms are 2.6-5 m across and its edges at most 4 m
(configs/synthetic.py's default is 11 x 11 at 0.5 m, 5.5 m a side), so the grid is scaled down:
7 / 11 / 15 cells of 0.5 m (3.5 / 5.5 / 7.5 m) and 11 cells of 1.0 m (11 m, the paper's row 2).
Scales are odd so that the agent sits at the centre cell (config_checks refuses even ones).
"""

from bevbert_jax.config import overlays as common
from bevbert_jax.configs import synthetic

STAGES = ("pretrain", "finetune")  # `bevbert-jax demo` loads both stages from this file


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **synthetic.WORDS)
    return common.finish(synthetic.ablation_config(v), v)


def sweep(add):
    for scale in (7, 11, 15):
        add(**{"maps.map_scale": scale, "maps.cell_size": 0.5})
    add(**{"maps.map_scale": 11, "maps.cell_size": 1.0})
