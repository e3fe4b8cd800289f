"""Overlays that the experiment files in this folder compose.

The defaults, one block per consumer, are in :mod:`bevbert_jax.configs.base`; its
``base_config``, ``FULL``, ``PARAM_RULES``, ``FSDP_*`` and ``ALIASES`` are importable from here
too, for config files that start from them.
"""

from __future__ import annotations

import ml_collections

from bevbert_jax.configs.base import (  # noqa: F401 - re-exported for config files
    ALIASES,
    FSDP_MIN_SIZE,
    FSDP_SPEC,
    FULL,
    PARAM_RULES,
    base_config,
)
from bevbert_jax.errors import ConfigError


def finetune(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The settings every online fine-tuning config shares, in place (the reference's
    ``map_nav_src/scripts/run_*.sh`` and ``agent_base.py``): torch AdamW's defaults at a constant
    lr 1e-5 without warm-up or clipping, feature dropout 0.4, HSAP as the
    task, GASA over the agent's observed graph (online it knows only the edges it saw), and the
    best checkpoint by SR + SPL on val_unseen (REVERIE: SR + RGS, RxR: SR + nDTW; set by their
    files). ``maps.max_steps`` is tied to ``agent.max_steps`` (one panorama per decision)."""
    c.stage = "finetune"
    c.maps.max_steps = c.agent.get_ref("max_steps")
    c.eval.best_metric = "eval/val_unseen/sr+spl"
    c.optim.lr = 1e-5  # the reference: torch AdamW(lr=1e-5) defaults, constant, no clipping
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    c.optim.grad_clip = 0.0
    c.schedule.warmup_steps = 0
    c.schedule.decay = "constant"
    c.model.feat_dropout = 0.4
    c.maps.gasa_distances = "partial"
    c.tasks.names = ("hsap",)
    c.tasks.ratios = (1,)
    return c


# The authors' R2R and RxR view features are CLIP ViT-B/16 image embeddings, 512-d (their
# configs/{r2r,rxr}_model.json: image_feat_size 512; scripts/ft_{r2r,rxr}.bash: ft_dim=512);
# REVERIE's are ImageNet ViT-B/16, 768-d. The grid (patch) features are 768-d in all three.
CLIP_VIEW_FEAT_DIM = 512


def clip_views(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The authors' R2R / RxR view features in place: ``model.view_feat_dim`` (and the data and
    world sizes tied to it) = :data:`CLIP_VIEW_FEAT_DIM`. With it the R2R pre-training model has
    the authors' 238,831,719 parameters (768-d views would add a 256 x 768 slice to the view
    projection ``pano/img_embed/dense/kernel``)."""
    c.model.view_feat_dim = CLIP_VIEW_FEAT_DIM
    return c


def rxr_text(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """RxR's multilingual text side in place: the RxR data root and XLM-R base's vocabulary
    (250,002 sentencepiece tokens), 514 positions starting at padding_idx + 1 = 2, pad id 1,
    and 200-token instructions (see ``rxr_pretrain.py``)."""
    c.data.dataset = "rxr"
    c.data.root = "data/rxr"
    c.model.vocab_size = 250002
    c.model.max_position_embeddings = 514
    c.model.pad_token_id = 1
    c.model.text_position_offset = 2
    c.model.max_text_len = 200  # the reference's max_txt_len / max_instr_len for RxR
    return c


def split_dataset_variant(arg: str | None) -> tuple[str, str]:
    """``(dataset, rest)`` of a ``file.py:dataset=NAME,...`` variant string (``''`` without a
    ``dataset=`` item); the rest goes to ``config_lib.apply_arg``."""
    dataset, rest = split_variant(arg, "dataset")
    return dataset, rest


def apply_sharding(c: ml_collections.ConfigDict, arg: str | None) -> str:
    """Takes a ``sharding=NAME`` item out of a variant string and sets ``mesh.param_rules`` to
    ``PARAM_RULES[NAME]`` (``replicate`` | ``fsdp``); returns the rest of the string.

    Raises:
      ConfigError: an unknown name (the message lists the known ones).
    """
    name, rest = split_variant(arg, "sharding")
    if name:
        if name not in PARAM_RULES:
            raise ConfigError(f"sharding={name}: use one of {', '.join(sorted(PARAM_RULES))}")
        c.mesh.param_rules = PARAM_RULES[name]
    return rest


def split_variant(arg: str | None, name: str) -> tuple[str, str]:
    """``(value, rest)`` of the ``name=VALUE`` item of a variant string (``''`` without it)."""
    value, rest = "", []
    for part in (arg or "").split(","):
        key, eq, v = part.strip().partition("=")
        if key.strip() == name and eq:
            value = v.strip()
        elif part.strip():
            rest.append(part.strip())
    return value, ",".join(rest)


def synthetic_reverie(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """REVERIE on the synthetic world in place (``configs/synthetic.py:dataset=reverie``).

    The world is written in the real formats, so ``data.dataset = 'reverie'`` reads its
    ``REVERIE/REVERIE_{split}.json`` and its object file ``REVERIE/objects.hdf5``
    (:mod:`bevbert_jax.world.objects`): object features of the view size (tied to
    ``model.view_feat_dim``: objects share the view projection, as the authors' 768-d object
    and view features do), class logits over the world's 51 furniture kinds
    (``model.obj_prob_size``), up to 20 objects per panorama (the default world's viewpoints see
    at most 24, the median 13: the smallest are dropped). Tasks MLM, MRC, HSAP and OG 1:1:1:1
    as the authors' REVERIE pre-training.
    """
    from bevbert_jax.world.synthetic.house import KIND_NAMES

    c.data.dataset = "reverie"
    c.model.obj_feat_dim = c.model.get_ref("view_feat_dim")
    c.model.obj_prob_size = len(KIND_NAMES)
    c.tasks.names = ("mlm", "mrc", "hsap", "og")
    c.tasks.ratios = (1, 1, 1, 1)
    return c


def tiny_model(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Shrinks a config to test size in place (hidden 32, one layer per encoder, small maps)."""
    m = c.model
    m.hidden_size = 32
    m.num_heads = 2
    m.intermediate_size = 64
    m.text_layers = 1
    m.pano_layers = 1
    m.topo_layers = 1
    m.metric_layers = 1
    m.max_text_len = 24
    m.view_feat_dim = 16
    m.grid_feat_dim = 16
    m.max_action_steps = 16
    m.dropout = 0.0
    m.attention_dropout = 0.0
    m.max_objects = 3
    m.max_mlm_predictions = 6
    c.maps.map_scale = 7
    c.maps.max_steps = 4
    c.maps.cell_size = 1.0
    c.maps.max_nodes = 12
    c.maps.max_cands = 6
    c.maps.max_kappa_nodes = 3
    c.batch_size = 8
    return c
