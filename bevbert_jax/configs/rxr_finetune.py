"""RxR online fine-tuning at the paper's size (XLM-R text encoder, up to 20 actions, nDTW
expert; the authors' batch is 2 per GPU on 4 GPUs).

Usage: ``--config configs/rxr_finetune.py --config.ckpt.init=PRETRAINED_EXPORT``. See
``rxr_pretrain.py`` for the text-encoder settings (vocabulary, positions, padding).
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("rxr",), stages=("finetune",))
    c = common.finetune(common.base_config())
    common.rxr_text(c)
    common.clip_views(c)  # CLIP ViT-B/16 views, 512-d, as the authors' RxR
    # Not measured (no RxR data under ../shared/data).
    c.agent.max_steps = 20  # max_action_len 20 (maps.max_steps follows: one panorama each)
    c.agent.expert = "fidelity"  # nDTW-oriented pseudo labels
    c.agent.teacher_weight = 0.8
    c.eval.best_metric = "eval/val_unseen/sr+ndtw"
    c.maps.max_nodes = 100
    c.batch_size = 8
    c.schedule.total_steps = 100_000
    return common.finish(c, v)
