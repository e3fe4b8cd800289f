"""Test and benchmark helpers: random, well-formed batches in the layout of bevbert_jax.batch.

Not used by training: :func:`dummy_batch` lets tests, benchmarks and ``model-info`` run the
model without data.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bevbert_jax import geometry
from bevbert_jax.batch import batch_spec, location_feature, sizes
from bevbert_jax.config import overlays as common
from bevbert_jax.maps import metric


@dataclasses.dataclass
class _Walk:
    """What the later steps of one dummy sample need from the earlier ones."""

    n_txt: int = 0
    ids: np.ndarray | None = None
    t_walk: int = 0  # walked steps
    nv: int = 0  # real views of a panorama
    n_real: int = 0  # real topo nodes: stop, visited, ghosts
    visited: np.ndarray | None = None
    obj_mask: np.ndarray | None = None
    loc: np.ndarray | None = None
    node_cell: np.ndarray | None = None
    map_mask: np.ndarray | None = None


def _dummy_text(s: dict, rng, vocab: int, w: _Walk, out: dict) -> None:
    """The instruction: [CLS] w ... w [SEP] pad."""
    L = s["L"]
    w.n_txt = int(rng.integers(min(3, L), L + 1))
    w.ids = ids = np.zeros(L, np.int32)
    ids[: w.n_txt] = (
        rng.integers(1000, vocab, w.n_txt) if vocab > 1000 else rng.integers(1, vocab, w.n_txt)
    )
    ids[0] = 101 if vocab > 101 else 1
    out["txt_ids"], out["txt_mask"] = ids, np.arange(L) < w.n_txt


def _dummy_panoramas(s: dict, rng, max_step_id: int, w: _Walk, out: dict) -> None:
    """The walked steps' panoramas: 36 real views each (or all V if fewer)."""
    T, V, N = s["T"], s["V"], s["N"]
    w.t_walk = int(rng.integers(1, min(T, max_step_id - 1, N - 2) + 1))
    w.nv = min(36, V)
    pano_mask = np.zeros((T, V), bool)
    pano_mask[: w.t_walk, : w.nv] = True
    out["pano_feats"] = (rng.standard_normal((T, V, s["F"])) * pano_mask[..., None]).astype(
        np.float32
    )
    heads = rng.uniform(0, 2 * np.pi, (T, V))
    elevs = rng.choice([-np.pi / 6, 0.0, np.pi / 6], (T, V))
    ang = np.stack([np.sin(heads), np.cos(heads), np.sin(elevs), np.cos(elevs)], -1)
    out["pano_angles"] = (np.tile(ang, (1, 1, s["A"] // 4)) * pano_mask[..., None]).astype(
        np.float32
    )
    out["pano_mask"] = pano_mask


def _dummy_topo(s: dict, rng, w: _Walk, out: dict) -> None:
    """The topo map: stop, the visited nodes (the last is current), some ghosts seen from 1-2
    steps; each visited node pools its step's real tokens (views and objects)."""
    T, V, K, N = s["T"], s["V"], s["K"], s["N"]
    O = s["O"]  # noqa: E741 - the layout's axis letter
    t_walk, nv = w.t_walk, w.nv
    tok = V + O
    n_vis = t_walk
    n_ghost = int(rng.integers(1, max(2, N - 1 - n_vis)))
    w.n_real = min(N, 1 + n_vis + n_ghost)
    n_ghost = w.n_real - 1 - n_vis
    w.visited = visited = np.zeros(N, bool)
    visited[1 : 1 + n_vis] = True
    step_ids = np.zeros(N, np.int32)
    step_ids[1 : 1 + n_vis] = np.arange(1, n_vis + 1)
    nav = np.zeros((T, V), np.int32)
    idx = np.zeros((N, K), np.int32)
    wt = np.zeros((N, K), np.float32)
    w.obj_mask = obj_mask = np.zeros((T, O), bool)
    if O > 0:
        n_obj = rng.integers(0, O + 1, T)
        w.obj_mask = obj_mask = (np.arange(O)[None] < n_obj[:, None]) & (np.arange(T) < t_walk)[
            :, None
        ]
    for i in range(n_vis):  # visited node i + 1 <- all real tokens of step i
        toks = [i * tok + j for j in range(nv)] + [
            i * tok + V + j for j in range(O) if obj_mask[i, j]
        ]
        idx[1 + i, : len(toks)] = toks
        wt[1 + i, : len(toks)] = 1.0 / len(toks)
    for g in range(n_ghost):  # ghost <- the candidate views that saw it (1 or 2 steps)
        node = 1 + n_vis + g
        seen = rng.choice(t_walk, size=min(t_walk, int(rng.integers(1, 3))), replace=False)
        for k, t in enumerate(seen):
            view = int(rng.integers(0, nv))
            nav[t, view] = 1
            idx[node, k] = t * tok + view
            wt[node, k] = 1.0 / len(seen)
    out["pano_nav_types"] = nav
    out["node_view_idx"], out["node_view_w"] = idx, wt
    out["node_step_ids"], out["node_mask"] = step_ids, np.arange(N) < w.n_real
    out["node_visited"] = visited


def _dummy_node_geometry(s: dict, rng, w: _Walk, out: dict) -> None:
    """Random node positions: symmetric distances and location features from the current
    node (the stop node and the current one at the origin)."""
    N, node_mask, cur = s["N"], out["node_mask"], w.t_walk
    pos = rng.uniform(-8, 8, (N, 3)) * np.array([1, 1, 0.1])
    d = pos[:, None] - pos[None]
    eu = np.linalg.norm(d, axis=-1)
    dists = (eu * 1.2).astype(np.float32)
    dists[0, :] = dists[:, 0] = 0.0
    dists *= node_mask[:, None] & node_mask[None]
    out["node_dists"] = dists
    rel = pos - pos[cur]
    h = np.arctan2(rel[:, 0], rel[:, 1]) - rng.uniform(0, 2 * np.pi)
    e = np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))
    w.loc = loc = location_feature(h, e, eu[cur], dists[cur], np.ceil(dists[cur] / 2.0))
    loc[0] = loc[cur] = [0, 1, 0, 1, 0, 0, 0]
    out["node_loc_fts"] = loc * node_mask[:, None]


def _dummy_metric_map(s: dict, rng, w: _Walk, out: dict) -> None:
    """The metric map: observed cells, and the cells of the local candidates (the previous
    node, a backtrack, and ghosts; two of them sharing a cell when there are enough)."""
    S, N = s["S"], s["N"]
    n_vis, cur = w.t_walk, w.t_walk
    w.map_mask = map_mask = rng.random((S, S)) < 0.6
    out["map_feats"] = (rng.standard_normal((S, S, s["Dg"])) * map_mask[..., None]).astype(
        np.float32
    )
    out["map_mask"] = map_mask
    w.node_cell = node_cell = np.full(N, -1, np.int32)
    node_cell[0] = geometry.centre_index(S)
    cands = [cur - 1] if cur > 1 else []  # the previous node is adjacent (backtrack)
    cands += list(range(1 + n_vis, w.n_real))[: max(1, s.get("max_cands", 4) - 1)]
    for n in cands:
        node_cell[n] = int(rng.integers(0, S * S))
    if len(cands) > 2:  # two candidates sharing one cell
        node_cell[cands[-1]] = node_cell[cands[-2]]
    out["map_nav"] = metric.navigability(node_cell[node_cell >= 0], S) > 0
    out["node_cell"] = node_cell
    out["map_start_loc_fts"] = w.loc[1].copy()


def _dummy_objects(s: dict, rng, w: _Walk, out: dict) -> None:
    """REVERIE object tokens of the walked steps: features, angles and boxes."""
    T, obj_mask = s["T"], w.obj_mask
    O = s["O"]  # noqa: E741 - the layout's axis letter
    out["obj_feats"] = (rng.standard_normal((T, O, s["Fo"])) * obj_mask[..., None]).astype(
        np.float32
    )
    oh = rng.uniform(0, 2 * np.pi, (T, O))
    oa = np.stack([np.sin(oh), np.cos(oh), np.zeros_like(oh), np.ones_like(oh)], -1)
    out["obj_angles"] = (np.tile(oa, (1, 1, s["A"] // 4)) * obj_mask[..., None]).astype(np.float32)
    hw = rng.uniform(0.05, 1.0, (T, O, 2))
    out["obj_boxes"] = (
        np.concatenate([hw, hw[..., :1] * hw[..., 1:]], -1) * obj_mask[..., None]
    ).astype(np.float32)
    out["obj_mask"] = obj_mask


def _dummy_targets(s: dict, rng, w: _Walk, out: dict) -> None:
    """Targets of every task: HSAP (an unvisited and a local node), MLM positions, MSI cells
    and, with objects, MRC and OG."""
    S, P, n_txt = s["S"], s["P"], w.n_txt
    O = s["O"]  # noqa: E741 - the layout's axis letter
    unvisited = [n for n in range(w.n_real) if not w.visited[n]]
    out["hsap_target"] = np.int32(rng.choice(unvisited))
    local = [n for n in range(w.n_real) if w.node_cell[n] >= 0]
    out["hsap_local_target"] = np.int32(rng.choice(local))
    n_mask = int(min(P, max(1, round(0.15 * n_txt))))
    positions = np.zeros(P, np.int32)
    positions[:n_mask] = rng.choice(np.arange(1, n_txt), n_mask, replace=False) if n_txt > 1 else 0
    out["mlm_positions"] = positions
    out["mlm_labels"] = np.where(np.arange(P) < n_mask, w.ids[positions], 0).astype(np.int32)
    out["mlm_weights"] = (np.arange(P) < n_mask).astype(np.float32)
    cells = (rng.random((S, S)) < 0.15) & w.map_mask
    cells.flat[np.flatnonzero(cells)[s["Q"] :]] = False  # the builder's cap
    out["msi_cells"] = cells
    out["msi_labels"] = ((rng.random((S, S, s["C"])) < 0.1) & w.map_mask[..., None]).astype(
        np.float32
    )
    if O > 0:
        cur_objs = w.obj_mask[w.t_walk - 1]
        out["mrc_mask"] = cur_objs & (rng.random(O) < 0.3)
        logits = rng.standard_normal((O, s["Cobj"]))
        probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
        out["mrc_probs"] = (probs * cur_objs[:, None]).astype(np.float32)
        out["og_target"] = np.int32(rng.choice(np.flatnonzero(cur_objs)) if cur_objs.any() else -1)


def _dummy_sample(
    s: dict, rng: np.random.Generator, names: set[str], vocab: int, max_step_id: int
) -> dict[str, np.ndarray]:
    """One random sample, step by step in a fixed order (the rng draws follow it)."""
    out: dict[str, np.ndarray] = {}
    w = _Walk()
    _dummy_text(s, rng, vocab, w, out)
    _dummy_panoramas(s, rng, max_step_id, w, out)
    _dummy_topo(s, rng, w, out)
    _dummy_node_geometry(s, rng, w, out)
    _dummy_metric_map(s, rng, w, out)
    if s["O"] > 0:
        _dummy_objects(s, rng, w, out)
    _dummy_targets(s, rng, w, out)
    return {k: v for k, v in out.items() if k in names}


def dummy_batch(
    config, batch_size: int, rng: np.random.Generator | int = 0, tasks=None, targets: bool = True
) -> dict[str, np.ndarray]:
    """Random but valid inputs with consistent masks, ``[batch_size, ...]`` per field.

    Each sample walks 1..T steps (36 real views each), has a stop node, the visited nodes of
    its path (the last one current), ghost nodes seen from 1-2 steps, symmetric distances,
    an adjacent visited node and ghosts in the local action space (two of them sharing a
    cell when there are enough), random observed cells, and targets for the requested tasks.

    Args:
      config: the experiment config.
      batch_size: leading axis size.
      rng: numpy Generator or seed.
      tasks: task names whose targets to include (default ``config.tasks.names``).
      targets: include target fields.

    Returns:
      ``{name: np.ndarray}`` matching :func:`batch_spec` with a leading batch axis.
    """
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    s = sizes(config)
    s["max_cands"] = int(config.maps.max_cands)
    spec = batch_spec(config, tasks, targets)
    names = set(spec)
    vocab = int(config.model.vocab_size)
    samples = [
        _dummy_sample(s, rng, names, vocab, int(config.model.max_action_steps))
        for _ in range(batch_size)
    ]
    out = {}
    for n, sd in spec.items():
        out[n] = np.stack([x[n] for x in samples]).astype(sd.dtype)
        assert out[n].shape[1:] == sd.shape, (n, out[n].shape, sd.shape)
    return out


# the test world's overrides, owned by config/overlays.py (``CONFIG:world=test`` applies them)
TINY_WORLD = common.TEST_WORLD
