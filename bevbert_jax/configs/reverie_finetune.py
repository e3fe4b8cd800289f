"""REVERIE online fine-tuning at the paper's size: navigation (HSAP) plus object grounding
(OG) over up to 20 objects per panorama.

Usage: ``--config configs/reverie_finetune.py --config.ckpt.init=PRETRAINED_EXPORT``.
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("reverie",), stages=("finetune",))
    c = common.finetune(common.base_config())
    c.data.dataset = "reverie"
    c.data.root = "data/reverie"
    c.model.obj_feat_dim = 768
    c.model.obj_prob_size = 1000  # the object file's 1000 class-logit columns
    c.model.max_objects = 20
    c.model.max_text_len = 100
    c.batch_size = 16
    c.schedule.total_steps = 40_000
    # Online episodes: at most agent.max_steps = 15 panoramas; the greedy most-new-nodes walk of
    # 15 panoramas sees at most 78 nodes incl. stop from any REVERIE start (train 78, val_seen
    # 71, val_unseen 77; see r2r_finetune.py).
    c.maps.max_nodes = 78
    common.reverie_finetune_tasks(c)
    return common.finish(c, v)
