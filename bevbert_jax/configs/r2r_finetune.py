"""R2R online fine-tuning at the paper's size (teacher + student forcing, batch 16).

Usage: ``--config configs/r2r_finetune.py --config.ckpt.init=PRETRAINED_EXPORT``.
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("r2r",), stages=("finetune",))
    c = common.finetune(common.base_config())
    c.data.dataset = "r2r"
    common.clip_views(c)  # CLIP ViT-B/16 views, 512-d, as the authors' R2R
    c.data.root = "data/r2r"
    c.batch_size = 16
    c.schedule.total_steps = 40_000
    # Online episodes: one panorama per decision, at most agent.max_steps = 15 (the reference's
    # max_action_len). N: a greedy walk that always visits the ghost adding the most new nodes
    # sees at most 80 nodes incl. stop in 15 panoramas from any R2R start (train 80, val_seen
    # 71, val_unseen 79) -- a lower bound on the worst case; a walk that needs more raises
    # naming maps.max_nodes.
    c.maps.max_nodes = 80
    return common.finish(c, v)
