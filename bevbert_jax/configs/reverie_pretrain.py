"""REVERIE pre-training at the paper's size: MLM, MRC, HSAP and OG mixed 1:1:1:1 (the
authors' ``mlm.1.mrc.1.sap.1.og.1``), with up to 20 object tokens (768-d ViT features, 1000
MRC classes) per panorama.

Usage: ``--config configs/reverie_pretrain.py:map_scale=11``.
"""

from bevbert_jax.config import overlays as common


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, datasets=("reverie",), stages=("pretrain",))
    c = common.base_config()
    c.data.dataset = "reverie"
    c.data.root = "data/reverie"
    c.model.obj_feat_dim = 768  # = view_feat_dim: objects share the view projection
    c.model.obj_prob_size = 1000
    c.model.max_objects = 20
    c.model.max_text_len = 100  # REVERIE instructions are short (the reference pads to 200)
    c.batch_size = 64
    c.optim.lr = 5e-5
    c.optim.b2 = 0.98
    c.schedule.total_steps = 60_000
    c.schedule.warmup_steps = 10_000
    c.tasks.names = ("mlm", "mrc", "hsap", "og")
    c.tasks.ratios = (1, 1, 1, 1)
    c.maps.kappa = 1
    # Static sizes from the data (tests/test_data_config.py): REVERIE paths have at most 10
    # viewpoints (train 10, val_seen 8, val_unseen 8); a full path's topo map has at most 37
    # nodes incl. stop (train 37, val_seen 35, val_unseen 35); at most 13 candidates.
    c.maps.max_steps = 10
    c.maps.max_nodes = 37
    return common.finish(c, v)


def sweep(add):
    """Proxy-task and map-variant ablations on REVERIE."""
    for names, ratios in (
        (("mlm", "hsap", "og"), (1, 1, 1)),
        (("mlm", "mrc", "hsap", "og"), (1, 1, 1, 1)),
        (("mlm", "mrc", "hsap", "og", "msi"), (1, 1, 1, 1, 1)),
    ):
        add(**{"tasks.names": names, "tasks.ratios": ratios})
    # a variant carries the tasks it can run: MRC and OG read the objects through the metric
    # encoder (models/bevbert.py _forward_objects), so topo-only runs MLM and HSAP
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (1, 1)})
    add(**{"model.map_variant": "hybrid"})
