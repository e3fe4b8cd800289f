"""R2R online fine-tuning at the paper's size (teacher + student forcing, batch 16).

Usage: ``--config configs/r2r_finetune.py --config.ckpt.init=PRETRAINED_EXPORT``.
"""

from bevbert_jax import config_lib
from bevbert_jax.configs import common


def get_config(arg=None):
    c = common.finetune(common.base_config())
    c.data.dataset = "r2r"
    c.data.root = "data/r2r"
    c.batch_size = 16
    c.schedule.total_steps = 40_000
    return config_lib.apply_arg(c, arg, common.ALIASES)
