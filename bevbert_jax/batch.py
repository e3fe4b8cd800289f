"""The model's input layout: names, shapes, dtypes and meaning of every field of ONE sample.

This is the single place that says what a model input looks like. The offline map builder, the
pre-training example builders and the online fine-tuning rollout all produce exactly these
fields (builders add the leading batch axis ``B``); the model reads them; tests and
``jax.eval_shape`` initialisation use :func:`batch_spec`.

Axis letters (all static, config maxima, padded with masks):

- ``L`` = ``model.max_text_len`` text tokens; ``P`` = ``model.max_mlm_predictions``;
  ``Q`` = :func:`msi_slots`, the most cells MSI masks in one map.
- ``T`` = ``maps.max_steps`` walked panoramas (step 0 = the start); steps are filled from 0.
- ``V`` = ``maps.max_views`` view tokens per panorama (36 views, the rest padding).
- ``O`` = ``model.max_objects`` object tokens per panorama when ``model.obj_feat_dim > 0``
  (REVERIE), else 0. The pano encoder sees, per step, the ``V + O`` tokens ``[views ; objects]``.
- ``K`` = ``V + O``: slots of a node's feature table (see ``node_view_idx``).
- ``N`` = ``maps.max_nodes`` topo nodes, index 0 = the zero 'stop' node.
- ``S`` = ``maps.map_scale`` cells per side of the egocentric metric map.
- ``F`` = ``model.view_feat_dim``, ``Dg`` = ``model.grid_feat_dim``, ``A`` =
  ``model.angle_feat_dim``, ``Fo`` = ``model.obj_feat_dim``, ``C`` = ``model.num_sem_classes``.

Conventions (see :mod:`bevbert_jax.geometry`): headings clockwise from +y, elevation up
positive; the angle feature of a direction (h, e) is ``geometry.angle_features(h, e, A)`` =
``[sin h, cos h, sin e, cos e]`` tiled to ``A``. The metric map puts the agent in the centre
cell, forward up (smaller row), right a larger column; flat cell index = ``row * S + col``,
centre = ``(S * S - 1) // 2``. The polar cell embedding is a static function of ``S`` computed
by the model (:func:`bevbert_jax.geometry.polar_cell_features`), not a field.

The 7-d location feature (``node_loc_fts``, ``map_start_loc_fts``) of a node ``n`` seen from
the current node ``c`` with the agent heading ``h_c`` (elevation 0), as in the reference:
``[sin dh, cos dh, sin de, cos de, euclid(c, n) / 30, shortest_path(c, n) / 30,
hops(c, n) / 10]`` with ``dh`` = heading of ``n - c`` minus ``h_c`` (wrapped), ``de`` = its
elevation, distances in metres on the agent's graph, hops = edges on that shortest path. The
current node itself and the stop node have ``dh = de = 0`` and zero distances, i.e.
``[0, 1, 0, 1, 0, 0, 0]``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bevbert_jax.config import names as registry

MAX_DIST = 30.0  # metres: distance normaliser of the 7-d location feature (reference)
MAX_HOPS = 10.0  # hop-count normaliser of the 7-d location feature (reference)
LOC_DIM = 7  # the location feature size


@dataclasses.dataclass(frozen=True)
class Field:
    """One batch field: shape (from the config's sizes), dtype, and what it holds."""

    name: str
    shape: Callable[[dict], tuple[int, ...]]
    dtype: type
    doc: str
    group: str  # text | pano | topo | metric | object | target:<task>


def _f(name, shape, dtype, group, doc):
    return Field(name, shape, dtype, " ".join(doc.split()), group)


FIELDS: tuple[Field, ...] = (
    # ---- text -----------------------------------------------------------------------------
    _f(
        "txt_ids",
        lambda s: (s["L"],),
        np.int32,
        "text",
        """Instruction token ids, starting with [CLS] (BERT) / <s> (XLM-R), padded with the
       tokenizer's pad id. For MLM the masked tokens are already replaced ([MASK] / random /
       kept) by the example builder.""",
    ),
    _f(
        "txt_mask",
        lambda s: (s["L"],),
        np.bool_,
        "text",
        """True for real tokens (a prefix); padded positions change nothing in the model.""",
    ),
    # ---- panoramas of the walked steps ------------------------------------------------------
    _f(
        "pano_feats",
        lambda s: (s["T"], s["V"], s["F"]),
        np.float32,
        "pano",
        """Per-view image features of the panorama observed at each walked step (views in any
       order; zeros where padded).""",
    ),
    _f(
        "pano_angles",
        lambda s: (s["T"], s["V"], s["A"]),
        np.float32,
        "pano",
        """Angle feature of each view direction, relative to the agent heading at that step
       (maps.view_angle_frame='agent') or absolute (='world'); for a navigable-candidate view
       the direction is that of the candidate node rather than the view centre. The model
       appends the reference's box feature [1, 1, 1] for views.""",
    ),
    _f(
        "pano_nav_types",
        lambda s: (s["T"], s["V"]),
        np.int32,
        "pano",
        """0 = non-candidate view (and padding), 1 = the view of a navigable candidate. (Type
       2 = object is implied for the object tokens.) Same rows as the reference's table.""",
    ),
    _f(
        "pano_mask",
        lambda s: (s["T"], s["V"]),
        np.bool_,
        "pano",
        """True for real view tokens; a step that was not walked has no real tokens.""",
    ),
    # ---- REVERIE objects (present only when model.obj_feat_dim > 0) ---------------------------
    _f(
        "obj_feats",
        lambda s: (s["T"], s["O"], s["Fo"]),
        np.float32,
        "object",
        """Object features of each walked step's panorama (zeros where padded); slots in the
       builder's order, largest 2-D box first (bevbert_jax.world.objects.select).""",
    ),
    _f(
        "obj_angles",
        lambda s: (s["T"], s["O"], s["A"]),
        np.float32,
        "object",
        """Angle feature of each object's direction, in the same frame as pano_angles.""",
    ),
    _f(
        "obj_boxes",
        lambda s: (s["T"], s["O"], 3),
        np.float32,
        "object",
        """[h / H, w / W, h * w / (H * W)] of the object's 2-D box in its view image.""",
    ),
    _f(
        "obj_mask",
        lambda s: (s["T"], s["O"]),
        np.bool_,
        "object",
        """True for real object tokens. The current step's objects are grounded (OG).""",
    ),
    # ---- topo map ---------------------------------------------------------------------------
    _f(
        "node_view_idx",
        lambda s: (s["N"], s["K"]),
        np.int32,
        "topo",
        """Indices into the flattened T * (V + O) contextual pano tokens (token j of step t is
       t * (V + O) + j; views first, then objects) whose weighted sum is the node's feature:
       a visited or current node = the mean of all real tokens of its latest visit's
       panorama; a ghost node = the mean of the candidate views (over steps) that saw it;
       stop and padded nodes: any index with weight 0.""",
    ),
    _f(
        "node_view_w",
        lambda s: (s["N"], s["K"]),
        np.float32,
        "topo",
        """Weights of node_view_idx (1 / count for the tokens used, 0 elsewhere; rows sum to 1
       for real nodes other than stop, to 0 for the stop node and padding).""",
    ),
    _f(
        "node_step_ids",
        lambda s: (s["N"],),
        np.int32,
        "topo",
        """1-based step of the node's latest visit (the current node has the largest value,
       = number of walked steps); 0 for ghost nodes, the stop node and padding. Must be
       < model.max_action_steps.""",
    ),
    _f(
        "node_loc_fts",
        lambda s: (s["N"], LOC_DIM),
        np.float32,
        "topo",
        """The 7-d location feature of each node relative to the current node (module doc);
       stop node [0, 1, 0, 1, 0, 0, 0]; zeros for padding.""",
    ),
    _f(
        "node_mask",
        lambda s: (s["N"],),
        np.bool_,
        "topo",
        """True for the stop node (index 0) and the real nodes (a prefix).""",
    ),
    _f(
        "node_visited",
        lambda s: (s["N"],),
        np.bool_,
        "topo",
        """True for visited nodes including the current one: their HSAP scores are masked
       (never chosen). False for stop, ghosts and padding.""",
    ),
    _f(
        "node_dists",
        lambda s: (s["N"], s["N"]),
        np.float32,
        "topo",
        """Shortest-path distance in metres between nodes on the agent's graph
       (maps.gasa_distances), for the GASA bias; the stop row and column are 0 (linked to
       all), the diagonal is 0, padding 0.""",
    ),
    # ---- metric map ---------------------------------------------------------------------------
    _f(
        "map_feats",
        lambda s: (s["S"], s["S"], s["Dg"]),
        np.float32,
        "metric",
        """Grid features averaged per egocentric cell (kappa-order integration); zeros in
       empty cells.""",
    ),
    _f(
        "map_mask",
        lambda s: (s["S"], s["S"]),
        np.bool_,
        "metric",
        """True for observed cells (at least one point). The model attends to all cells unless
       model.mask_unobserved_cells; MSI computes its loss at msi_cells & map_mask.""",
    ),
    _f(
        "map_nav",
        lambda s: (s["S"], s["S"]),
        np.bool_,
        "metric",
        """Navigability: True for the centre cell (stop) and every cell holding a navigable
       candidate of the current node.""",
    ),
    _f(
        "map_start_loc_fts",
        lambda s: (LOC_DIM,),
        np.float32,
        "metric",
        """The 7-d location feature of the episode's start node relative to the current node;
       the reference concatenates it to every cell's polar position feature.""",
    ),
    _f(
        "node_cell",
        lambda s: (s["N"],),
        np.int32,
        "metric",
        """Flat cell index (row * S + col) of each node of the local action space: the stop
       node 0 -> the centre cell, each navigable candidate of the current node (visited or
       not) -> its cell (clamped into the map; several nodes may share a cell); -1 for every
       other node. This is 'cell -> node' with static shapes.""",
    ),
    # ---- targets ------------------------------------------------------------------------------
    _f(
        "hsap_target",
        lambda s: (),
        np.int32,
        "target:hsap",
        """Teacher action as a node index (0 = stop); -1 = no target (sample ignored).""",
    ),
    _f(
        "hsap_local_target",
        lambda s: (),
        np.int32,
        "target:hsap",
        """Teacher action restricted to the local action space, as a node index with
       node_cell >= 0 (0 = stop): the candidate on the way to the goal (reference's local
       label); -1 = none.""",
    ),
    _f(
        "mlm_positions",
        lambda s: (s["P"],),
        np.int32,
        "target:mlm",
        """Text positions of the masked tokens (padding: 0 with weight 0).""",
    ),
    _f(
        "mlm_labels",
        lambda s: (s["P"],),
        np.int32,
        "target:mlm",
        """Original token ids at mlm_positions.""",
    ),
    _f(
        "mlm_weights",
        lambda s: (s["P"],),
        np.float32,
        "target:mlm",
        """1 for real predictions, 0 for padding.""",
    ),
    _f(
        "msi_cells",
        lambda s: (s["S"], s["S"]),
        np.bool_,
        "target:msi",
        """Masked cells: the model zeroes their features and predicts their semantics.""",
    ),
    _f(
        "msi_labels",
        lambda s: (s["S"], s["S"], s["C"]),
        np.float32,
        "target:msi",
        """Multi-hot semantic classes (mpcat40) present in each cell.""",
    ),
    _f(
        "mrc_mask",
        lambda s: (s["O"],),
        np.bool_,
        "target:mrc",
        """Masked objects of the current step: the model zeroes their features and predicts
       their class distribution.""",
    ),
    _f(
        "mrc_probs",
        lambda s: (s["O"], s["Cobj"]),
        np.float32,
        "target:mrc",
        """Target class distribution of each current-step object (rows sum to 1).""",
    ),
    _f(
        "og_target",
        lambda s: (),
        np.int32,
        "target:og",
        """Index of the target object among the current step's objects; -1 = none.""",
    ),
)

FIELD_BY_NAME = {f.name: f for f in FIELDS}


def msi_slots(map_scale: int, mask_prob: float) -> int:
    """``Q``: the most cells MSI masks in a map (the model scores those only). Six standard
    deviations above the mean of masking every one of the S * S cells with ``mask_prob``,
    rounded up to 8: the builder's cap is reached about once in 10^9 maps."""
    n = int(map_scale) ** 2
    p = min(max(float(mask_prob), 0.0), 1.0)
    q = n * p + 6.0 * math.sqrt(n * p * (1.0 - p))
    return max(1, min(n, 8 * math.ceil(q / 8)))


def sizes(config) -> dict[str, int]:
    """The axis sizes of the batch layout for a config (see the module doc)."""
    m, p = config.model, config.maps
    o = int(m.max_objects) if int(m.obj_feat_dim) > 0 else 0
    return dict(
        L=int(m.max_text_len),
        P=int(m.max_mlm_predictions),
        Q=msi_slots(p.map_scale, config.tasks.msi_mask_prob),
        T=int(p.max_steps),
        V=int(p.max_views),
        O=o,
        K=int(p.max_views) + o,
        N=int(p.max_nodes),
        S=int(p.map_scale),
        F=int(m.view_feat_dim),
        Dg=int(m.grid_feat_dim),
        A=int(m.angle_feat_dim),
        Fo=int(m.obj_feat_dim),
        C=int(m.num_sem_classes),
        Cobj=int(m.obj_prob_size),
    )


def field_names(config, tasks=None, targets: bool = True) -> list[str]:
    """Names of the fields a config's batches carry.

    Args:
      config: the experiment config.
      tasks: task names whose targets to include (default ``config.tasks.names``).
      targets: include target fields at all.

    Returns:
      Field names in layout order; object fields only when ``model.obj_feat_dim > 0``.
    """
    has_obj = int(config.model.obj_feat_dim) > 0
    tasks = tuple(config.tasks.names if tasks is None else tasks)
    tasks = set(registry.canonical_tasks(tasks))
    out = []
    for f in FIELDS:
        if f.group == "object" and not has_obj:
            continue
        if f.group.startswith("target:"):
            task = f.group.split(":", 1)[1]
            if not targets or task not in tasks:
                continue
            if task in ("mrc", "og") and not has_obj:
                continue
        out.append(f.name)
    return out


def batch_spec(config, tasks=None, targets: bool = True) -> dict[str, Any]:
    """Shape and dtype of every field of ONE sample (no batch axis).

    Args:
      config: the experiment config (reads ``model`` and ``maps``).
      tasks: task names whose targets to include (default ``config.tasks.names``).
      targets: include target fields at all (False: model inputs only).

    Returns:
      ``{name: jax.ShapeDtypeStruct(shape, dtype)}``; field meanings in ``FIELDS``.
    """
    import jax  # lazy: start-up (the numpy stages, the builder and grain workers need no jax)

    s = sizes(config)
    return {
        n: jax.ShapeDtypeStruct(FIELD_BY_NAME[n].shape(s), FIELD_BY_NAME[n].dtype)
        for n in field_names(config, tasks, targets)
    }


def describe(config=None) -> str:
    """A human-readable table of the layout (with sizes when a config is given)."""
    s = sizes(config) if config is not None else None
    lines = []
    for f in FIELDS:
        shape = f.shape(s) if s is not None else "?"
        lines.append(f"{f.name:18s} {str(shape):18s} {np.dtype(f.dtype).name:8s} {f.doc}")
    return "\n".join(lines)


def location_feature(rel_heading, rel_elevation, euclid, shortest, hops) -> np.ndarray:
    """The 7-d location feature [..., 7] (module doc) from angles (radians) and distances."""
    h = np.asarray(rel_heading, np.float32)
    e = np.asarray(rel_elevation, np.float32)
    parts = np.broadcast_arrays(
        np.sin(h),
        np.cos(h),
        np.sin(e),
        np.cos(e),
        np.asarray(euclid, np.float32) / MAX_DIST,
        np.asarray(shortest, np.float32) / MAX_DIST,
        np.asarray(hops, np.float32) / MAX_HOPS,
    )
    return np.stack(parts, axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# random but valid batches (tests, benchmarks, eval_shape-free smoke runs)
