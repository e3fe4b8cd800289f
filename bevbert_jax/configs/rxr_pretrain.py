"""RxR pre-training at the paper's size: MLM, HSAP and MSI mixed 5:5:1 on a multilingual
(XLM-R base) text encoder, 21x21 maps of 0.5 m.

Text: XLM-R's 250,002-token sentencepiece vocabulary (``data.vocab`` = the user's
``sentencepiece.bpe.model``), 514 positions, pad id 1. The text encoder is initialised from
Hugging Face XLM-R weights (``bevbert_jax.convert``, source ``xlmr``); XLM-R's positions start
at padding_idx + 1 = 2, hence ``text_position_offset=2`` (the authors used 0: set
``--config.model.text_position_offset=0`` to load their official RxR checkpoints).

Usage: ``--config configs/rxr_pretrain.py:map_scale=11,kappa=2``.
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("rxr",), stages=("pretrain",))
    c = common.base_config()
    common.rxr_text(c)
    common.clip_views(c)  # CLIP ViT-B/16 views, 512-d, as the authors' RxR
    c.model.max_mlm_predictions = 40
    # Not measured (no RxR annotations under ../shared/data); build-maps reports the longest
    # path and the most nodes it sees and refuses data that does not fit.
    c.maps.max_steps = 21  # the reference truncates pre-training paths to 20 steps + the end
    c.maps.max_nodes = 100  # long RxR paths see many ghost nodes
    c.batch_size = 64
    c.optim.lr = 5e-5
    c.optim.b2 = 0.98  # the reference's betas (0.9, 0.98)
    c.schedule.total_steps = 200_000
    c.schedule.warmup_steps = 10_000
    c.tasks.names = ("mlm", "hsap", "msi")
    c.tasks.ratios = (5, 5, 1)
    c.maps.kappa = 1
    return common.finish(c, v)


def sweep(add):
    """Map scale, kappa and map-variant ablations (paper Tables 5-6) on RxR."""
    for scale in (11, 21, 31):
        add(**{"maps.map_scale": scale})
    for kappa in (0, 1, 2):
        add(**{"maps.kappa": kappa})
    # a variant carries the tasks it can run: topo-only has no metric map, hence no MSI
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (5, 5)})
    for variant in ("metric", "hybrid"):
        add(**{"model.map_variant": variant})
