"""Every config check, in one place, with messages that say what to change.

:func:`problems` runs them all: first the structure (every group and key of
:func:`bevbert_jax.config.overlays.base_config` must be present; a missing group is one message),
then one check per group (:data:`CHECKS`). A check that raises is a bug in the check and is not
caught. :func:`bevbert_jax.config.load.validate` raises them as one ConfigError;
:func:`model_problems` is the subset :func:`bevbert_jax.models.bevbert.from_config` needs, so
``bevbert-jax config`` rejects everything ``model-info`` rejects.

Enumerated values (tasks, variants, GASA modes, ...) come from :mod:`bevbert_jax.config.names`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator, Sequence

import ml_collections

from bevbert_jax.config import defaults as base
from bevbert_jax.config import names as registry
from bevbert_jax.errors import ConfigError

Check = Callable[[object], Iterable[str]]


def _one_of(key: str, value, choices: Sequence[str]) -> Iterator[str]:
    if value not in choices:
        yield f"{key}={value!r}; use one of {', '.join(choices)}"


def _positive(group, prefix: str, keys: Sequence[str], low: int = 1) -> Iterator[str]:
    for k in keys:
        if group[k] < low:
            yield f"{prefix}.{k}={group[k]} must be >= {low}"


# ---- structure ----------------------------------------------------------------------------------
def _keys(cfg, prefix: str = "") -> dict[str, object]:

    out = {}
    for k, v in cfg.items():
        if isinstance(v, ml_collections.ConfigDict):
            out.update(_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_structure(c) -> Iterator[str]:
    """Groups and keys of the base config that ``c`` lacks (a renamed key is reported here,
    instead of making a check fail or be skipped)."""
    defaults = base.base_config()
    absent = {"group": [], "key": []}
    for group, value in defaults.items():
        if group not in c:
            absent["group" if hasattr(value, "items") else "key"].append(repr(group))
    if absent["group"] or absent["key"]:  # one message for all (a config of another program)
        what = " and ".join(
            f"{names[0]} {kind}" if len(names) == 1 else f"{kind}s {', '.join(names)}"
            for kind, names in absent.items()
            if names
        )
        yield (
            f"the config has no {what}; build configs from "
            "bevbert_jax.config.overlays.base_config() (it defines every group)"
        )
    for group, value in defaults.items():
        if group not in c:
            continue
        if not hasattr(value, "items"):
            continue
        if not hasattr(c[group], "items"):
            yield f"{group!r} must be a group of keys, not {c[group]!r}"
            continue
        have = _keys(c[group])
        missing = [k for k in _keys(value) if k not in have]
        if missing:
            yield (
                f"group {group!r} lacks {', '.join(f'{group}.{k}' for k in missing)}; "
                "every key of configs.common.base_config() must be present"
            )


# ---- model --------------------------------------------------------------------------------------
def check_model(c) -> Iterator[str]:
    """The model group and what it must agree on with maps (needs ``model`` and ``maps``)."""
    m, p = c.model, c.maps
    yield from _positive(
        m,
        "model",
        (
            "hidden_size",
            "num_heads",
            "intermediate_size",
            "vocab_size",
            "type_vocab_size",
            "max_position_embeddings",
            "max_text_len",
            "view_feat_dim",
            "grid_feat_dim",
            "max_action_steps",
            "num_sem_classes",
            "max_mlm_predictions",
        ),
    )
    if m.num_heads >= 1 and m.hidden_size % m.num_heads:
        yield (
            f"model.hidden_size={m.hidden_size} is not divisible by model.num_heads="
            f"{m.num_heads}; pick heads that divide the hidden size"
        )
    if m.vocab_size >= 1 and not 0 <= m.pad_token_id < m.vocab_size:
        yield (
            f"model.pad_token_id={m.pad_token_id} must be a token id (0 <= id < "
            f"model.vocab_size={m.vocab_size})"
        )
    for k in ("text_layers", "topo_layers", "metric_layers", "pano_layers"):
        if m[k] < 0:
            yield f"model.{k}={m[k]} must be >= 0"
    yield from _one_of("model.map_variant", m.map_variant, registry.MAP_VARIANTS)
    yield from _one_of("model.dtype", m.dtype, registry.DTYPES)
    yield from _one_of("model.kernels", m.kernels, registry.KERNELS)
    yield from _one_of("model.fusion", m.fusion, registry.FUSIONS)
    yield from _one_of("model.hsap_fusion_rule", m.hsap_fusion_rule, registry.FUSION_RULES)
    for k in ("dropout", "attention_dropout", "feat_dropout"):
        if not 0.0 <= m[k] < 1.0:
            yield f"model.{k}={m[k]} must be in [0, 1)"
    if m.angle_feat_dim < 4 or m.angle_feat_dim % 4:
        yield f"model.angle_feat_dim={m.angle_feat_dim} must be a positive multiple of 4"
    if m.text_position_offset < 0:
        yield f"model.text_position_offset={m.text_position_offset} must be >= 0"
    elif m.max_text_len + m.text_position_offset > m.max_position_embeddings:
        yield (
            f"model.max_text_len={m.max_text_len} + model.text_position_offset="
            f"{m.text_position_offset} exceeds model.max_position_embeddings="
            f"{m.max_position_embeddings}"
        )
    if m.obj_feat_dim < 0:
        yield f"model.obj_feat_dim={m.obj_feat_dim} must be >= 0 (0: no objects)"
    elif m.obj_feat_dim > 0:
        yield from _positive(m, "model", ("max_objects", "obj_prob_size"))
    if m.gasa_max_dist <= 0:
        yield f"model.gasa_max_dist={m.gasa_max_dist} must be > 0 metres"
    if m.map_scale != p.map_scale:
        yield (
            f"model.map_scale={m.map_scale} != maps.map_scale={p.map_scale}; they must "
            "agree (set maps.map_scale)"
        )
    if p.max_steps >= m.max_action_steps:
        yield (
            f"maps.max_steps={p.max_steps} must be < model.max_action_steps="
            f"{m.max_action_steps} (the step-id table size); raise model.max_action_steps"
        )


# ---- maps ---------------------------------------------------------------------------------------
def check_maps(c) -> Iterator[str]:
    p = c.maps
    if p.map_scale < 1 or p.map_scale % 2 == 0:
        yield (
            f"maps.map_scale={p.map_scale} must be a positive odd number (the agent sits in "
            "the centre cell), e.g. 11, 21 or 31"
        )
    if p.cell_size <= 0:
        yield f"maps.cell_size={p.cell_size} must be > 0 metres, e.g. 0.5"
    if p.kappa < 0:
        yield f"maps.kappa={p.kappa} must be >= 0 (0: current node only)"
    if p.max_nodes < 2:
        yield f"maps.max_nodes={p.max_nodes} must be >= 2 (stop node + current node)"
    yield from _positive(p, "maps", ("max_steps", "max_cands", "max_kappa_nodes"))
    # a walk of max_steps viewpoints has min(kappa + 1, max_steps) visited nodes within kappa
    # hops of its last one (its own last kappa steps, at least); more than max_kappa_nodes of
    # them would be dropped silently, so kappa would not mean what it says.
    reach = min(p.kappa + 1, p.max_steps)
    if p.kappa >= 0 and p.max_kappa_nodes >= 1 and reach > p.max_kappa_nodes:
        yield (
            f"maps.kappa={p.kappa} integrates the visited nodes within {p.kappa} hops "
            f"({reach} on a walk of maps.max_steps={p.max_steps}), but maps.max_kappa_nodes="
            f"{p.max_kappa_nodes} keeps only the nearest {p.max_kappa_nodes}; raise "
            f"maps.max_kappa_nodes to {reach} or lower maps.kappa to "
            f"{p.max_kappa_nodes - 1}"
        )
    if p.max_views < 36:
        yield f"maps.max_views={p.max_views} must be >= 36 (the panorama's views)"
    yield from _one_of("maps.gasa_distances", p.gasa_distances, registry.GASA_DISTANCES)
    yield from _one_of("maps.view_angle_frame", p.view_angle_frame, registry.VIEW_ANGLE_FRAMES)


# ---- tasks --------------------------------------------------------------------------------------
def check_tasks(c, names: Sequence[str] | None = None) -> Iterator[str]:
    """Task names, ratios, and whether the model's variant can run each task (needs ``tasks``
    and ``model``); ``names`` replaces ``tasks.names`` (the model's own task list)."""
    t, m = c.tasks, c.model
    own = names is None
    names = tuple(t.names if own else names)
    where = "tasks.names" if own else "the model's tasks"
    unknown = [n for n in names if n not in registry.KNOWN_TASK_NAMES]
    if unknown:
        yield (
            f"{where} has unknown tasks {unknown}; known: {', '.join(registry.TASKS)} "
            f"(aliases {', '.join(f'{a}={b}' for a, b in registry.TASK_ALIASES.items())})"
        )
    lacking = registry.unrunnable(names, str(m.map_variant), m.obj_feat_dim > 0)
    for n, needs in lacking.items():
        why = " and ".join(
            {
                "metric": "the metric map (model.map_variant hybrid or metric)",
                "objects": "objects (model.obj_feat_dim > 0)",
            }[k]
            for k in needs
        )
        yield (
            f"{where} has {n}, which needs {why}, but model.map_variant={m.map_variant!r}, "
            f"model.obj_feat_dim={m.obj_feat_dim}; drop {n} (this variant runs "
            f"{', '.join(registry.runnable_tasks(str(m.map_variant), m.obj_feat_dim > 0))})"
        )
    if not own:
        return
    if int(t.get("hsap_text_repeat", 1)) < 1:
        yield (
            f"tasks.hsap_text_repeat={t.hsap_text_repeat} must be >= 1 (1: every HSAP "
            "sample as often)"
        )
    if len(t.ratios) != len(t.names):
        yield (
            f"tasks.ratios {tuple(t.ratios)} must have one entry per task in tasks.names "
            f"{tuple(t.names)}"
        )
    if any(r < 0 for r in t.ratios) or (t.ratios and sum(t.ratios) <= 0):
        yield f"tasks.ratios {tuple(t.ratios)} must be >= 0 with a positive sum"
    if not t.names:
        yield "tasks.names is empty; name at least one task, e.g. ('hsap',)"
    for k in ("mlm_mask_prob", "msi_mask_prob"):
        if not 0.0 < t[k] < 1.0:
            yield f"tasks.{k}={t[k]} must be in (0, 1)"


# ---- data, optimiser ----------------------------------------------------------------------------
def check_data(c) -> Iterator[str]:
    yield from _one_of("data.dataset", c.data.dataset, registry.DATASETS)


def one_train_split(c, doing: str) -> str:
    """The one split of ``data.train_splits`` that a training stage reads (``doing``: which).

    Raises:
      ConfigError: there are none or several.
    """
    splits = tuple(c.data.train_splits)
    if len(splits) != 1:
        raise ConfigError(f"data.train_splits={splits}: {doing} reads one training split; give one")
    return str(splits[0])


def check_optim(c) -> Iterator[str]:
    if c.batch_size < 1:
        yield f"batch_size={c.batch_size} must be >= 1"
    if c.optim.lr <= 0:
        yield f"optim.lr={c.optim.lr} must be > 0"
    yield from _one_of("optim.name", c.optim.name, ("adamw",))
    yield from _one_of("schedule.decay", c.schedule.decay, ("linear", "cosine", "constant"))
    if c.optim.grad_clip < 0:
        yield f"optim.grad_clip={c.optim.grad_clip} must be >= 0 (0: no clipping)"
    if c.schedule.warmup_steps > c.schedule.total_steps:
        yield (
            f"schedule.warmup_steps={c.schedule.warmup_steps} exceeds schedule.total_steps="
            f"{c.schedule.total_steps}"
        )


# ---- mesh ---------------------------------------------------------------------------------------
MESH_AXES = ("data", "model")


def _mesh_sizes(c) -> Iterator[str]:
    for k in MESH_AXES:
        v = c.mesh[k]
        if isinstance(v, bool) or not isinstance(v, int) or (v < 1 and v != -1):
            yield f"mesh.{k}={v!r} must be a positive device count or -1 (the rest)"
    if c.mesh.data == -1 and c.mesh.model == -1:
        yield "mesh.data=-1 and mesh.model=-1: at most one axis may be -1 (the rest)"


def check_mesh(c) -> Iterator[str]:
    """What the mesh group says on its own (the device count is checked by
    :func:`mesh_problems` when the devices are known): axis sizes, the global batch against a
    fixed data axis, and the parameter sharding rules."""

    sizes = list(_mesh_sizes(c))
    yield from sizes
    if not sizes and c.mesh.data > 0 and c.batch_size % c.mesh.data:
        yield (
            f"batch_size={c.batch_size} is not divisible by mesh.data={c.mesh.data}; the "
            "global batch is split evenly over the data axis"
        )
    fsdp_min = c.mesh.get("fsdp_min_size", 1)
    if isinstance(fsdp_min, bool) or not isinstance(fsdp_min, int) or fsdp_min < 1:
        yield (
            f"mesh.fsdp_min_size={fsdp_min!r} must be a positive element count (smaller "
            "parameters stay replicated under an 'fsdp' rule)"
        )
    rules = c.mesh.param_rules
    if not isinstance(rules, (tuple, list)) or not rules:
        yield (
            f"mesh.param_rules={rules!r} must be a non-empty list of (regex, spec) pairs, "
            'e.g. ((".*", ()),) to replicate every parameter'
        )
        return
    for i, rule in enumerate(rules):
        if not isinstance(rule, (tuple, list)) or len(rule) != 2:
            yield f"mesh.param_rules[{i}]={rule!r} must be a (regex, spec) pair"
            continue
        regex, spec = rule
        try:
            re.compile(regex)
        except (re.error, TypeError) as e:
            yield f"mesh.param_rules[{i}] regex {regex!r} does not compile ({e})"
        if spec == "fsdp":  # configs/common.FSDP_SPEC, resolved by bevbert_jax/parallel.py
            continue
        if not isinstance(spec, (tuple, list)):
            yield (
                f"mesh.param_rules[{i}] spec {spec!r} must be a tuple of mesh axis names or "
                "None per array dimension, e.g. (None, 'model'), or 'fsdp'"
            )
            continue
        named = []
        for entry in spec:
            axes = entry if isinstance(entry, (tuple, list)) else (entry,)
            for a in axes:
                if a is not None and a not in MESH_AXES:
                    yield (
                        f"mesh.param_rules[{i}] spec {tuple(spec)!r} names axis {a!r}; use "
                        f"{' or '.join(MESH_AXES)} (or None)"
                    )
                elif a is not None:
                    named.append(a)
        if len(named) != len(set(named)):
            yield f"mesh.param_rules[{i}] spec {tuple(spec)!r} uses a mesh axis twice"


def mesh_shape(c, n_devices: int) -> tuple[int, int]:
    """``(data, model)`` sizes of the mesh over ``n_devices``, -1 resolved (may not fit: see
    :func:`mesh_problems`)."""
    data, model = int(c.mesh.data), int(c.mesh.model)
    if data == -1:
        data = max(n_devices // max(model, 1), 1)
    if model == -1:
        model = max(n_devices // max(data, 1), 1)
    return data, model


def mesh_problems(c, n_devices: int) -> list[str]:
    """The mesh against the devices there are: the product of the axes must be the device
    count and the global batch must split evenly over the data axis."""
    found = [f"[mesh] {m}" for m in _mesh_sizes(c)]
    if found:
        return found
    data, model = mesh_shape(c, n_devices)
    if data * model != n_devices:
        found.append(
            f"[mesh] mesh.data={c.mesh.data} x mesh.model={c.mesh.model} (= {data} x {model}) "
            f"does not match the {n_devices} devices of all processes; set mesh.data and "
            "mesh.model so their product is the device count (-1 takes the rest)"
        )
    elif c.batch_size % data:
        found.append(
            f"[mesh] batch_size={c.batch_size} is not divisible by the data axis (mesh.data="
            f"{c.mesh.data} -> {data} of {n_devices} devices); use a multiple of {data}"
        )
    return found


# ---- the synthetic world (bevbert_jax/synthetic; also run by make_world on a bare world) ----
def check_world(c):
    """Impossible world configs, with what to change."""
    w = c.world
    if w.train_houses < 1:
        yield f"world.train_houses={w.train_houses} must be >= 1"
    if w.val_unseen_houses < 0 or w.val_seen_houses < 0:
        yield "world.val_seen_houses and world.val_unseen_houses must be >= 0"
    if w.val_seen_houses > w.train_houses:
        yield (
            f"world.val_seen_houses={w.val_seen_houses} exceeds world.train_houses="
            f"{w.train_houses}: val_seen reuses training houses; lower it or add houses"
        )
    if w.rooms_min < 2 or w.rooms_max < w.rooms_min:
        yield (
            f"world.rooms_min={w.rooms_min}, rooms_max={w.rooms_max}: need 2 <= rooms_min "
            "<= rooms_max (rooms besides the hallway)"
        )
    if not 1.5 <= w.room_min_size <= w.room_max_size:
        yield (
            f"world.room_min_size={w.room_min_size}, room_max_size={w.room_max_size}: need "
            "1.5 <= room_min_size <= room_max_size (metres)"
        )
    side = math.ceil(w.rooms_max / 2)
    if side * w.room_min_size > w.house_max_length:
        yield (
            f"world.rooms_max={w.rooms_max} rooms do not fit: {side} rooms of at least "
            f"world.room_min_size={w.room_min_size} m on one hallway side need "
            f"{side * w.room_min_size:.1f} m > world.house_max_length="
            f"{w.house_max_length} m; lower rooms_max or room_min_size, or raise "
            "house_max_length"
        )
    if w.max_viewpoints < 2:
        yield (
            f"world.max_viewpoints={w.max_viewpoints}: a house needs at least 2 viewpoints "
            "(zero viewpoints make no graph); use e.g. 80"
        )
    if w.viewpoint_spacing <= 0:
        yield f"world.viewpoint_spacing={w.viewpoint_spacing} must be > 0 metres (e.g. 1.4)"
    elif w.viewpoint_spacing > w.room_max_size - 0.8:
        yield (
            f"world.viewpoint_spacing={w.viewpoint_spacing} m leaves no viewpoints in rooms of "
            f"at most {w.room_max_size} m; use about 1.0-2.0"
        )
    if w.max_edge_length <= w.viewpoint_spacing:
        yield (
            f"world.max_edge_length={w.max_edge_length} must exceed world.viewpoint_spacing="
            f"{w.viewpoint_spacing}, or no two viewpoints can be joined"
        )
    if w.path_min_edges < 1 or w.path_max_edges < w.path_min_edges:
        yield (
            f"world.path_min_edges={w.path_min_edges}, path_max_edges={w.path_max_edges}: "
            "need 1 <= path_min_edges <= path_max_edges"
        )
    # a shortest path of k edges walks at least k * spacing metres (viewpoints are that far
    # apart); the longest walk in a house is under twice its bounding box's half perimeter.
    extent = 2.0 * (w.house_max_length + 2 * w.room_max_size + 1.0 + 2 * w.room_max_size + 2.2)
    if w.path_min_edges * w.viewpoint_spacing > extent:
        yield (
            f"world.path_min_edges={w.path_min_edges} edges of >= {w.viewpoint_spacing} m is "
            f"longer than any walk in a house of at most {extent:.0f} m; lower "
            "path_min_edges or raise house_max_length"
        )
    if w.path_max_edges + 1 > w.max_viewpoints:
        yield (
            f"world.path_max_edges={w.path_max_edges} needs more viewpoints than "
            f"world.max_viewpoints={w.max_viewpoints}; lower it"
        )
    for k in ("paths_per_house", "instructions_per_path", "val_instructions_per_path"):
        if getattr(w, k) < 1:
            yield f"world.{k}={getattr(w, k)} must be >= 1"
    for k in ("val_paths_per_house", "reverie_paths_per_house", "reverie_val_paths_per_house"):
        if getattr(w, k) < 0:
            yield f"world.{k}={getattr(w, k)} must be >= 0"
    if w.grid_feat_dim < 1 or w.view_feat_dim < 1:
        yield (
            f"world.grid_feat_dim={w.grid_feat_dim} and view_feat_dim={w.view_feat_dim} "
            "must be >= 1 (they follow model.grid_feat_dim / model.view_feat_dim)"
        )
    if w.feature_noise < 0:
        yield f"world.feature_noise={w.feature_noise} must be >= 0"
    if w.feature_dtype not in ("float16", "float32"):
        yield f"world.feature_dtype={w.feature_dtype!r}; use float16 or float32"


# ---- eval: the metric that picks the best checkpoint ---------------------------------------
# The validation metrics of each task (bevbert_jax/pretrain/metrics.py reports exactly these as
# eval/<split>/<task>/<metric>); hsap global_acc needs the topo map, local_acc the metric map.
EVAL_METRICS: dict[str, tuple[str, ...]] = {
    "mlm": ("acc", "loss"),
    "hsap": ("global_acc", "local_acc", "fused_acc", "loss"),
    "msi": ("acc", "auc", "loss"),
    "mrc": ("acc", "loss"),
    "og": ("acc", "loss"),
}
BEST_MODES = ("max", "min")


def parse_metric_name(name: str) -> tuple[str, str, str] | None:
    """``eval/<split>/<task>/<metric>`` -> ``(split, task, metric)``; None for any other form."""
    parts = str(name).split("/")
    if len(parts) != 4 or parts[0] != "eval" or not all(parts[1:]):
        return None
    return parts[1], parts[2], parts[3]


# fine-tuning's navigation metrics (evaluation/): eval/<split>/<metric>[+<metric>...]
NAV_METRICS = ("tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls", "rgs", "rgspl")
NAV_LOWER_BETTER = ("tl", "ne")
OBJECT_METRICS = ("rgs", "rgspl")
STAGES = ("pretrain", "finetune")


def parse_nav_metric_name(name: str) -> tuple[str, tuple[str, ...]] | None:
    """``eval/<split>/<m>[+<m>...]`` -> ``(split, metrics)``; None for any other form (the
    value is the sum of the metrics, e.g. ``eval/val_unseen/sr+spl``)."""
    parts = str(name).split("/")
    if len(parts) != 3 or parts[0] != "eval" or not all(parts[1:]):
        return None
    return parts[1], tuple(m.strip() for m in parts[2].split("+"))


def _check_nav_best(c) -> Iterator[str]:
    e = c.eval
    parsed = parse_nav_metric_name(e.best_metric)
    if parsed is None:
        yield (
            f"eval.best_metric={e.best_metric!r}: a fine-tuning config keeps the best "
            "checkpoint by navigation metrics, eval/<split>/<metric>[+<metric>...], e.g. "
            "'eval/val_unseen/sr+spl'"
        )
        return
    split, names = parsed
    if split not in tuple(e.splits):
        yield (
            f"eval.best_metric={e.best_metric!r}: split {split!r} is not validated; use one "
            f"of eval.splits {tuple(e.splits)}"
        )
    bad = [m for m in names if m not in NAV_METRICS]
    if bad:
        yield (
            f"eval.best_metric={e.best_metric!r}: unknown metric {', '.join(map(repr, bad))}; "
            f"use {', '.join(NAV_METRICS)} joined by '+'"
        )
        return
    if int(c.model.obj_feat_dim) <= 0 and any(m in OBJECT_METRICS for m in names):
        yield (
            f"eval.best_metric={e.best_metric!r}: rgs / rgspl need objects "
            "(model.obj_feat_dim > 0, REVERIE)"
        )
    lower = [m in NAV_LOWER_BETTER for m in names]
    if any(lower) and not all(lower):
        yield (
            f"eval.best_metric={e.best_metric!r} adds metrics where larger is better to ones "
            f"where smaller is better ({', '.join(NAV_LOWER_BETTER)}); pick one kind"
        )
        return
    want = "min" if all(lower) else "max"
    if e.best_mode in BEST_MODES and e.best_mode != want:
        yield (
            f"eval.best_mode={e.best_mode!r} would keep the worst checkpoint by "
            f"{'+'.join(names)}; use eval.best_mode={want!r}"
        )


def check_agent(c) -> Iterator[str]:
    """The agent and demo groups and the stage (reads ``agent``, ``demo``, ``stage``, ``maps``)."""
    a = c.agent
    yield from _one_of("stage", c.stage, STAGES)
    yield from _one_of("agent.expert", a.expert, ("goal", "fidelity"))
    yield from _one_of("agent.student", a.student, ("sample", "argmax"))
    if int(a.max_steps) < 1:
        yield f"agent.max_steps={a.max_steps} must be >= 1 (decisions per episode)"
    elif c.stage == "finetune" and int(a.max_steps) > int(c.maps.max_steps):
        yield (
            f"agent.max_steps={a.max_steps} decisions observe {a.max_steps} panoramas but "
            f"maps.max_steps={c.maps.max_steps} holds fewer; raise maps.max_steps"
        )
    for k in ("teacher_weight", "og_weight"):
        if not float(a[k]) >= 0:
            yield f"agent.{k}={a[k]} must be >= 0"
    if int(a.eval_episodes) < 0:
        yield f"agent.eval_episodes={a.eval_episodes} must be >= 0 (0: every episode)"
    for k in ("seeds", "episodes_shown"):
        if int(c.demo[k]) < 1:
            yield f"demo.{k}={c.demo[k]} must be >= 1"


def check_eval(c) -> Iterator[str]:
    """eval.every / splits, and eval.best_metric against eval.splits, tasks.names and the map
    variant (reads ``eval``, ``tasks``, ``model`` and ``stage``)."""
    e = c.eval
    if e.every < 1:
        yield f"eval.every={e.every} must be >= 1 (steps between validations)"
    if int(e.get("max_samples", 0)) < 0:
        yield f"eval.max_samples={e.max_samples} must be >= 0 (0: every sample)"
    if not tuple(e.splits):
        yield "eval.splits is empty; name at least one split, e.g. ('val_unseen',)"
    yield from _one_of("eval.best_mode", e.best_mode, BEST_MODES)
    if c.stage == "finetune":
        yield from _check_nav_best(c)
        return
    parsed = parse_metric_name(e.best_metric)
    if parsed is None:
        yield (
            f"eval.best_metric={e.best_metric!r} must read eval/<split>/<task>/<metric>, "
            "e.g. 'eval/val_unseen/hsap/fused_acc'"
        )
        return
    split, task, metric = parsed
    if split not in tuple(e.splits):
        yield (
            f"eval.best_metric={e.best_metric!r}: split {split!r} is not validated; use one "
            f"of eval.splits {tuple(e.splits)}"
        )
    names = registry.canonical_tasks(c.tasks.names)
    if task != registry.canonical_task(task):
        yield (
            f"eval.best_metric={e.best_metric!r}: write the task as "
            f"{registry.canonical_task(task)!r} (metrics use the canonical task names)"
        )
        return
    if task not in names:
        yield (
            f"eval.best_metric={e.best_metric!r}: task {task!r} is not trained; use one of "
            f"tasks.names {names}"
        )
        return
    if metric not in EVAL_METRICS[task]:
        yield (
            f"eval.best_metric={e.best_metric!r}: {task} has no metric {metric!r}; use one "
            f"of {', '.join(EVAL_METRICS[task])}"
        )
        return
    variant = str(c.model.map_variant)
    need = {"global_acc": ("topo", registry.HAS_TOPO), "local_acc": ("metric", registry.HAS_METRIC)}
    if task == "hsap" and metric in need and variant not in need[metric][1]:
        yield (
            f"eval.best_metric={e.best_metric!r}: model.map_variant={variant!r} has no "
            f"{need[metric][0]} map, so no {metric}; use eval/{split}/hsap/fused_acc"
        )
    want = "min" if metric == "loss" else "max"
    if e.best_mode in BEST_MODES and e.best_mode != want:
        yield (
            f"eval.best_mode={e.best_mode!r} would keep the worst checkpoint by {metric}; "
            f"use eval.best_mode={want!r}"
        )


# name -> check; each reads only the groups it is named after (plus ``model``/``maps`` where
# two groups must agree), all of which check_structure has confirmed exist.
CHECKS: dict[str, Check] = {
    "model": check_model,
    "maps": check_maps,
    "tasks": check_tasks,
    "data": check_data,
    "optim": check_optim,
    "mesh": check_mesh,
    "world": check_world,
    "eval": check_eval,  # also reads tasks.names, model.map_variant and stage
    "agent": check_agent,  # also reads demo, stage and maps.max_steps
}


def problems(c) -> list[str]:
    """Every problem of a config, as ``[check] message`` lines (empty: valid)."""
    structure = list(check_structure(c))
    if structure:  # the checks below would read the missing keys
        return [f"[structure] {m}" for m in structure]
    return [f"[{name}] {m}" for name, fn in CHECKS.items() for m in fn(c)]


def model_problems(c, tasks: Sequence[str] | None = None) -> list[str]:
    """The problems that stop a model being built from ``c`` with ``tasks`` (default
    ``tasks.names``): the model and maps checks and whether the variant runs the tasks."""
    found = [f"[structure] {m}" for m in check_structure(c)]
    if found:
        return found
    found = [f"[model] {m}" for m in check_model(c)] + [f"[maps] {m}" for m in check_maps(c)]
    return found + [f"[tasks] {m}" for m in check_tasks(c, tasks)]
