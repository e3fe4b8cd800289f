"""R2R pre-training at the paper's size: MLM, HSAP and MSI mixed 5:5:1, 21x21 maps of 0.5 m.

Usage: ``--config configs/r2r_pretrain.py:map_scale=11,kappa=2``; ``:sharding=fsdp`` splits the
parameters and AdamW moments over the data axis (``common.PARAM_RULES``), which the full model
needs to fit 8 devices (docs/configs.md, "Sharding").
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("r2r",), stages=("pretrain",))
    c = common.base_config()
    c.data.dataset = "r2r"
    common.clip_views(c)  # CLIP ViT-B/16 views, 512-d, as the authors' R2R
    c.data.root = "data/r2r"
    c.batch_size = 64
    c.optim.lr = 5e-5
    c.schedule.total_steps = 100_000
    c.schedule.warmup_steps = 10_000
    c.maps.kappa = 1
    # Static sizes from the data (tests/test_data_config.py; Matterport connectivity): R2R
    # paths have at most 7 viewpoints (train, val_seen, val_unseen all 7), and a full path's
    # topo map has at most 44 nodes incl. stop (train 44, val_seen 35, val_unseen 36); the
    # most candidates of a walked node is 13 (maps.max_cands stays 16).
    c.maps.max_steps = 7
    c.maps.max_nodes = 44
    return common.finish(c, v)


def sweep(add):
    """The paper's ablations: map scale, cell size, kappa, map variants, proxy tasks."""
    for scale in (11, 21, 31):
        add(**{"maps.map_scale": scale})
    for cell in (0.5, 1.0):
        add(**{"maps.cell_size": cell})
    for kappa in (0, 1, 2):
        add(**{"maps.kappa": kappa})
    # a variant carries the tasks it can run: topo-only has no metric map, hence no MSI
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (5, 5)})
    for variant in ("metric", "hybrid"):
        add(**{"model.map_variant": variant})
    for names, ratios in ((("mlm", "hsap"), (1, 1)), (("mlm", "hsap", "msi"), (5, 5, 1))):
        add(**{"tasks.names": names, "tasks.ratios": ratios})
