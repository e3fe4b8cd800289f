"""The built-in synthetic world: a small model that visibly learns on a 2-core CPU.

Usage: ``--config configs/synthetic.py`` or ``configs/synthetic.py:kappa=2,map_scale=11``;
``configs/synthetic.py:dataset=reverie`` pre-trains on the world's REVERIE instructions and
objects with MLM, MRC, HSAP and OG (:func:`bevbert_jax.configs.common.synthetic_reverie`).
The measurements behind the numbers below are in docs/configs.md.
"""

from bevbert_jax import config_lib
from bevbert_jax.configs import common
from bevbert_jax.errors import ConfigError


def get_config(arg=None):
    dataset, arg = common.split_dataset_variant(arg)
    stage, arg = common.split_variant(arg, "stage")
    c = common.base_config()
    m = c.model
    m.hidden_size = 128
    m.num_heads = 4
    m.intermediate_size = 256
    m.text_layers = 2
    m.pano_layers = 1
    m.topo_layers = 2
    m.metric_layers = 2
    # cuts the ends of about a quarter of the world's instructions (build-maps says so), and
    # longer texts measured no better and slower (docs/configs.md, "max_text_len")
    m.max_text_len = 48
    m.view_feat_dim = 64
    m.grid_feat_dim = 64
    m.max_action_steps = 32
    c.maps.map_scale = 11
    c.maps.cell_size = 0.5
    # Static sizes from the data: world.path_max_edges = 7 gives paths of at most 8 viewpoints
    # (T); the default world (seed 0, 30 houses) measures at most 31 topo nodes incl. stop on a
    # full path (R2R train 31, val_seen 28, val_unseen 30; REVERIE 30 / 25 / 29) and 11
    # candidates of a node. build-maps refuses a world that does not fit, naming the key.
    c.maps.max_steps = 8
    c.maps.max_nodes = 32
    c.maps.max_cands = 12
    c.maps.max_kappa_nodes = 6
    c.data.dataset = "synthetic"
    c.data.root = "workdirs/world"
    c.batch_size = 16
    # lr 1e-3 and no dropout: this small model, trained from scratch on a small world, then
    # reads the instruction more (docs/configs.md, "lr and dropout")
    m.dropout = 0.0
    m.attention_dropout = 0.0
    c.optim.lr = 1e-3
    # the demo's time budget on a 2-core CPU (docs/configs.md, "schedule")
    c.schedule.total_steps = 1600
    c.schedule.warmup_steps = 100
    c.ckpt.every = 500
    c.log.every = 50
    c.eval.every = 500
    if dataset == "reverie":
        common.synthetic_reverie(c)
        c.model.max_objects = 20
    elif dataset not in ("", "synthetic"):
        raise ConfigError(
            f"configs/synthetic.py:dataset={dataset}: use "
            "dataset=reverie (or leave it out: R2R-style)"
        )
    c.data.make_world = True  # the built-in world: made where absent
    if stage == "finetune":
        synthetic_finetune(c)
    elif stage not in ("", "pretrain"):
        raise ConfigError(f"configs/synthetic.py:stage={stage}: use pretrain or finetune")
    return config_lib.apply_arg(c, arg, common.ALIASES)


# `bevbert-jax finetune` asks for stage=finetune, `pretrain` for stage=pretrain
STAGES = ("pretrain", "finetune")


def ablation_config(arg=None):
    """An ablation grid's base (configs/ablations/*.py): this config, whose demo fine-tunes the
    main agent only (no baseline agents)."""
    c = get_config(arg)
    c.demo.baseline_agents = False
    return c


def synthetic_finetune(c):
    """Online fine-tuning on the synthetic world (``bevbert-jax finetune`` loads this file with
    ``stage=finetune``): the reference's fine-tuning settings (:func:`common.finetune`) at the
    world's scale. Paths have 4..8 viewpoints, so 12 decisions leave room to explore; the topo
    map can hold every viewpoint of a house (``world.max_viewpoints`` + stop), so no walk
    overflows it."""
    common.finetune(c)
    c.agent.max_steps = 12
    c.maps.max_nodes = int(c.world.max_viewpoints) + 1
    # the reference's 1e-5 barely moves the small model in this many updates; this small
    # model barely tells the goal from the instruction yet: at the reference's teacher weight
    # 0.2 it learnt to stop stopping (docs/configs.md, "teacher weight")
    c.optim.lr = 5e-5
    c.agent.teacher_weight = 1.0
    # pre-trained without dropout; 0.4 helps the agent little (docs/configs.md, "feature dropout")
    c.model.feat_dropout = 0.0
    c.batch_size = 8  # a 2-core CPU budget (docs/configs.md, "fine-tuning schedule")
    c.schedule.total_steps = 40
    c.ckpt.every = 20
    c.log.every = 10
    c.eval.every = 20
    if c.data.dataset == "reverie":
        c.tasks.names = ("hsap", "og")
        c.tasks.ratios = (1, 1)
        c.eval.best_metric = "eval/val_unseen/sr+rgs"


def sweep(add):
    """Map-scale and kappa ablations (paper Tables 5-6) on the synthetic world."""
    for kappa in (0, 1, 2):
        add(**{"maps.kappa": kappa})
    for scale in (7, 11, 15):
        add(**{"maps.map_scale": scale})
    # a variant carries the tasks it can run: topo-only has no metric map, hence no MSI
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (5, 5)})
    add(**{"model.map_variant": "metric"})
