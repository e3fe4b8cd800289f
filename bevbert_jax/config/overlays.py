"""Overlays and the variant grammar that the experiment files in this folder compose.

The defaults, one block per consumer, are in :mod:`bevbert_jax.config.defaults`; its
``base_config``, ``FULL``, ``PARAM_RULES``, ``FSDP_*`` and ``ALIASES`` are importable from here
too, for config files that start from them. An overlay changes a config in place and returns it
(``finetune``, ``clip_views``, ``rxr_text``, ``synthetic_reverie``, ``synthetic_finetune``,
``reverie_finetune_tasks``, ``tiny_model``).

Every ``get_config(arg)`` reads its ``file.py:word=value,...`` variant with
:func:`parse_variant` and ends with :func:`finish`, so the shared words mean the same in every
file: ``dataset=`` and ``stage=`` (the values the file serves), ``sharding=replicate|fsdp``
(``mesh.param_rules``), ``world=test`` (the test-size synthetic world, :data:`TEST_WORLD`, in
the files on the synthetic world). Any other item is an override (``key=value``, or a short
name of ``ALIASES``: ``kappa=2``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import ml_collections

from bevbert_jax.config import load as config_lib
from bevbert_jax.config.defaults import (  # noqa: F401 - re-exported for config files
    ALIASES,
    FSDP_MIN_SIZE,
    FSDP_SPEC,
    FULL,
    PARAM_RULES,
    base_config,
)
from bevbert_jax.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"  # the experiment files

# A two-house synthetic world (plus one val_seen and one val_unseen house) and the map sizes
# that fit it, as overrides: ``world=test`` applies them last (after the file's own settings);
# tests and benchmarks that make a real world and its maps in seconds use it.
TEST_WORLD = (
    "world.train_houses=2",
    "world.val_seen_houses=1",
    "world.val_unseen_houses=1",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=4",
    "world.val_paths_per_house=2",
    "world.reverie_paths_per_house=1",
    "world.reverie_val_paths_per_house=1",
    "world.instructions_per_path=2",
    "world.val_instructions_per_path=2",
    "model.grid_feat_dim=16",
    "model.view_feat_dim=8",
    "maps.max_cands=16",
    "maps.max_nodes=48",
    "maps.max_steps=8",
    "maps.map_scale=7",
    "maps.cell_size=1.0",
)
WORLDS = {"test": TEST_WORLD}

# the words parse_variant takes out of a variant string; the rest are overrides
VARIANT_WORDS = ("dataset", "stage", "sharding", "world")


@dataclasses.dataclass(frozen=True)
class Variant:
    """A parsed ``file.py:...`` variant: the shared words (the file's default where absent:
    its first dataset and stage, ``''`` for sharding and world) and the overrides left."""

    file: str
    dataset: str
    stage: str
    sharding: str
    world: str
    rest: str


def _label(file: str | Path) -> str:
    """``configs/NAME.py`` for a packaged file (as users type it), else the path given."""
    p = Path(file).resolve()
    if p.is_relative_to(CONFIG_DIR):
        return f"configs/{p.relative_to(CONFIG_DIR).as_posix()}"
    return str(file)


def _split_words(arg: str | None, label: str) -> tuple[dict[str, str], str]:
    """The variant words of ``arg`` (the last of a word given twice) and the rest."""
    words, rest = {}, []
    for part in (arg or "").split(","):
        key, eq, value = (x.strip() for x in part.partition("="))
        if key in VARIANT_WORDS:
            if not eq or not value:
                raise ConfigError(f"{label}:{key} needs a value: {key}=VALUE")
            words[key] = value
        elif part.strip():
            rest.append(part.strip())
    return words, ",".join(rest)


def parse_variant(
    arg: str | None,
    file: str | Path,
    *,
    datasets: Sequence[str],
    stages: Sequence[str],
    worlds: Sequence[str] = (),
) -> Variant:
    """Reads the shared words of a ``file.py:word=value,...`` variant string.

    Args:
      arg: the variant string (``None``: none).
      file: the config file (its ``__file__``), named in messages.
      datasets: the ``dataset=`` values the file serves, its default first.
      stages: the ``stage=`` values the file serves, its default first.
      worlds: the ``world=`` presets that apply (:data:`WORLDS`; the synthetic-world files).

    Raises:
      ConfigError: a word or value that does not apply to this file; the message names the
        file, the word and the values it takes.
    """
    label = _label(file)
    words, rest = _split_words(arg, label)
    allowed = {
        "dataset": tuple(datasets),
        "stage": tuple(stages),
        "sharding": tuple(PARAM_RULES),
        "world": tuple(worlds),
    }
    for word, value in words.items():
        if value in allowed[word]:
            continue
        if not allowed[word]:
            raise ConfigError(f"{label}:{word}={value}: {label} takes no {word}= word")
        raise ConfigError(
            f"{label}:{word}={value}: {label} takes {word}={' | '.join(allowed[word])}"
            f"{' (or leave it out)' if len(allowed[word]) > 1 else ''}"
        )
    return Variant(
        file=label,
        dataset=words.get("dataset", datasets[0]),
        stage=words.get("stage", stages[0]),
        sharding=words.get("sharding", ""),
        world=words.get("world", ""),
        rest=rest,
    )


def finish(c: ml_collections.ConfigDict, v: Variant) -> ml_collections.ConfigDict:
    """Applies a variant's sharding preset, its world preset and then its overrides (short
    names of ``ALIASES`` allowed) to the config a file built; every ``get_config`` ends here."""
    if v.sharding:
        c.mesh.param_rules = PARAM_RULES[v.sharding]
    for item in WORLDS[v.world] if v.world else ():
        key, _, text = item.partition("=")
        config_lib.apply_override(c, key, text)
    return config_lib.apply_arg(c, v.rest, ALIASES)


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
    # start-up time: the world package pulls in its generator, which a config load never needs
    from bevbert_jax.synthetic.house import KIND_NAMES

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


def reverie_finetune_tasks(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """REVERIE fine-tuning's tasks in place: navigation (HSAP) and object grounding (OG) 1:1,
    the best checkpoint by SR + RGS on val_unseen."""
    c.tasks.names = ("hsap", "og")
    c.tasks.ratios = (1, 1)
    c.eval.best_metric = "eval/val_unseen/sr+rgs"
    return c


def synthetic_finetune(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Online fine-tuning on the synthetic world in place (``stage=finetune`` of
    ``synthetic.py`` and ``tiny.py``, which then set their own sizes): the reference's settings
    (:func:`finetune`), a topo map that holds every viewpoint of a house
    (``world.max_viewpoints`` + stop: no walk overflows it), no feature dropout (the model was
    pre-trained without dropout) and, on ``dataset=reverie``, REVERIE's tasks."""
    finetune(c)
    c.maps.max_nodes = int(c.world.max_viewpoints) + 1
    c.model.feat_dropout = 0.0  # 0.4 helps the agent little (docs/configs.md, "feature dropout")
    if c.data.dataset == "reverie":
        reverie_finetune_tasks(c)
    return c
