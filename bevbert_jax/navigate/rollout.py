"""The rollout: a Python loop over decision steps with one jitted policy step per step.

Each step, for every episode still running: observe the panorama where the agent stands
(:meth:`NavEnv.observe`), add it to the episode's online topo map (:meth:`TopoMap.step`: new
ghosts, the visit, running means as index/weight tables), compute the pseudo label when there is
a goal, then one :meth:`Policy.step` scores the actions of all running episodes at once (the
metric map is built there, on the device). The action is the label (teacher forcing), a sample
of the fused scores or their argmax; a chosen node that is not adjacent is reached along the
shortest path on the agent's graph (:meth:`TopoMap.plan`). An episode ends when it chooses the
stop node, when only the stop node is left to choose (everything seen was visited) or after
``agent.max_steps`` decisions; a training rollout (``teacher`` / ``sample``) also ends when the
agent stands on the goal, whatever it chose (the reference's rule: its label there is stop, and
no label then teaches walking past the goal; ``agent.oracle_stop=False`` lets a sampled walk go
past, and past it the goal-oriented label is stop when ``agent.stop_at_best`` would take the
agent back); with ``agent.stop_at_best`` (the reference's
behaviour) it then moves to the visited node with the highest stop probability. Finished
episodes leave the policy step's batch.

With ``record=True`` the rollout keeps what each step saw (:func:`policy.step_spec` fields,
the labels) for :meth:`Policy.episode_loss`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bevbert_jax import batch as batch_lib
from bevbert_jax import geometry
from bevbert_jax.config import names as registry
from bevbert_jax.errors import DataError
from bevbert_jax.maps.topo import STOP, TopoMap, pano_fields, topo_kwargs
from bevbert_jax.navigate import experts
from bevbert_jax.navigate.policy import IGNORE, Policy, bucket_for

MODES = ("teacher", "sample", "argmax")


@dataclass
class _Running:
    """One episode's host state during a rollout."""

    ep: Any  # navigate.env.Episode
    graph: Any
    topo: TopoMap
    vp: str
    heading: float
    trajectory: list = field(default_factory=list)  # [(vp, heading, elevation)]
    decisions: list = field(default_factory=list)
    stop_probs: dict = field(default_factory=dict)
    og_pred: dict = field(default_factory=dict)  # vp -> predicted object id there
    done: bool = False
    stop_reason: str = ""
    obj_ids: np.ndarray | None = None  # the current step's kept object ids


@dataclass
class Recording:
    """What a rollout recorded for the replayed loss: host arrays ``[B, T, ...]`` and the
    device buffers holding the observations (``grid``, ``depth``, ``pos``)."""

    host: dict[str, np.ndarray]
    bufs: dict[str, Any]
    logits: np.ndarray  # [B, T, N] the fused scores the rollout acted on (NEG_INF: not taken)

    def episodes(self, weight: float) -> dict[str, Any]:
        """The :meth:`Policy.episode_loss` input of this rollout with loss weight ``weight``."""
        out = dict(self.host)
        for k in ("grid", "depth", "pos"):
            out[k] = self.bufs[k]
        n = out["target"].shape[0]
        out["weight"] = np.full(n, float(weight), np.float32) * self.host["row_used"]
        out.pop("row_used")
        return out


def choosable(arrays: dict[str, np.ndarray], map_variant: str) -> np.ndarray:
    """The slots the fused scores can choose [N]: the stop node and every ghost (visited nodes
    are masked); the metric-only variant only its local action space (see models/heads.py)."""
    ok = arrays["node_mask"] & ~arrays["node_visited"]
    if map_variant not in registry.HAS_TOPO:
        ok &= arrays["node_cell"] >= 0
    return ok


def _objects_fields(obs, cfg, heading: float, sizes) -> dict[str, np.ndarray]:
    O, Fo, A = sizes["O"], sizes["Fo"], sizes["A"]  # noqa: E741
    feats = np.zeros((O, Fo), np.float32)
    angles = np.zeros((O, A), np.float32)
    boxes = np.zeros((O, 3), np.float32)
    mask = np.zeros(O, bool)
    objs = obs.objects
    n = 0 if objs is None else len(objs)
    if n:
        h = objs.headings.astype(np.float64)
        if str(cfg.maps.view_angle_frame) == "agent":
            h = h - float(heading)
        angles[:n] = geometry.angle_features(geometry.wrap_angle(h), objs.elevations, A)
        feats[:n] = objs.feats
        boxes[:n] = objs.boxes()
        mask[:n] = True
    return dict(obj_feats=feats, obj_angles=angles, obj_boxes=boxes, obj_mask=mask)


def step_inputs(cfg, topo: TopoMap, obs, sizes: dict[str, int]) -> dict[str, np.ndarray]:
    """The host inputs of one step (:func:`policy.step_spec` fields) for a map that has just
    taken the step of observation ``obs``."""
    V, F, A = sizes["V"], sizes["F"], sizes["A"]
    a = topo.arrays()
    h, e, nav = topo.pano_directions()
    pf = pano_fields(
        h[-1:], e[-1:], nav[-1:], [topo.heading], 1, V, str(cfg.maps.view_angle_frame), A
    )
    vf = np.asarray(obs.view_feats, np.float32)
    pano = np.zeros((V, F), np.float32)
    pano[: geometry.NUM_VIEWS] = vf
    kk = int(cfg.maps.max_kappa_nodes)
    kvps = topo.kappa_nodes(int(cfg.maps.kappa), kk)
    idx = np.array([topo.last_step[topo.slot[v]] for v in kvps], np.int32)
    kidx = np.full(kk, idx[0], np.int32)
    kidx[: len(idx)] = idx
    kmask = np.arange(kk) < len(idx)
    out = dict(
        pano_feats=pano,
        pano_angles=pf["pano_angles"][0],
        pano_nav_types=pf["pano_nav_types"][0],
        pano_mask=pf["pano_mask"][0],
        grid=obs.grid_feats,
        depth=np.asarray(obs.depth, np.float32),
        pos=np.asarray(obs.position, np.float32),
        kappa_idx=kidx,
        kappa_mask=kmask,
        agent_pos=np.asarray(topo.positions[topo.current], np.float32),
        agent_heading=np.float32(topo.heading),
    )
    for k in (
        "node_view_idx",
        "node_view_w",
        "node_step_ids",
        "node_loc_fts",
        "node_mask",
        "node_visited",
        "node_dists",
        "node_cell",
        "map_nav",
        "map_start_loc_fts",
    ):
        out[k] = a[k]
    if sizes["O"]:
        out.update(_objects_fields(obs, cfg, topo.heading, sizes))
    return out, a


def _softmax(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    z = np.exp(x - x.max())
    return z / z.sum()


def rollout(
    policy: Policy,
    params,
    env,
    episodes,
    *,
    mode: str = "argmax",
    rng=None,
    record: bool = False,
    batch_size: int | None = None,
    teacher_scores: bool = False,
) -> tuple[list[dict[str, Any]], Recording | None]:
    """Runs a batch of episodes to their end.

    Args:
      policy: the jitted steps (:class:`Policy`).
      params: model params.
      env: :class:`bevbert_jax.navigate.env.NavEnv`.
      episodes: at most ``batch_size`` :class:`~bevbert_jax.navigate.env.Episode`.
      mode: ``teacher`` (act on the labels: the expert path's next node while the agent is on
        it, the reference's imitation learning, else the expert's), ``sample`` or ``argmax``
        (the fused scores; labelled by the expert of ``agent.expert`` when recording).
      rng: for ``sample``: a numpy generator, or one per episode (then an episode's actions do
        not depend on which other episodes share its rollout, e.g. across processes).
      record: keep the inputs and labels for :meth:`Policy.episode_loss` (needs expert paths).
      batch_size: buffer rows (default ``cfg.batch_size``); fewer episodes leave rows unused.
      teacher_scores: in ``teacher`` mode, run the policy step anyway (its scores fill
        ``Recording.logits`` and the stop probabilities). Off by default: the teacher's actions
        need no model, so the rollout only records (host work, no model time).

    Returns:
      (episode logs (the show-episode format: trajectory, decisions, map, ...), a
      :class:`Recording` or None).
    """
    if mode not in MODES:
        raise ValueError(f"mode={mode!r}; use one of {MODES}")
    cfg = policy.cfg
    sizes = batch_lib.sizes(cfg)
    B = int(batch_size or cfg.batch_size)
    if len(episodes) > B:
        raise ValueError(f"{len(episodes)} episodes for {B} rows")
    st = _Settings(
        cfg=cfg,
        sizes=sizes,
        mode=mode,
        rngs=_generators(mode, rng, episodes),
        record=record,
        need_labels=record or mode == "teacher",
        use_model=mode != "teacher" or teacher_scores,
    )
    _check_episodes(env, episodes, st.need_labels)
    txt_ids, txt_mask = _texts(episodes, B, sizes["L"])
    txt = policy.encode_text(params, txt_ids, txt_mask) if st.use_model else None
    bufs = policy.buffers(B, params) if st.use_model else _host_buffers(policy, B, sizes["T"])
    run = _start(env, episodes, cfg)
    host, seen_logits = None, None
    if record:
        host = _recording(policy, B, sizes["T"], txt_ids, txt_mask, len(episodes))
        seen_logits = np.full((B, sizes["T"], sizes["N"]), -np.inf, np.float32)
    step_arrays: dict[int, dict[str, np.ndarray]] = {}
    for t in range(st.max_steps):
        active = [i for i, r in enumerate(run) if not r.done]
        if not active:
            break
        b = bucket_for(len(active), B)
        rows = np.full(b, B, np.int32)
        rows[: len(active)] = active
        arrays = _bucket_arrays(step_arrays, b, len(active), policy.spec)
        labels, masks = _observe(env, run, active, t, arrays, host, st)
        out = None
        if st.use_model:
            bufs, out = policy.step(
                params, bufs, txt, txt_mask, rows, np.full(b, t, np.int32), arrays
            )
            out = {k: np.asarray(v) for k, v in out.items()}
        else:
            for j, i in enumerate(active):
                for k in ("grid", "depth", "pos"):
                    bufs[k][i, t] = arrays[k][j]
        _act(env, run, active, t, out, labels, masks, seen_logits, st)
    for r in run:
        if not r.done:  # pragma: no cover - every path above ends by max_steps
            _finish(env, r, "max_steps", stop_at_best=False)
    logs = [_episode_log(r) for r in run]
    return logs, (Recording(host, bufs, seen_logits) if record else None)


@dataclass(frozen=True)
class _Settings:
    """What every step of one rollout reads."""

    cfg: Any
    sizes: dict[str, int]
    mode: str
    rngs: list
    record: bool
    need_labels: bool  # recording, or acting on the labels
    use_model: bool  # the policy step runs (not a teacher rollout without scores)

    @property
    def max_steps(self) -> int:
        return int(self.cfg.agent.max_steps)


def _generators(mode: str, rng, episodes) -> list:
    if mode == "sample" and rng is None:
        raise ValueError("mode='sample' needs rng")
    rngs = list(rng) if isinstance(rng, (list, tuple)) else [rng] * len(episodes)
    if len(rngs) != len(episodes):
        raise ValueError(f"{len(rngs)} generators for {len(episodes)} episodes")
    return rngs


def _check_episodes(env, episodes, need_labels: bool) -> None:
    for ep in episodes:  # bad episodes and stores fail before any model call
        env.check_episode(ep)
        env.check_reachable(ep)
        if need_labels and len(ep.path) < 1:
            raise DataError(f"episode {ep.instr_id} has no expert path to learn from")


def _texts(episodes, B: int, L: int) -> tuple[np.ndarray, np.ndarray]:
    txt_ids = np.zeros((B, L), np.int32)
    txt_mask = np.zeros((B, L), bool)
    for i, ep in enumerate(episodes):
        txt_ids[i], txt_mask[i] = ep.txt_ids[:L], ep.txt_mask[:L]
    return txt_ids, txt_mask


def _host_buffers(policy: Policy, B: int, T: int) -> dict[str, np.ndarray]:
    """The observations the replay reads, kept on the host (no model in the rollout)."""
    return {
        k: np.zeros((B, T) + policy.spec[k][0], policy.spec[k][1]) for k in ("grid", "depth", "pos")
    }


def _start(env, episodes, cfg) -> list[_Running]:
    run: list[_Running] = []
    kw = topo_kwargs(cfg)
    for ep in episodes:
        g = env.graph(ep.scan)
        r = _Running(ep, g, TopoMap(graph=g, **kw), ep.start, float(ep.heading))
        r.trajectory.append((ep.start, float(ep.heading), 0.0))
        run.append(r)
    return run


def _recording(policy: Policy, B: int, T: int, txt_ids, txt_mask, n: int) -> dict:
    """The host arrays ``[B, T, ...]`` a recording rollout fills (observations aside)."""
    host = {
        k: np.zeros((B, T) + shape, dtype)
        for k, (shape, dtype) in policy.spec.items()
        if k not in ("grid", "depth", "pos")
    }
    host["target"] = np.full((B, T), IGNORE, np.int32)
    host["og_target"] = np.full((B, T), IGNORE, np.int32)
    host["txt_ids"], host["txt_mask"] = txt_ids, txt_mask
    host["row_used"] = (np.arange(B) < n).astype(np.float32)
    return host


def _bucket_arrays(step_arrays: dict, b: int, n_active: int, spec) -> dict[str, np.ndarray]:
    """The host inputs of bucket ``b``, reused by its later steps (no realloc: the grid alone is
    b x 3.6 MB at the full sizes); running rows are rewritten, the padding rows zeroed."""
    arrays = step_arrays.get(b)
    if arrays is None:
        arrays = step_arrays[b] = {
            k: np.zeros((b,) + shape, dtype) for k, (shape, dtype) in spec.items()
        }
    else:
        for v in arrays.values():
            v[n_active:] = 0
    return arrays


def _observe(env, run, active, t: int, arrays, host, st: _Settings):
    """Each running episode observes and maps its step into row ``j`` of ``arrays``; returns
    the labels (when needed) and the choosable slots, by episode."""
    labels, masks = {}, {}
    for j, i in enumerate(active):
        r = run[i]
        obs = env.observe(r.ep.scan, r.vp, r.heading)
        r.obj_ids = getattr(obs, "object_ids", None)
        n_obj = 0 if obs.objects is None else len(obs.objects)
        r.topo.step(r.vp, r.heading, obs.candidates, num_objects=n_obj)
        r.decisions.append(r.vp)
        inputs, a = step_inputs(st.cfg, r.topo, obs, st.sizes)
        for k, v in inputs.items():
            arrays[k][j] = v
        ok = choosable(a, str(st.cfg.model.map_variant))
        masks[i] = ok
        if st.need_labels:
            labels[i] = _label(r, t, ok, st)
        if st.record:
            _record_step(host, i, t, inputs, labels[i], r, st.sizes)
    return labels, masks


def _label(r: _Running, t: int, ok: np.ndarray, st: _Settings) -> int:
    label = -1
    if st.mode == "teacher":  # imitation: the next node of the expert path
        label = experts.path_target(r.topo, r.ep.path, t, ok)
    if label < 0 and str(st.cfg.agent.expert) == "fidelity":
        walked = [s[0] for s in r.trajectory]
        label = experts.fidelity_target(r.topo, r.graph, walked, r.ep.path, ok)
    elif label < 0:
        # past the goal (only without the oracle stop), stopping sends a stop_at_best agent back
        past = not st.cfg.agent.oracle_stop and bool(st.cfg.agent.stop_at_best)
        label = experts.goal_target(r.topo, r.graph, r.ep.goal, ok, past_goal_stop=past)
    return int(label)


def _record_step(host, i: int, t: int, inputs, label: int, r: _Running, sizes) -> None:
    for k, v in inputs.items():
        if k in host:
            host[k][i, t] = v
    host["target"][i, t] = label
    if sizes["O"] and r.ep.obj_id is not None and r.obj_ids is not None:
        hit = np.flatnonzero(np.asarray(r.obj_ids) == int(r.ep.obj_id))
        host["og_target"][i, t] = int(hit[0]) if hit.size else IGNORE


def _act(env, run, active, t: int, out, labels, masks, seen_logits, st: _Settings) -> None:
    """Each running episode takes its action: a move, or the end of its episode."""
    max_steps = st.max_steps
    for j, i in enumerate(active):
        r = run[i]
        if st.use_model:
            if st.record:
                seen_logits[i, t] = out["fused_logits"][j]
            probs = _softmax(out["fused_logits"][j])
            r.stop_probs[r.vp] = float(probs[STOP])
            if "og_logits" in out and r.obj_ids is not None and len(r.obj_ids):
                k = int(np.argmax(out["og_logits"][j][: len(r.obj_ids)]))
                r.og_pred[r.vp] = int(r.obj_ids[k])
        if st.mode == "teacher":
            action = labels[i]
        elif st.mode == "sample":
            action = int(st.rngs[i].choice(len(probs), p=probs))
        else:
            action = int(np.argmax(out["fused_logits"][j]))
        only_stop = int(masks[i].sum()) <= 1
        # the reference's oracle stop: a training rollout ends on the goal whatever the action
        # (the label there is stop), so no label teaches walking past it; off, the walk goes on
        oracle = st.mode == "teacher" or bool(st.cfg.agent.oracle_stop)
        at_goal = oracle and st.mode != "argmax" and len(r.ep.path) > 1 and r.vp == r.ep.goal
        if at_goal:
            action = STOP
        if action == STOP or t == max_steps - 1 or only_stop:
            reason = (
                "stop"
                if action == STOP and not only_stop
                else ("no_ghosts" if only_stop else "max_steps")
            )
            stop_at_best = bool(st.cfg.agent.stop_at_best) and st.mode != "teacher"
            _finish(env, r, reason, stop_at_best=stop_at_best)
            continue
        _move(env, r, action)


def _move(env, r: _Running, slot: int) -> None:
    path = r.topo.plan(int(slot))
    if not path:
        return
    walked = env.walk(r.ep.scan, [r.vp] + list(path), r.heading)
    r.trajectory.extend(walked)
    r.vp, r.heading = walked[-1][0], float(walked[-1][1])


def _finish(env, r: _Running, reason: str, stop_at_best: bool) -> None:
    if stop_at_best and r.stop_probs:
        best = max(r.stop_probs, key=lambda v: r.stop_probs[v])
        if best != r.vp:
            _move(env, r, r.topo.slot[best])
    r.done, r.stop_reason = True, reason


def _episode_log(r: _Running) -> dict[str, Any]:
    topo = r.topo
    visited = set(topo.visited())
    nodes = [
        {
            "vp": topo.vps[s],
            "position": [float(x) for x in topo.positions[s]],
            "kind": "visited" if s in visited else "ghost",
        }
        for s in range(1, topo.num_nodes)
    ]
    edges = [[topo.vps[a], topo.vps[b]] for a, b in sorted(topo.edges)]
    pred = r.og_pred.get(r.vp) if r.og_pred or r.obj_ids is not None else None
    return {
        "instr_id": r.ep.instr_id,
        "scan": r.ep.scan,
        "instruction": r.ep.instruction,
        "trajectory": [[v, float(h), float(e)] for v, h, e in r.trajectory],
        "decisions": list(r.decisions),
        "stop_reason": r.stop_reason,
        "pred_obj_id": None if pred is None else int(pred),
        "nodes": nodes,
        "edges": edges,
        "expert_path": list(r.ep.path) if len(r.ep.path) > 1 else [],
        "stop_probs": {k: float(v) for k, v in r.stop_probs.items()},
    }
