"""Shared config groups; experiment files in this folder compose and override them.

Groups are named after their consumer (big_vision style): ``model``, ``maps``, ``data``,
``world``, ``tasks``, ``optim``, ``schedule``, ``mesh``, ``ckpt``, ``log``, ``eval``. Values that
two groups must agree on are tied with FieldReferences here, once.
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
# replicated. ``file.py:sharding=fsdp`` picks one (:func:`apply_sharding`). The full R2R model
# (239M parameters, ~2.9 GB with AdamW's moments) needs fsdp to fit 8 devices of a host.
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


def base_config() -> ml_collections.ConfigDict:
    """Every key any stage reads, with the paper's defaults; experiment files override."""
    c = ml_collections.ConfigDict()
    c.stage = "pretrain"  # pretrain | finetune: which command the config is for (finetune())
    c.seed = 0
    c.batch_size = 8  # global batch, split over the data axis of the mesh

    hidden = ml_collections.FieldReference(FULL["hidden_size"])
    max_text_len = ml_collections.FieldReference(80)
    map_scale = ml_collections.FieldReference(21)
    view_feat_dim = ml_collections.FieldReference(768)
    grid_feat_dim = ml_collections.FieldReference(768)
    num_sem_classes = ml_collections.FieldReference(40)

    # ---- model (models/) -------------------------------------------------------------------
    m = c.model = ml_collections.ConfigDict()
    m.hidden_size = hidden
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
    m.max_text_len = max_text_len
    m.view_feat_dim = view_feat_dim
    m.grid_feat_dim = grid_feat_dim
    m.angle_feat_dim = 4
    m.obj_feat_dim = 0  # REVERIE object features; 0 disables the object branch
    m.max_action_steps = 100  # size of the step-embedding table
    m.num_sem_classes = num_sem_classes
    m.map_scale = map_scale
    m.dropout = 0.1
    m.attention_dropout = 0.1
    m.feat_dropout = 0.0  # dropout on input view/grid features
    m.map_variant = "hybrid"  # hybrid | topo | metric
    m.dtype = "float32"  # compute dtype: float32 | bfloat16
    m.remat = False  # rematerialise each transformer layer
    # auto | cpu | accelerator: XLA:CPU tricks (mixed-precision bf16 einsums, counter-hash
    # dropout) or plain einsums, bernoulli dropout and jax.nn.dot_product_attention for
    # GPU/TPU; auto picks cpu on the CPU backend (models.layers.resolve_kernels)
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

    # ---- maps (maps/) ----------------------------------------------------------------------
    p = c.maps = ml_collections.ConfigDict()
    p.map_scale = map_scale  # cells per side, odd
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

    # ---- data (world/, pretrain/, navigate/) -------------------------------------------------
    d = c.data = ml_collections.ConfigDict()
    d.dataset = "synthetic"  # synthetic | r2r | rxr | reverie
    d.root = "workdirs/world"  # data root; the synthetic world is generated here
    d.connectivity_dir = ""  # default: {root}/connectivity
    d.annotations = ""  # default: per dataset under {root}
    d.observations = ""  # default: {root}/observations
    d.maps_dir = ""  # default: {root}/maps ({root}/maps_reverie etc. for the other datasets)
    d.make_world = False  # pretrain makes the synthetic world at data.root when it is absent
    d.objects = ""  # REVERIE object features (HDF5, the authors' layout); default: under {root}
    d.vocab = ""  # default: the BERT-uncased vocab shipped in the package
    d.max_instr_len = max_text_len
    d.train_splits = ("train",)
    d.val_splits = ("val_seen", "val_unseen")
    d.augmentation = ""  # optional Prevalent-style augmentation file
    d.view_feat_dim = view_feat_dim
    d.grid_feat_dim = grid_feat_dim
    d.num_sem_classes = num_sem_classes
    d.num_workers = 0

    # ---- synthetic world (world/synthetic.py; `bevbert-jax make-world`) ----------------------
    w = c.world = ml_collections.ConfigDict()
    w.seed = 0  # house i depends only on (seed, i)
    w.train_houses = 24
    w.val_seen_houses = 6  # training houses that also get val_seen paths (new start/goal)
    w.val_unseen_houses = 6  # new houses
    w.rooms_min = 5  # rooms per house besides the hallway
    w.rooms_max = 8
    w.room_min_size = 2.6  # metres, room width / depth
    w.room_max_size = 5.0
    w.house_max_length = 24.0  # metres along the hallway
    w.viewpoint_spacing = 1.4  # minimum distance between viewpoints (metres)
    w.max_edge_length = 4.0  # longest navigation edge (metres)
    w.max_viewpoints = 80  # per house
    w.grid_feat_dim = grid_feat_dim  # one source of truth with model/data
    w.view_feat_dim = view_feat_dim
    w.feature_noise = 0.1  # per-dimension noise std (signal ~1 per dimension)
    w.feature_dtype = "float16"
    w.paths_per_house = 40  # train R2R paths per house
    w.val_paths_per_house = 12  # val_seen / val_unseen R2R paths per house
    w.path_min_edges = 3
    w.path_max_edges = 7
    w.instructions_per_path = 3
    w.reverie_paths_per_house = 12  # train REVERIE targets per house
    w.reverie_val_paths_per_house = 6

    # ---- pre-training tasks (pretrain/) ------------------------------------------------------
    t = c.tasks = ml_collections.ConfigDict()
    t.names = ("mlm", "hsap", "msi")
    t.ratios = (5, 5, 1)
    t.mlm_mask_prob = 0.15
    t.msi_mask_prob = 0.15

    # ---- optimiser / schedule ----------------------------------------------------------------
    o = c.optim = ml_collections.ConfigDict()
    o.name = "adamw"
    o.lr = 5e-5
    o.weight_decay = 0.01
    o.b1 = 0.9
    o.b2 = 0.98  # the reference's betas (0.9, 0.98)
    o.eps = 1e-6
    o.grad_clip = 5.0  # global-norm clip, as the reference's grad_norm
    s = c.schedule = ml_collections.ConfigDict()
    s.total_steps = 100_000
    s.warmup_steps = 10_000
    s.decay = "linear"

    # ---- mesh / checkpoints / logs / eval ----------------------------------------------------
    # mesh axes over ALL devices of all processes (-1: the rest); param_rules: (regex,
    # PartitionSpec-like tuple) pairs, the first regex that fully matches a '/'-joined param path
    # wins, e.g. ((".*/kernel", (None, "model")), (".*", ())) shards kernels' outputs over
    # 'model'; a spec may be "fsdp" (PARAM_RULES["fsdp"], see bevbert_jax/parallel.py)
    c.mesh = ml_collections.ConfigDict(
        dict(
            data=-1,
            model=1,
            param_rules=PARAM_RULES["replicate"],
            fsdp_min_size=FSDP_MIN_SIZE,
        )
    )
    c.ckpt = ml_collections.ConfigDict(dict(every=2000, max_to_keep=3, init="", async_save=True))
    c.log = ml_collections.ConfigDict(dict(every=100, progress=True))
    # ckpt.resume: a full checkpoint to start from when the workdir has none (another run's
    # workdir, its checkpoints folder or one step folder): params, optimiser state and step.
    # ckpt.init is params-only (an export folder or an LXMERT state dict); resume order in
    # bevbert_jax/checkpoint.py. ckpt.max_to_keep <= 0 keeps every checkpoint.
    c.ckpt.resume = ""
    c.eval = ml_collections.ConfigDict(
        dict(every=2000, splits=("val_seen", "val_unseen"), spl="shortest")
    )
    # the checkpoint kept as 'best' (pretrain/metrics.py): a name eval/<split>/<task>/<metric>
    # with <split> in eval.splits and <task> in tasks.names (metrics: mlm acc; hsap global_acc,
    # local_acc, fused_acc; msi acc, auc; mrc acc; og acc; every task's loss), and whether a
    # larger ("max": accuracies, AUC) or a smaller ("min": losses) value is better
    c.eval.best_metric = "eval/val_unseen/hsap/fused_acc"
    c.eval.best_mode = "max"

    # ---- the agent (navigate/; online fine-tuning and `evaluate --checkpoint`) --------------
    a = c.agent = ml_collections.ConfigDict()
    a.max_steps = 15  # decisions (= panoramas) per episode, the reference's max_action_len
    a.expert = "goal"  # pseudo labels: goal (R2R, REVERIE) | fidelity (RxR, nDTW)
    a.teacher_weight = 0.2  # loss weight of the teacher-forcing rollout (RxR 0.8)
    a.student = "sample"  # student forcing: sample | argmax the fused scores
    a.stop_at_best = True  # end at the visited node with the highest stop probability
    a.og_weight = 1.0  # REVERIE object-grounding loss weight
    a.eval_episodes = 0  # episodes scored per split during fine-tuning (0: all)
    a.blind = False  # instruction-blind baseline: every instruction is just [CLS] [SEP]

    # ---- bevbert-jax demo (demo.py) -----------------------------------------------------------
    d = c.demo = ml_collections.ConfigDict()
    d.baseline_agents = True  # also fine-tune the no-pre-training and instruction-blind agents
    d.seeds = 3  # seeds of each random baseline (random walker, random node)
    d.episodes_shown = 4  # val_unseen episodes in the demo's picture
    return c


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
            from bevbert_jax.errors import ConfigError  # noqa: PLC0415 - no import cycle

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
