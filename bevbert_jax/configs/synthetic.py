"""The built-in synthetic world: a small model that visibly learns on a 2-core CPU.

Usage: ``--config configs/synthetic.py`` or ``configs/synthetic.py:kappa=2,map_scale=11``;
``configs/synthetic.py:dataset=reverie`` pre-trains on the world's REVERIE instructions and
objects with MLM, MRC, HSAP and OG (:func:`bevbert_jax.config.overlays.synthetic_reverie`);
``stage=finetune`` is the online fine-tuning (``bevbert-jax finetune`` asks for it itself);
``world=test`` the two-house test world (:data:`bevbert_jax.config.overlays.TEST_WORLD`).
The measurements behind the numbers below are in docs/configs.md.
"""

from bevbert_jax.config import overlays as common

# `bevbert-jax finetune` asks for stage=finetune, `pretrain` for stage=pretrain
STAGES = ("pretrain", "finetune")
# the variant words this file (and the ablations built on it) takes; see common.parse_variant
WORDS = dict(datasets=("synthetic", "reverie"), stages=STAGES, worlds=tuple(common.WORLDS))


def get_config(arg=None):
    v = common.parse_variant(arg, __file__, **WORDS)
    return common.finish(build(v), v)


def build(v: common.Variant):
    """This file's config for a parsed variant, before the variant's presets and overrides."""
    c = common.base_config()
    m = c.model
    # hidden 64 learns as much a sample as 128 at 0.4x the cost: more samples in the demo's
    # time (docs/configs.md, "model size")
    m.hidden_size = 64
    m.num_heads = 2
    m.intermediate_size = 128
    m.text_layers = 2
    # no panorama layer and one metric layer: 0.6x the step, and more steps in the demo's
    # time read more than the layers did (docs/configs.md, "model size")
    m.pano_layers = 0
    m.topo_layers = 2
    m.metric_layers = 1
    # cuts the ends of about a quarter of the world's instructions (build-maps says so), and
    # longer texts measured no better and slower (docs/configs.md, "max_text_len")
    m.max_text_len = 48
    # the world's own word pieces (184 in the default world; make-world writes them) instead
    # of BERT's 30522: MLM scores 256 words, not 30522 (docs/configs.md, "vocabulary")
    c.data.vocab = "corpus"
    m.vocab_size = 256
    m.view_feat_dim = 64
    m.grid_feat_dim = 64
    m.max_action_steps = 32
    c.maps.map_scale = 11
    c.maps.cell_size = 0.5
    # Static sizes from the data: world.path_max_edges = 7 gives paths of at most 8 viewpoints
    # (T); the default world (seed 0, 60 houses) measures at most 34 topo nodes incl. stop on a
    # full path (R2R train 34, val_seen 30, val_unseen 29) and 11 candidates of a node.
    # build-maps refuses a world that does not fit, naming the key.
    c.maps.max_steps = 8
    c.maps.max_nodes = 36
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
    # HSAP, the task the agent walks with, 8 of 11 steps: reads more in as many steps
    # (docs/configs.md, "task mix"); the paper's 5:5:1 is the ablations' (configs/ablations)
    c.tasks.ratios = (2, 8, 1)
    # the demo's time budget on a 2-core CPU (docs/configs.md, "schedule")
    c.schedule.total_steps = 19200
    c.schedule.warmup_steps = 100
    c.ckpt.every = 4800
    c.log.every = 100
    c.eval.every = 9600
    # pre-training scores 2048 evenly spaced samples of each split and task (of ~10k)
    c.eval.max_samples = 2048
    if v.dataset == "reverie":
        common.synthetic_reverie(c)
    c.data.make_world = True  # the built-in world: made where absent
    if v.stage == "finetune":
        synthetic_finetune(c)
    return c


def ablation_config(v: common.Variant):
    """An ablation grid's base (configs/ablations/*.py) for a parsed variant: this config,
    whose demo fine-tunes the main agent only (no baseline agents); the caller finishes it
    (:func:`common.finish`)."""
    c = build(v)
    c.demo.baseline_agents = False
    return c


def synthetic_finetune(c):
    """Online fine-tuning on the synthetic world (``bevbert-jax finetune`` loads this file with
    ``stage=finetune``): :func:`common.synthetic_finetune` at this model's size. Paths have
    4..8 viewpoints, so 12 decisions leave room to explore."""
    common.synthetic_finetune(c)
    c.agent.max_steps = 12
    # the reference's 1e-5 barely moves the small model in this many updates; this small
    # model barely tells the goal from the instruction yet: at the reference's teacher weight
    # 0.2 it learnt to stop stopping (docs/configs.md, "teacher weight")
    c.optim.lr = 5e-5
    c.agent.teacher_weight = 1.0
    c.batch_size = 8  # a 2-core CPU budget (docs/configs.md, "fine-tuning schedule")
    c.schedule.total_steps = 40
    c.ckpt.every = 20
    c.log.every = 10
    c.eval.every = 20


def sweep(add):
    """Map-scale and kappa ablations (paper Tables 5-6) on the synthetic world."""
    for kappa in (0, 1, 2):
        add(**{"maps.kappa": kappa})
    for scale in (7, 11, 15):
        add(**{"maps.map_scale": scale})
    # a variant carries the tasks it can run: topo-only has no metric map, hence no MSI
    add(**{"model.map_variant": "topo", "tasks.names": ("mlm", "hsap"), "tasks.ratios": (2, 8)})
    add(**{"model.map_variant": "metric"})
