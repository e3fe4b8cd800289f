"""The default config: every key any stage reads, with the paper's defaults.

``base_config()`` is composed of one block per consumer (big_vision style): ``model``, ``maps``,
``data``, ``world``, ``tasks``, ``optim``, ``schedule``, ``mesh``, ``ckpt``, ``log``, ``eval``,
``agent``, ``demo``. Values that two blocks must agree on are FieldReferences made once in
:func:`_shared` and handed to the blocks that read them.

This module imports only ml_collections: ``config_lib`` (defaults of old saved configs, the
variant short names) and ``config_checks`` (every key present) read it, and the experiment
files compose it through ``bevbert_jax/config/overlays.py``.
"""

from __future__ import annotations

import ml_collections

# The paper's full-size numbers (BEVBert / LXMERT).
FULL = dict(
    hidden_size=768,
    num_heads=12,
    intermediate_size=3072,
    text_layers=9,
    pano_layers=2,
    topo_layers=4,
    metric_layers=4,
)


# Named sets of ``mesh.param_rules`` (see bevbert_jax/parallel.py): every parameter replicated
# (plain data parallelism), or FSDP: each parameter of at least ``mesh.fsdp_min_size`` elements
# split over the ``data`` axis along its largest dimension that axis divides, the rest
# replicated. ``file.py:sharding=fsdp`` picks one (``configs/common.parse_variant``); the full
# R2R model needs fsdp to fit 8 devices of a host (docs/configs.md).
FSDP_SPEC = "fsdp"
FSDP_MIN_SIZE = 2**16  # elements; smaller parameters (biases, LayerNorms) stay replicated
PARAM_RULES = {"replicate": ((".*", ()),), "fsdp": ((".*", FSDP_SPEC),)}

# Short names accepted in ``file.py:key=value`` variants, e.g. ``configs/r2r_pretrain.py:kappa=2``.
ALIASES = {
    "kappa": "maps.kappa",
    "map_scale": "maps.map_scale",
    "cell_size": "maps.cell_size",
    "variant": "model.map_variant",
}

Refs = dict[str, ml_collections.FieldReference]


def _shared() -> Refs:
    """The values tied between blocks (one FieldReference each)."""
    return dict(
        hidden=ml_collections.FieldReference(FULL["hidden_size"]),
        max_text_len=ml_collections.FieldReference(80),
        map_scale=ml_collections.FieldReference(21),
        view_feat_dim=ml_collections.FieldReference(768),
        grid_feat_dim=ml_collections.FieldReference(768),
        num_sem_classes=ml_collections.FieldReference(40),
    )


def model_block(r: Refs) -> ml_collections.ConfigDict:
    """``model``: the network's sizes and switches (models/)."""
    m = ml_collections.ConfigDict()
    m.hidden_size = r["hidden"]
    m.num_heads = FULL["num_heads"]
    m.intermediate_size = FULL["intermediate_size"]
    m.text_layers = FULL["text_layers"]
    m.pano_layers = FULL["pano_layers"]
    m.topo_layers = FULL["topo_layers"]
    m.metric_layers = FULL["metric_layers"]
    m.vocab_size = 30522
    m.type_vocab_size = 2
    m.max_position_embeddings = 512
    m.pad_token_id = 0
    m.max_text_len = r["max_text_len"]
    m.view_feat_dim = r["view_feat_dim"]
    m.grid_feat_dim = r["grid_feat_dim"]
    m.angle_feat_dim = 4
    m.obj_feat_dim = 0  # REVERIE object features; 0 disables the object branch
    m.max_action_steps = 100  # size of the step-embedding table
    m.num_sem_classes = r["num_sem_classes"]
    m.map_scale = r["map_scale"]
    m.dropout = 0.1
    m.attention_dropout = 0.1
    m.feat_dropout = 0.0  # dropout on input view/grid features
    m.map_variant = "hybrid"  # hybrid | topo | metric
    m.dtype = "float32"  # compute dtype: float32 | bfloat16
    m.remat = False  # rematerialise each transformer layer
    # auto | cpu | accelerator: XLA:CPU tricks (mixed-precision bf16 einsums, counter-hash
    # dropout) or plain einsums, bernoulli dropout and jax.nn.dot_product_attention for
    # GPU/TPU; auto picks cpu on the CPU backend (models.ops.resolve)
    m.kernels = "auto"
    m.layer_norm_eps = 1e-12
    m.max_objects = 20  # REVERIE object tokens per step (used only when obj_feat_dim > 0)
    m.obj_prob_size = 1000  # MRC target classes (REVERIE)
    m.max_mlm_predictions = 20  # masked text positions per sample (MLM targets)
    m.gasa = True  # graph-aware self-attention distance bias in the topo encoder
    m.gasa_max_dist = 30.0  # metres; GASA distances are divided by this (reference: 30)
    m.fusion = "dynamic"  # HSAP gate: dynamic (sigmoid FFN) | fixed (0.5)
    m.hsap_fusion_rule = "paper"  # paper: Eq. 4 | reference: authors' code (back-off logits)
    m.mask_unobserved_cells = False  # False (reference): cells attend to all map cells
    m.text_position_offset = 0  # 2 for XLM-R/RoBERTa position ids (padding_idx + 1)
    return m


def maps_block(r: Refs) -> ml_collections.ConfigDict:
    """``maps``: the topo and metric maps' static sizes (maps/)."""
    p = ml_collections.ConfigDict()
    p.map_scale = r["map_scale"]  # cells per side, odd
    p.cell_size = 0.5  # metres per cell
    p.kappa = 1  # integrate visited nodes within kappa hops
    p.height_threshold = 0.5  # drop points this far above the camera (metres)
    p.max_nodes = 50  # topo nodes per sample incl. the stop node
    p.max_views = 37  # pano tokens per step (36 views + stop/padding)
    p.max_steps = 16  # walked panoramas per sample (T, static); longer paths are an error
    p.max_cands = 16  # navigable candidates per node (real Matterport max degree: 13)
    p.max_kappa_nodes = 8  # nodes integrated into one metric map (static)
    p.gasa_distances = "full"  # full: scan-graph shortest paths (reference pre-training); partial: agent's observed graph (fine-tuning, online)
    p.view_angle_frame = "agent"  # agent: relative to current heading; world: absolute
    p.metric_in_records = True  # True: records hold the finished metric map (fast loader); False: the loader averages the grids (~20x smaller records)
    return p


def data_block(r: Refs) -> ml_collections.ConfigDict:
    """``data``: where the inputs are and their sizes (world/, pretrain/, navigate/)."""
    d = ml_collections.ConfigDict()
    d.dataset = "synthetic"  # synthetic | r2r | rxr | reverie
    d.root = "workdirs/world"  # data root; the synthetic world is generated here
    d.connectivity_dir = ""  # default: {root}/connectivity
    d.annotations = ""  # default: per dataset under {root}
    d.observations = ""  # default: {root}/observations
    d.maps_dir = ""  # default: {root}/maps ({root}/maps_reverie etc. for the other datasets)
    d.make_world = False  # pretrain makes the synthetic world at data.root when it is absent
    d.objects = ""  # REVERIE object features (HDF5, the authors' layout); default: under {root}
    d.vocab = ""  # default: the BERT-uncased vocab shipped in the package
    d.max_instr_len = r["max_text_len"]
    d.train_splits = ("train",)
    d.val_splits = ("val_seen", "val_unseen")
    d.augmentation = ""  # optional Prevalent-style augmentation file
    d.view_feat_dim = r["view_feat_dim"]
    d.grid_feat_dim = r["grid_feat_dim"]
    d.num_sem_classes = r["num_sem_classes"]
    d.num_workers = 0
    return d


def world_block(r: Refs) -> ml_collections.ConfigDict:
    """``world``: the synthetic world (synthetic/; ``bevbert-jax make-world``)."""
    w = ml_collections.ConfigDict()
    w.seed = 0  # house i depends only on (seed, i)
    # 48: the agent reads more in unseen houses after more houses (docs/configs.md, "world")
    w.train_houses = 48
    # 12 houses x 48 paths a validation split: enough paths to see reading (docs/results.md)
    w.val_seen_houses = 12  # training houses that also get val_seen paths (new start/goal)
    w.val_unseen_houses = 12  # new houses
    w.rooms_min = 5  # rooms per house besides the hallway
    w.rooms_max = 8
    w.room_min_size = 2.6  # metres, room width / depth
    w.room_max_size = 5.0
    w.house_max_length = 24.0  # metres along the hallway
    w.viewpoint_spacing = 1.4  # minimum distance between viewpoints (metres)
    w.max_edge_length = 4.0  # longest navigation edge (metres)
    w.max_viewpoints = 80  # per house
    w.grid_feat_dim = r["grid_feat_dim"]  # one source of truth with model/data
    w.view_feat_dim = r["view_feat_dim"]
    w.feature_noise = 0.1  # per-dimension noise std (signal ~1 per dimension)
    w.feature_dtype = "float16"
    # train R2R paths per house: 40 overfit by 46k HSAP samples (docs/configs.md, "world")
    w.paths_per_house = 120
    w.val_paths_per_house = 48  # val_seen / val_unseen R2R paths per house
    w.path_min_edges = 3
    w.path_max_edges = 7
    w.instructions_per_path = 3
    # one a validation path: walking more instructions of the same paths costs more than it
    # tells (an agent that ignores the text walks them alike)
    w.val_instructions_per_path = 1
    w.reverie_paths_per_house = 12  # train REVERIE targets per house
    w.reverie_val_paths_per_house = 6
    return w


def tasks_block() -> ml_collections.ConfigDict:
    """``tasks``: the pre-training proxy tasks and their mix (pretrain/)."""
    t = ml_collections.ConfigDict()
    t.names = ("mlm", "hsap", "msi")
    t.ratios = (5, 5, 1)
    t.mlm_mask_prob = 0.15
    t.msi_mask_prob = 0.15
    # HSAP draws the samples whose decision a text-free oracle misses this many times as often
    # (1: every sample alike, as the reference; pretrain/oracle.py)
    t.hsap_text_repeat = 1
    return t


def optim_block() -> ml_collections.ConfigDict:
    """``optim``: AdamW as the reference pre-trains with."""
    o = ml_collections.ConfigDict()
    o.name = "adamw"
    o.lr = 5e-5
    o.weight_decay = 0.01
    o.b1 = 0.9
    o.b2 = 0.98  # the reference's betas (0.9, 0.98)
    o.eps = 1e-6
    o.grad_clip = 5.0  # global-norm clip, as the reference's grad_norm
    return o


def schedule_block() -> ml_collections.ConfigDict:
    """``schedule``: steps, warm-up and decay of the learning rate."""
    s = ml_collections.ConfigDict()
    s.total_steps = 100_000
    s.warmup_steps = 10_000
    s.decay = "linear"
    return s


def mesh_block() -> ml_collections.ConfigDict:
    """``mesh``: the device mesh and how parameters are laid out on it (parallel.py).

    Axes span ALL devices of all processes (-1: the rest); ``param_rules`` are (regex,
    PartitionSpec-like tuple) pairs, the first regex that fully matches a '/'-joined param path
    wins, e.g. ((".*/kernel", (None, "model")), (".*", ())) shards kernels' outputs over
    'model'; a spec may be "fsdp" (PARAM_RULES["fsdp"], see bevbert_jax/parallel.py).
    """
    return ml_collections.ConfigDict(
        dict(
            data=-1,
            model=1,
            param_rules=PARAM_RULES["replicate"],
            fsdp_min_size=FSDP_MIN_SIZE,
        )
    )


def ckpt_block() -> ml_collections.ConfigDict:
    """``ckpt``: saving, and where a run starts from (resume order in train/start.py).

    ``resume``: a full checkpoint to start from when the workdir has none (another run's
    workdir, its checkpoints folder or one step folder): params, optimiser state and step.
    ``init`` is params-only (an export folder or an LXMERT state dict). ``max_to_keep <= 0``
    keeps every checkpoint.
    """
    c = ml_collections.ConfigDict(dict(every=2000, max_to_keep=3, init="", async_save=True))
    c.resume = ""
    return c


def log_block() -> ml_collections.ConfigDict:
    """``log``: how often metrics are written, and the progress bar."""
    return ml_collections.ConfigDict(dict(every=100, progress=True))


def eval_block() -> ml_collections.ConfigDict:
    """``eval``: validation splits and the checkpoint kept as 'best' (pretrain/metrics.py).

    ``best_metric`` is a name eval/<split>/<task>/<metric> with <split> in eval.splits and
    <task> in tasks.names (metrics: mlm acc; hsap global_acc, local_acc, fused_acc; msi acc,
    auc; mrc acc; og acc; every task's loss); ``best_mode`` says whether a larger ("max":
    accuracies, AUC) or a smaller ("min": losses) value is better.
    """
    e = ml_collections.ConfigDict(
        dict(every=2000, splits=("val_seen", "val_unseen"), spl="shortest")
    )
    e.best_metric = "eval/val_unseen/hsap/fused_acc"
    e.best_mode = "max"
    e.max_samples = 0  # pre-training: samples scored per task and split (0: all), evenly spaced
    return e


def agent_block() -> ml_collections.ConfigDict:
    """``agent``: the navigating agent (navigate/; fine-tuning and ``evaluate --export``)."""
    a = ml_collections.ConfigDict()
    a.max_steps = 15  # decisions (= panoramas) per episode, the reference's max_action_len
    a.expert = "goal"  # pseudo labels: goal (R2R, REVERIE) | fidelity (RxR, nDTW)
    a.teacher_weight = 0.2  # loss weight of the teacher-forcing rollout (RxR 0.8)
    a.student = "sample"  # student forcing: sample | argmax the fused scores
    a.stop_at_best = True  # end at the visited node with the highest stop probability
    a.oracle_stop = True  # a sampled training episode ends on the goal (the reference); False: it may walk past, labelled stop there
    a.og_weight = 1.0  # REVERIE object-grounding loss weight
    a.eval_episodes = 0  # episodes scored per split during fine-tuning (0: all)
    a.blind = False  # instruction-blind baseline: every instruction is just [CLS] [SEP]
    return a


def demo_block() -> ml_collections.ConfigDict:
    """``demo``: what ``bevbert-jax demo`` runs besides the main agent (demo.py)."""
    d = ml_collections.ConfigDict()
    d.baseline_agents = True  # also fine-tune the no-pre-training and instruction-blind agents
    d.seeds = 3  # seeds of each random baseline (random walker, random node)
    d.episodes_shown = 4  # val_unseen episodes in the demo's picture
    return d


def base_config() -> ml_collections.ConfigDict:
    """Every key any stage reads, with the paper's defaults; experiment files override."""
    c = ml_collections.ConfigDict()
    c.stage = "pretrain"  # pretrain | finetune: which command the config is for
    c.seed = 0
    c.batch_size = 8  # global batch, split over the data axis of the mesh
    r = _shared()
    c.model = model_block(r)
    c.maps = maps_block(r)
    c.data = data_block(r)
    c.world = world_block(r)
    c.tasks = tasks_block()
    c.optim = optim_block()
    c.schedule = schedule_block()
    c.mesh = mesh_block()
    c.ckpt = ckpt_block()
    c.log = log_block()
    c.eval = eval_block()
    c.agent = agent_block()
    c.demo = demo_block()
    return c
