"""Test-size config: the synthetic world at hidden 32, one layer per encoder, 7x7 maps.

Usage: ``--config configs/tiny.py`` (variants: ``configs/tiny.py:kappa=2,map_scale=5``;
``configs/tiny.py:dataset=reverie``: the synthetic world's REVERIE objects, 3 per panorama;
``stage=finetune``, ``sharding=fsdp``, ``world=test`` as in every file, see
:func:`bevbert_jax.config.overlays.parse_variant`).
"""

from bevbert_jax.config import overlays as common

STAGES = ("pretrain", "finetune")  # see configs/synthetic.py
WORDS = dict(datasets=("synthetic", "reverie"), stages=STAGES, worlds=tuple(common.WORLDS))


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **WORDS)
    c = common.tiny_model(common.base_config())
    c.data.dataset = "synthetic"
    c.schedule.total_steps = 20
    c.schedule.warmup_steps = 2
    c.optim.lr = 1e-3
    c.ckpt.every = 10
    c.log.every = 5
    c.eval.every = 10
    if v.dataset == "reverie":
        common.synthetic_reverie(c)
    c.data.make_world = True  # the built-in world: made where absent
    if v.stage == "finetune":  # online fine-tuning at test size
        common.synthetic_finetune(c)
        _finetune_sizes(c)
    return common.finish(c, v)


def _finetune_sizes(c):
    """The test-size numbers of online fine-tuning (a few updates of a few episodes)."""
    c.agent.max_steps = 6
    c.optim.lr = 1e-3
    c.batch_size = 4
    c.schedule.total_steps = 4
    c.ckpt.every = 2
    c.log.every = 1
    c.eval.every = 2
    c.agent.eval_episodes = 8
