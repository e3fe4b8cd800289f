"""Test-size config: the synthetic world at hidden 32, one layer per encoder, 7x7 maps.

Usage: ``--config configs/tiny.py`` (variants: ``configs/tiny.py:kappa=2,map_scale=5``;
``configs/tiny.py:dataset=reverie``: the synthetic world's REVERIE objects, 3 per panorama).
"""

from bevbert_jax import config_lib
from bevbert_jax.configs import common
from bevbert_jax.errors import ConfigError


def get_config(arg=None):
    dataset, arg = common.split_dataset_variant(arg)
    stage, arg = common.split_variant(arg, "stage")
    c = common.tiny_model(common.base_config())
    arg = common.apply_sharding(c, arg)  # sharding=fsdp: mesh.param_rules preset
    c.data.dataset = "synthetic"
    c.schedule.total_steps = 20
    c.schedule.warmup_steps = 2
    c.optim.lr = 1e-3
    c.ckpt.every = 10
    c.log.every = 5
    c.eval.every = 10
    if dataset == "reverie":
        common.synthetic_reverie(c)
    elif dataset not in ("", "synthetic"):
        raise ConfigError(
            f"configs/tiny.py:dataset={dataset}: use dataset=reverie (or leave it out)"
        )
    c.data.make_world = True  # the built-in world: made where absent
    if stage == "finetune":  # online fine-tuning at test size
        common.finetune(c)
        c.agent.max_steps = 6
        c.maps.max_nodes = int(c.world.max_viewpoints) + 1
        c.optim.lr = 1e-3
        c.model.feat_dropout = 0.0
        c.batch_size = 4
        c.schedule.total_steps = 4
        c.ckpt.every = 2
        c.log.every = 1
        c.eval.every = 2
        c.agent.eval_episodes = 8
        if c.data.dataset == "reverie":
            c.tasks.names = ("hsap", "og")
            c.tasks.ratios = (1, 1)
            c.eval.best_metric = "eval/val_unseen/sr+rgs"
    elif stage not in ("", "pretrain"):
        raise ConfigError(f"configs/tiny.py:stage={stage}: use pretrain or finetune")
    return config_lib.apply_arg(c, arg, common.ALIASES)


STAGES = ("pretrain", "finetune")  # see configs/synthetic.py
