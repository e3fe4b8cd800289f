"""Checks on the shared config groups, with messages that say what to change.

Stage-specific checks live next to the code that reads the values and register themselves with
:func:`bevbert_jax.config_lib.register_validator`.
"""

from __future__ import annotations

from bevbert_jax.config_lib import register_validator

KNOWN_TASKS = ("mlm", "hsap", "msi", "mrc", "og", "sap")
KNOWN_DATASETS = ("synthetic", "r2r", "rxr", "reverie")


@register_validator("model")
def check_model(c):
    m = c.model
    if m.hidden_size % m.num_heads:
        yield (f"model.hidden_size={m.hidden_size} is not divisible by model.num_heads="
               f"{m.num_heads}; pick heads that divide the hidden size")
    for k in ("text_layers", "topo_layers", "metric_layers", "pano_layers"):
        if m[k] < 0:
            yield f"model.{k}={m[k]} must be >= 0"
    if m.map_variant not in ("hybrid", "topo", "metric"):
        yield f"model.map_variant={m.map_variant!r}; use one of hybrid, topo, metric"
    if m.dtype not in ("float32", "bfloat16"):
        yield f"model.dtype={m.dtype!r}; use float32 or bfloat16"
    for k in ("dropout", "attention_dropout", "feat_dropout"):
        if not 0.0 <= m[k] < 1.0:
            yield f"model.{k}={m[k]} must be in [0, 1)"
    if m.max_text_len > m.max_position_embeddings:
        yield (f"model.max_text_len={m.max_text_len} exceeds model.max_position_embeddings="
               f"{m.max_position_embeddings}")


@register_validator("maps")
def check_maps(c):
    p = c.maps
    if p.map_scale < 1 or p.map_scale % 2 == 0:
        yield f"maps.map_scale={p.map_scale} must be a positive odd number (the agent sits in " \
              "the centre cell), e.g. 11, 21 or 31"
    if p.cell_size <= 0:
        yield f"maps.cell_size={p.cell_size} must be > 0 metres, e.g. 0.5"
    if p.kappa < 0:
        yield f"maps.kappa={p.kappa} must be >= 0 (0: current node only)"
    if p.max_nodes < 2:
        yield f"maps.max_nodes={p.max_nodes} must be >= 2 (stop node + current node)"
    if p.max_cands < 1:
        yield f"maps.max_cands={p.max_cands} must be >= 1"
    if p.max_kappa_nodes < 1:
        yield f"maps.max_kappa_nodes={p.max_kappa_nodes} must be >= 1"
    if p.gasa_distances not in ("full", "partial"):
        yield f"maps.gasa_distances={p.gasa_distances!r}; use full or partial"
    if p.view_angle_frame not in ("agent", "world"):
        yield f"maps.view_angle_frame={p.view_angle_frame!r}; use agent or world"


@register_validator("tasks")
def check_tasks(c):
    t = c.tasks
    unknown = [n for n in t.names if n not in KNOWN_TASKS]
    if unknown:
        yield f"tasks.names has unknown tasks {unknown}; known: {', '.join(KNOWN_TASKS)}"
    if len(t.ratios) != len(t.names):
        yield (f"tasks.ratios {tuple(t.ratios)} must have one entry per task in tasks.names "
               f"{tuple(t.names)}")
    if any(r < 0 for r in t.ratios) or (t.ratios and sum(t.ratios) <= 0):
        yield f"tasks.ratios {tuple(t.ratios)} must be >= 0 with a positive sum"
    for k in ("mlm_mask_prob", "msi_mask_prob"):
        if not 0.0 < t[k] < 1.0:
            yield f"tasks.{k}={t[k]} must be in (0, 1)"
    if c.model.map_variant == "topo" and "msi" in t.names:
        yield "tasks.names has msi but model.map_variant='topo' has no metric map; drop msi"


@register_validator("data")
def check_data(c):
    if c.data.dataset not in KNOWN_DATASETS:
        yield f"data.dataset={c.data.dataset!r}; use one of {', '.join(KNOWN_DATASETS)}"


@register_validator("optim")
def check_optim(c):
    if c.batch_size < 1:
        yield f"batch_size={c.batch_size} must be >= 1"
    if c.optim.lr <= 0:
        yield f"optim.lr={c.optim.lr} must be > 0"
    if c.schedule.warmup_steps > c.schedule.total_steps:
        yield (f"schedule.warmup_steps={c.schedule.warmup_steps} exceeds schedule.total_steps="
               f"{c.schedule.total_steps}")
