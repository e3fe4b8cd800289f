"""The agent's jitted model steps: a gradient-free policy step and a replayed episode loss.

The rollout (:mod:`bevbert_jax.navigate.rollout`) is a Python loop that, at each decision step,
updates every episode's topo map on the host and calls :meth:`Policy.step` once for all the
episodes still running. What the step needs is split in two:

*Buffers* (on the device, one row per episode, kept for the whole episode; :meth:`Policy.buffers`)
  ``txt`` [B, L, D] the instruction, encoded once at the start (:meth:`Policy.encode_text`);
  ``tokens`` [B, T, V + O, D] the contextual pano tokens of every step, each panorama encoded
  once, at the step that observed it; ``grid`` [B, T, 12, G, G, Dg], ``depth`` [B, T, 12, G, G]
  and ``pos`` [B, T, 3] the grid features, depth and camera position observed at each step, from
  which the kappa-order metric map of any later step is built on the device.

*Step inputs* (from the host, small; :func:`step_spec`)
  the new panorama (``pano_*`` [b, V, ...], ``obj_*`` [b, O, ...]) and its grid features, depth
  and position, plus the topo map's arrays at this step (``node_*``, ``map_nav``,
  ``map_start_loc_fts``), the buffer steps of the kappa-order nodes (``kappa_idx``,
  ``kappa_mask``) and the agent's pose (``agent_pos``, ``agent_heading``).

The step writes the new panorama's tokens and observations into the buffers at step ``t`` (in
place: the buffers are donated), gathers each node's features from the token buffer, builds
the metric map from the buffered grid features of the kappa-order nodes and scores the
actions. Only the running episodes are computed: their rows are packed into the smallest
bucket (a power of two, or B) that holds them, so a finished episode costs no model time and
the step compiles once per bucket size, never per step.

The episode loss (:meth:`Policy.episode_loss`) *replays* what the rollout recorded: the
instruction and every step's panorama are encoded again (with gradients, dropout on), then a
``lax.scan`` over the steps rebuilds each step's inputs exactly as the rollout's step did and
adds the step's cross-entropy. The scan body is rematerialised (``jax.checkpoint``) and the
panorama encoding too, so the backward pass keeps the recorded inputs and one step's activations
instead of every step's: memory grows with the inputs, not with the activations of the episode.
The scan replays only the labelled (episode, step) rows (:func:`pack_rows`): T chunks of E rows,
the labelled rows first within each data shard, and a chunk without one is skipped
(``lax.cond``); the panoramas are encoded the same way, only the observed ones. Episodes end at
different steps (a teacher episode at its path's end, a student one when it stops), so many of
the E x T rows are padding, which packing skips with the same losses as replaying every step of
every episode (``pack=False``; the measured speed-up is in docs/performance.md, from
``benchmarks/bench_replay.py``). With dropout off, the replay's logits equal the rollout's
(tested), so the loss is the loss of the actions taken.

Differences from the reference: it samples student-forcing actions from the network in train
mode (dropout on); our rollout acts with the eval-mode network and applies dropout in the
replay only.
"""

from __future__ import annotations

import collections
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax import batch as batch_lib
from bevbert_jax import geometry
from bevbert_jax.maps import metric
from bevbert_jax.models.layers import NEG_INF
from bevbert_jax.models.pano import gather_nodes
from bevbert_jax.train.update import make_update_step

IGNORE = -1  # target of a step without a label (padding, finished episodes)

# per-step inputs from the host, with their per-row shapes (letters as in bevbert_jax.batch)
PANO_FIELDS = ("pano_feats", "pano_angles", "pano_nav_types", "pano_mask")
OBJ_FIELDS = ("obj_feats", "obj_angles", "obj_boxes", "obj_mask")
VIEW_FIELDS = PANO_FIELDS + OBJ_FIELDS  # what the panorama encoder reads
OBS_FIELDS = PANO_FIELDS + ("grid", "depth", "pos")
MAP_FIELDS = (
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
    "kappa_idx",
    "kappa_mask",
    "agent_pos",
    "agent_heading",
)


def step_spec(
    cfg, grid_dtype=np.float16, grid_size: int = geometry.GRID
) -> dict[str, tuple[tuple[int, ...], Any]]:
    """``{field: (per-row shape, dtype)}`` of one step's host inputs (obs + map fields)."""
    s = batch_lib.sizes(cfg)
    V, F, A, N, K, S, O = s["V"], s["F"], s["A"], s["N"], s["K"], s["S"], s["O"]  # noqa: E741
    G, Dg = int(grid_size), s["Dg"]
    Kk = int(cfg.maps.max_kappa_nodes)
    h = geometry.NUM_HEADINGS
    spec = dict(
        pano_feats=((V, F), np.float32),
        pano_angles=((V, A), np.float32),
        pano_nav_types=((V,), np.int32),
        pano_mask=((V,), bool),
        grid=((h, G, G, Dg), np.dtype(grid_dtype)),
        depth=((h, G, G), np.float32),
        pos=((3,), np.float32),
        node_view_idx=((N, K), np.int32),
        node_view_w=((N, K), np.float32),
        node_step_ids=((N,), np.int32),
        node_loc_fts=((N, batch_lib.LOC_DIM), np.float32),
        node_mask=((N,), bool),
        node_visited=((N,), bool),
        node_dists=((N, N), np.float32),
        node_cell=((N,), np.int32),
        map_nav=((S, S), bool),
        map_start_loc_fts=((batch_lib.LOC_DIM,), np.float32),
        kappa_idx=((Kk,), np.int32),
        kappa_mask=((Kk,), bool),
        agent_pos=((3,), np.float32),
        agent_heading=((), np.float32),
    )
    if O:
        spec.update(
            obj_feats=((O, s["Fo"]), np.float32),
            obj_angles=((O, A), np.float32),
            obj_boxes=((O, 3), np.float32),
            obj_mask=((O,), bool),
        )
    return spec


def buckets(batch_size: int) -> tuple[int, ...]:
    """Row counts the policy step compiles for: powers of two below ``batch_size``, and it."""
    out, b = [], 1
    while b < batch_size:
        out.append(b)
        b *= 2
    return tuple(out) + (int(batch_size),)


def bucket_for(n: int, batch_size: int) -> int:
    """The smallest bucket that holds ``n`` running episodes."""
    return next(b for b in buckets(batch_size) if b >= n)


# ---- the model stages as functions of a bound module (model.apply(..., method=...)) ----------
def _encode_panos(module, obs: dict, deterministic: bool):
    """Pano tokens [B, T, V + O, D] of panoramas [B, T, V, ...] (feature dropout first).

    A metric-only model without objects has no pano encoder: nothing reads its tokens, so they
    are one zero token per step, [B, T, 1, D]."""
    drop = lambda x: module.feat_drop(x, deterministic=deterministic)
    has_obj = module.has_objects and "obj_feats" in obs
    if not (module.has_topo or module.has_objects):
        return jnp.zeros(obs["pano_feats"].shape[:2] + (1, module.hidden), module.dtype)
    tokens, _ = module.encode_pano(
        drop(obs["pano_feats"]),
        obs["pano_angles"],
        obs["pano_nav_types"],
        obs["pano_mask"],
        drop(obs["obj_feats"]) if has_obj else None,
        obs.get("obj_angles") if has_obj else None,
        obs.get("obj_boxes") if has_obj else None,
        obs.get("obj_mask") if has_obj else None,
        deterministic,
    )
    return tokens


def _navigate(module, txt, txt_mask, tokens, cur, step: dict, map_feats, map_mask, deterministic):
    """Scores of one step from the rows' token buffers [b, T, K, D] and the step's inputs."""
    if module.has_topo:
        node_feats = gather_nodes(tokens, step["node_view_idx"], step["node_view_w"])
    else:
        node_feats = jnp.zeros(step["node_mask"].shape + (module.hidden,), module.dtype)
    obj_embeds = obj_mask = None
    if module.has_objects and "obj_mask" in step:
        cur_tok = jnp.take_along_axis(tokens, cur[:, None, None, None], axis=1)[:, 0]  # [b, K, D]
        v = cur_tok.shape[1] - step["obj_mask"].shape[-1]
        obj_embeds, obj_mask = cur_tok[:, v:], step["obj_mask"]
    feats = module.feat_drop(map_feats, deterministic=deterministic) if module.has_metric else None
    return module.navigate(
        txt,
        txt_mask,
        node_feats,
        step["node_step_ids"],
        step["node_loc_fts"],
        step["node_mask"],
        step["node_visited"],
        step["node_dists"],
        feats,
        step["map_nav"],
        map_mask,
        step["map_start_loc_fts"],
        step["node_cell"],
        obj_embeds,
        obj_mask,
        deterministic,
    )


def _metric_map(geo: metric.MapGeometry, grid, depth, pos, step: dict):
    """The kappa-order metric map [b, S, S, Dg] and its observed cells [b, S, S] of one step,
    from the rows' buffered observations (grid [b, T, 12, G, G, Dg], depth, pos [b, T, 3])."""
    idx = step["kappa_idx"]  # [b, Kk] buffer steps of the kappa-order nodes
    take = lambda a: jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1)
    return _kappa_map(geo, take(grid), take(depth), take(pos), step)


def _kappa_map(geo: metric.MapGeometry, grid, depth, pos, step: dict):
    """:func:`_metric_map` from the kappa-order nodes' observations (grid [b, Kk, 12, G, G, Dg],
    depth [b, Kk, 12, G, G], pos [b, Kk, 3]), already gathered."""
    b, k = step["kappa_idx"].shape
    headings = jnp.broadcast_to(
        jnp.asarray(geometry.MAP_VIEW_HEADINGS, jnp.float32),
        (b, k, len(geometry.MAP_VIEW_HEADINGS)),
    )
    feats, counts = metric.build_metric_maps(
        grid,
        depth,
        headings,
        pos,
        step["agent_pos"],
        step["agent_heading"],
        step["kappa_mask"],
        **geo.splat_kwargs(),
    )
    return jax.lax.stop_gradient(feats), counts > 0


def _split(step: dict):
    obs = {k: step[k] for k in OBS_FIELDS + OBJ_FIELDS if k in step}
    return obs


def cross_entropy(logits, target):
    """Per-row cross-entropy [b] of logits [b, N] (NEG_INF = not choosable) against ``target``
    [b] (:data:`IGNORE` rows, and targets that are not choosable, give 0)."""
    logits = logits.astype(jnp.float32)
    ok = (target >= 0) & (
        jnp.take_along_axis(logits, jnp.maximum(target, 0)[:, None], axis=1)[:, 0] > NEG_INF / 2
    )
    logp = jax.nn.log_softmax(logits, axis=-1)
    picked = jnp.take_along_axis(logp, jnp.maximum(target, 0)[:, None], axis=1)[:, 0]
    return jnp.where(ok, -picked, 0.0), ok


class Policy:
    """The jitted steps of one model and config (each compiled once per shape).

    Args:
      cfg: the fine-tuning config.
      model: :func:`bevbert_jax.models.bevbert.from_config` of it.
      grid_dtype: the observation store's grid-feature dtype (the buffers keep it).
      grid_size: grid cells per view side (G).
    """

    def __init__(self, cfg, model, grid_dtype=np.float16, grid_size: int = geometry.GRID):
        self.cfg, self.model = cfg, model
        self.geometry = metric.MapGeometry.from_config(cfg)
        self.sizes = batch_lib.sizes(cfg)
        self.grid_dtype = np.dtype(grid_dtype)
        self.spec = step_spec(cfg, self.grid_dtype, grid_size)
        self.traces: collections.Counter[str] = collections.Counter()
        self._tok_shape = None
        self._text = jax.jit(self._text_fn)
        self._step = jax.jit(self._step_fn, donate_argnums=(1,))

    # ---- rollout ----------------------------------------------------------------------------
    def buffers(self, batch_size: int, params) -> dict[str, jax.Array]:
        """Zero buffers of ``batch_size`` episode rows (see the module doc)."""
        s = self.sizes
        T = s["T"]
        if self._tok_shape is None:  # one trace of the pano encoder, not one per rollout
            self._tok_shape = jax.eval_shape(
                lambda p: self.model.apply(
                    {"params": p}, self._zero_obs(1, 1), True, method=_encode_panos
                ),
                params,
            )
        tok = self._tok_shape
        spec = self.spec
        out = {
            "tokens": jnp.zeros((batch_size, T) + tok.shape[2:], tok.dtype),
            "grid": jnp.zeros((batch_size, T) + spec["grid"][0], spec["grid"][1]),
            "depth": jnp.zeros((batch_size, T) + spec["depth"][0], np.float32),
            "pos": jnp.zeros((batch_size, T, 3), np.float32),
        }
        return out

    def _zero_obs(self, b: int, t: int) -> dict:
        return {
            k: jnp.zeros((b, t) + self.spec[k][0], self.spec[k][1])
            for k in VIEW_FIELDS
            if k in self.spec
        }

    def _text_fn(self, params, txt_ids, txt_mask):
        self.traces["text"] += 1
        return self.model.apply({"params": params}, txt_ids, txt_mask, True, method="encode_text")

    def encode_text(self, params, txt_ids, txt_mask) -> jax.Array:
        """The instructions [B, L] -> contextual words [B, L, D] (eval mode, once per episode)."""
        return self._text(params, jnp.asarray(txt_ids), jnp.asarray(txt_mask))

    def _step_fn(self, params, bufs, txt, txt_mask, rows, t, step):
        self.traces[f"step/{rows.shape[0]}"] += 1
        model = self.model
        b_all = bufs["tokens"].shape[0]
        p = {"params": params}
        obs = {k: v[:, None] for k, v in _split(step).items()}  # [b, 1, ...]
        tok = model.apply(p, obs, True, method=_encode_panos)[:, 0]  # [b, K, D]
        new = dict(bufs)
        new["tokens"] = (
            bufs["tokens"].at[rows, t].set(tok.astype(bufs["tokens"].dtype), mode="drop")
        )
        for k, src in (("grid", "grid"), ("depth", "depth"), ("pos", "pos")):
            new[k] = bufs[k].at[rows, t].set(step[src].astype(bufs[k].dtype), mode="drop")
        r = jnp.clip(rows, 0, b_all - 1)
        tokens = new["tokens"][r]
        map_feats, map_mask = _metric_map(
            self.geometry, new["grid"][r], new["depth"][r], new["pos"][r], step
        )
        out = model.apply(
            p, txt[r], txt_mask[r], tokens, t, step, map_feats, map_mask, True, method=_navigate
        )
        keep = {k: out[k] for k in ("fused_logits", "gate", "og_logits") if k in out}
        return new, keep

    def step(self, params, bufs, txt, txt_mask, rows, t, step: dict):
        """One decision of the running episodes.

        Args:
          params: model params.
          bufs: :meth:`buffers` (donated: use the returned ones).
          txt, txt_mask: [B, L, D] / [B, L] from :meth:`encode_text`.
          rows: int32 [b] buffer row of each running episode (``B``: a padding row, dropped).
          t: int32 [b] the step index of each row (its number of earlier decisions).
          step: ``{field: [b, ...]}`` of :func:`step_spec` for those rows.

        Returns:
          (buffers, ``{fused_logits [b, N], gate [b] (, og_logits [b, O])}`` float32).
        """
        return self._step(params, bufs, txt, txt_mask, rows, t, step)

    # ---- replayed loss ------------------------------------------------------------------------
    def episode_loss(
        self,
        params,
        episodes: dict,
        rng,
        deterministic: bool = False,
        remat: bool = True,
        pack: bool = True,
        groups: int = 1,
    ):
        """The recorded episodes' loss (see the module doc).

        Args:
          params: model params (differentiated).
          episodes: ``txt_ids``, ``txt_mask`` [E, L]; ``grid``, ``depth``, ``pos`` [E, T, ...]
            (the rollout's buffers); every other field of :func:`step_spec` as [E, T, ...];
            ``target`` [E, T] int32 (the pseudo-label slot; :data:`IGNORE` where no step was
            taken), ``og_target`` [E, T] (REVERIE; IGNORE without a label), ``weight`` [E]
            float32 (the rollout's loss weight). The sum is divided by ``cfg.batch_size`` (the
            episodes of one rollout), as the reference divides by its batch size.
          rng: dropout key.
          deterministic: no dropout (for tests: then the logits are the rollout's).
          remat: rematerialise the panorama encoding and every step (the default); False keeps
            every step's activations for the backward pass, as whole-episode autograd does
            (benchmarks compare the two).
          pack: replay only the labelled (episode, step) rows (the default; see
            :func:`pack_rows`): the scan runs over T chunks of E rows, the labelled rows first,
            and a chunk without one is skipped (``lax.cond``), so the replay costs what the
            labelled steps need, not E x T steps. False replays step by step, every episode at
            every step (the reference for tests; the same loss up to the summation order).
          groups: the data-parallel shards of the E episodes (the mesh's ``data`` axis): rows
            are packed within each shard, so no row leaves its device.

        Returns:
          (loss [], aux dict: ``nav_loss``, ``og_loss``, ``steps`` (labelled steps), ``logits``
          [T, E, N] the replayed fused logits, by step and episode (with ``pack``, zeros at the
          steps of skipped chunks)).
        """
        model, cfg = self.model, self.cfg
        k_txt, k_pano, k_nav = jax.random.split(rng, 3)
        txt = model.apply(
            {"params": params},
            episodes["txt_ids"],
            episodes["txt_mask"],
            deterministic,
            method="encode_text",
            rngs={"dropout": k_txt},
        )
        ckpt = jax.checkpoint if remat else (lambda f: f)
        tokens = self._replay_tokens(params, episodes, k_pano, deterministic, ckpt, pack, groups)
        rows = None
        if pack:
            labelled = (episodes["target"] != IGNORE) | (episodes["og_target"] != IGNORE)
            rows = pack_rows(labelled, groups)
        xs = _replay_inputs(episodes, rows, groups)
        replay = self._replay_chunk(episodes, k_nav, deterministic, pack, groups)

        @ckpt
        def body(params, tokens, txt, x):
            if not pack:
                return replay(params, tokens, txt, x)
            return _if_active(x["active"], lambda: replay(params, tokens, txt, x))

        def scan_fn(carry, x):
            nav, og, n, logits = body(params, tokens, txt, x)
            return (carry[0] + nav, carry[1] + og, carry[2] + n), logits

        (nav, og, n), logits = jax.lax.scan(
            scan_fn, (jnp.zeros(()), jnp.zeros(()), jnp.zeros((), jnp.int32)), xs
        )
        if pack:  # back to [T, E, N] by step and episode
            logits = jnp.swapaxes(_unpacked(logits, rows, groups), 0, 1)
        norm = float(cfg.batch_size)
        loss = (nav + og) / norm
        return loss, dict(nav_loss=nav / norm, og_loss=og / norm, steps=n, logits=logits)

    def _replay_tokens(self, params, episodes: dict, key, deterministic, ckpt, pack, groups):
        """The replay's pano tokens [E, T, K, D] of every recorded step. With ``pack`` only the
        observed panoramas are encoded, chunk by chunk (zeros where a step was not taken)."""
        model = self.model
        obs = {k: episodes[k] for k in VIEW_FIELDS if k in episodes}

        @ckpt
        def encode(params, obs, key):
            return model.apply(
                {"params": params},
                obs,
                deterministic,
                method=_encode_panos,
                rngs={"dropout": key},
            )

        if not (pack and (model.has_topo or model.has_objects)):
            return encode(params, obs, key)  # [E, T, K, D]
        seen = pack_rows(episodes["pano_mask"].any(axis=-1), groups)
        chunks = dict(
            obs={k: _packed(v, seen, groups)[:, :, None] for k, v in obs.items()},
            active=seen["active"],
            chunk=jnp.arange(episodes["target"].shape[1], dtype=jnp.int32),
        )

        def encode_chunk(_, x):  # [E, 1, V, ...] -> [E, K, D]
            run = lambda: encode(params, x["obs"], jax.random.fold_in(key, x["chunk"]))
            return None, _if_active(x["active"], run)[:, 0]

        _, tok = jax.lax.scan(encode_chunk, None, chunks)  # [T, E, K, D] by chunk
        return _unpacked(tok, seen, groups)

    def _replay_chunk(self, episodes: dict, key, deterministic, pack, groups):
        """``(params, tokens, txt, x) -> (nav loss, og loss, labelled rows, fused logits)`` of
        one chunk ``x`` of the scan's inputs (:func:`_replay_inputs`)."""
        model, cfg = self.model, self.cfg
        weight = episodes["weight"].astype(jnp.float32)
        og_weight = float(cfg.agent.og_weight)

        def replay(params, tokens, txt, x):
            cur, (r_txt, r_mask, r_tok, r_w), (map_feats, map_mask) = _row_inputs(
                self.geometry, episodes, tokens, txt, weight, x, pack, groups
            )
            out = model.apply(
                {"params": params},
                r_txt,
                r_mask,
                r_tok,
                cur,
                x["step"],
                map_feats,
                map_mask,
                deterministic,
                method=_navigate,
                rngs={"dropout": jax.random.fold_in(key, x["chunk"])},
            )
            return _row_losses(out, x, r_w, og_weight)

        return replay


def _if_active(active, run):
    """``run()`` where ``active``, else zeros of its shapes (``lax.cond``: a chunk without a
    labelled row costs no model time)."""
    shapes = jax.eval_shape(run)
    skip = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return jax.lax.cond(active, run, skip)


def _replay_inputs(episodes: dict, rows: dict | None, groups: int) -> dict:
    """The replay scan's inputs by chunk: each row's step fields and targets, and with packed
    ``rows`` (:func:`pack_rows`) their episode, step and whether the chunk is active."""
    step_keys = [k for k in MAP_FIELDS if k in episodes]
    if "obj_mask" in episodes:
        step_keys.append("obj_mask")
    if rows is None:  # step by step: chunk t is every episode's step t
        per_row = lambda a: jnp.swapaxes(a, 0, 1)
    else:
        per_row = lambda a: _packed(a, rows, groups)
    xs = dict(
        step={k: per_row(episodes[k]) for k in step_keys},
        target=per_row(episodes["target"]),
        og_target=per_row(episodes["og_target"]),
        chunk=jnp.arange(episodes["target"].shape[1], dtype=jnp.int32),
    )
    if rows is not None:
        xs.update(t=rows["t"], e=rows["e"], active=rows["active"])
    return xs


def _row_inputs(geo, episodes: dict, tokens, txt, weight, x: dict, pack: bool, groups: int):
    """A chunk's rows' step index [E], (text, text mask, tokens, loss weight) and metric map
    (features, observed cells): with ``pack`` each row's own episode's, gathered."""
    step = x["step"]
    if not pack:
        cur = jnp.full((episodes["target"].shape[0],), x["chunk"], jnp.int32)
        maps = _metric_map(geo, episodes["grid"], episodes["depth"], episodes["pos"], step)
        return cur, (txt, episodes["txt_mask"], tokens, weight), maps
    src = x["e"]
    own = lambda a: _take_rows(a, src, groups)
    at_kappa = lambda a: _take_rows(a, src, groups, step["kappa_idx"])
    maps = _kappa_map(
        geo,
        at_kappa(episodes["grid"]),
        at_kappa(episodes["depth"]),
        at_kappa(episodes["pos"]),
        step,
    )
    return x["t"], (own(txt), own(episodes["txt_mask"]), own(tokens), own(weight)), maps


def _row_losses(out: dict, x: dict, weight, og_weight: float):
    """(weighted navigation loss, weighted object-grounding loss, labelled rows, logits)."""
    ce, ok = cross_entropy(out["fused_logits"], x["target"])
    nav = jnp.sum(ce * weight)
    og = jnp.zeros((), jnp.float32)
    if "og_logits" in out:
        oce, _ = cross_entropy(out["og_logits"], x["og_target"])
        og = jnp.sum(oce * weight) * og_weight
    return nav, og, jnp.sum(ok), out["fused_logits"]


def pack_rows(labelled, groups: int = 1) -> dict[str, jax.Array]:
    """The replay's row order: the (episode, step) rows of each of ``groups`` shards of the
    episodes, labelled rows first (each shard's rows in (episode, step) order otherwise).

    Args:
      labelled: bool [E, T], E a multiple of ``groups``.
      groups: shards of the episodes (contiguous, E / groups episodes each).

    Returns:
      ``e``, ``t`` int32 [T, E]: chunk c's row j replays step ``t[c, j]`` of episode
      ``e[c, j]`` (of the same shard as row j); ``active`` bool [T]: the chunk holds a labelled
      row. Chunk c holds the shards' packed rows c * (E / groups) ... (c + 1) * (E / groups) - 1.
    """
    e, t = labelled.shape
    el = e // groups
    flat = labelled.reshape(groups, el * t)
    order = jnp.argsort(~flat, axis=1, stable=True)  # [G, El * T]
    lab = jnp.take_along_axis(flat, order, axis=1)
    src_e = (order // t + (jnp.arange(groups) * el)[:, None]).astype(jnp.int32)
    src_t = (order % t).astype(jnp.int32)
    chunked = lambda a: _chunk_major(a, t)
    return dict(e=chunked(src_e), t=chunked(src_t), active=chunked(lab).any(axis=1))


def _chunk_major(a, t: int):
    """[G, T * El, ...] (each shard's packed rows) -> [T, G * El, ...] (chunks of rows)."""
    g, r = a.shape[:2]
    a = a.reshape((g, t, r // t) + a.shape[2:])
    a = jnp.moveaxis(a, 1, 0)
    return a.reshape((t, r // t * g) + a.shape[3:])


def _by_shard(a, groups: int):
    return a.reshape((groups, a.shape[0] // groups) + a.shape[1:])


def _take_rows(a, src, groups: int, steps=None):
    """Each row's episode ``a[src[j]]`` (``a`` [E, ...], ``src`` [E] global indices into the
    row's own shard), or with ``steps`` [E, K] its steps ``a[src[j], steps[j]]`` [E, K, ...]:
    gathered shard by shard (a batched gather over the data axis, local to each device)."""
    ag = _by_shard(a, groups)
    base = (jnp.arange(groups, dtype=src.dtype) * ag.shape[1])[:, None]
    ig = _by_shard(src, groups) - base
    if steps is None:
        out = jax.vmap(lambda x, i: x[i])(ag, ig)
    else:
        out = jax.vmap(lambda x, i, k: x[i[:, None], k])(ag, ig, _by_shard(steps, groups))
    return out.reshape((a.shape[0],) + out.shape[2:])


def _unpacked(a, rows: dict, groups: int):
    """The inverse of :func:`_packed`: rows [T, E, ...] in the packed order -> [E, T, ...] by
    (episode, step), scattered shard by shard."""
    t, e = a.shape[:2]
    el = e // groups
    ag = jnp.moveaxis(a.reshape((t, groups, el) + a.shape[2:]), 1, 0)  # [G, T, El, ...]
    base = (jnp.arange(groups, dtype=jnp.int32) * el)[:, None, None]
    src_e = jnp.moveaxis(rows["e"].reshape(t, groups, el), 1, 0) - base
    src_t = jnp.moveaxis(rows["t"].reshape(t, groups, el), 1, 0)

    def one(x, i, j):
        return jnp.zeros((el, t) + x.shape[2:], x.dtype).at[i, j].set(x)

    out = jax.vmap(one)(ag, src_e, src_t)  # [G, El, T, ...]
    return out.reshape((e, t) + a.shape[2:])


def _packed(a, rows: dict, groups: int):
    """Per-(episode, step) field ``a`` [E, T, ...] in the packed row order [T, E, ...]."""
    t = a.shape[1]
    ag = _by_shard(a, groups)
    el = ag.shape[1]
    # rows["e"] / ["t"] are chunk-major [T, E]; back to each shard's packed order [G, T * El]
    shard = lambda r: jnp.moveaxis(r.reshape(t, groups, el), 1, 0).reshape(groups, t * el)
    base = (jnp.arange(groups, dtype=jnp.int32) * el)[:, None]
    out = jax.vmap(lambda x, i, j: x[i, j])(ag, shard(rows["e"]) - base, shard(rows["t"]))
    return _chunk_major(out, t)


def make_train_step(policy: Policy, mesh, tx, shardings, schedule):
    """``(state, episodes, rng) -> (state, metrics)``: the replayed loss, its gradient and one
    optimiser update (:func:`bevbert_jax.train.update.make_update_step`, jitted once; ``state``
    donated). Episodes are split over the mesh's data axis; metrics ``loss``, ``nav_loss``,
    ``og_loss``, ``labelled_steps``, ``grad_norm`` and ``lr``."""
    groups = int(mesh.shape["data"])

    def loss_fn(params, episodes, rng):
        loss, aux = policy.episode_loss(params, episodes, rng, groups=groups)
        return loss, {
            "nav_loss": aux["nav_loss"],
            "og_loss": aux["og_loss"],
            "labelled_steps": aux["steps"],
        }

    def count() -> None:
        policy.traces["train"] += 1

    return make_update_step(loss_fn, tx, schedule, mesh, shardings, on_trace=count)
