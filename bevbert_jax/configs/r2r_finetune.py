"""R2R online fine-tuning at the paper's size (teacher + student forcing, batch 16).

Usage: ``--config configs/r2r_finetune.py --config.ckpt.init=PRETRAINED_EXPORT``.
"""

from bevbert_jax import config_lib
from bevbert_jax.configs import common


def get_config(arg=None):
    c = common.base_config()
    c.data.dataset = "r2r"
    c.data.root = "data/r2r"
    c.batch_size = 16
    c.optim.lr = 1e-5
    c.schedule.total_steps = 40_000
    c.schedule.warmup_steps = 0
    c.tasks.names = ("hsap",)
    c.tasks.ratios = (1,)
    c.maps.gasa_distances = "partial"  # online, the agent knows only the edges it observed
    return config_lib.apply_arg(c, arg, common.ALIASES)
