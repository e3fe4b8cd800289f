"""The BEVBert model: text, panorama, topo map and metric map encoders plus task heads.

``BEVBert`` takes hyper-parameters as fields; :func:`from_config` builds it from a config. One
forward per task computes only what that task's loss uses (paper Sec. 3.3, the reference's
``forward_<task>``):

- ``hsap`` (and fine-tuning navigation): both map encoders on the words, node and cell scores,
  the gate, fused scores (and OG logits when objects are present); the metric encoder's last
  layer runs only on the cells the heads read (``all_cells=True``: on every cell);
- ``mlm``: the words attend to the *unencoded* map inputs through the language side of every
  cross-modal layer (topo + metric, summed), its last layer and the decoder only at
  ``mlm_positions``;
- ``msi``: masked cells zeroed, the metric encoder only, its last layer and the 40-way head
  on the masked cells only (at most ``msi_slots``; the other cells' logits are 0);
- ``mrc`` / ``og`` (REVERIE): the metric encoder with the current step's objects appended.

The three stages the authors run separately are callable alone (eval mode with
``deterministic=True``): :meth:`BEVBert.encode_text`, :meth:`BEVBert.encode_pano` (+
:func:`~bevbert_jax.models.pano.gather_nodes`) and :meth:`BEVBert.navigate`; use them with
``model.apply(params, ..., method=BEVBert.navigate)``.

Map variants (``map_variant``): ``hybrid`` (both), ``topo`` (no metric encoder; the gate is 1),
``metric`` (no topo encoder; the gate is 0 and only the local action space can be chosen).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax import batch as batch_lib
from bevbert_jax import cpu, geometry
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import names as registry
from bevbert_jax.errors import ConfigError
from bevbert_jax.models.heads import MLMHead, gather_cells, hsap_scores
from bevbert_jax.models.layers import NEG_INF, ClsHead, Dropout, key_bias
from bevbert_jax.models.metric_encoder import MetricEncoder
from bevbert_jax.models.pano import PanoEncoder, gather_nodes
from bevbert_jax.models.text import TextEncoder
from bevbert_jax.models.topo_encoder import TopoEncoder


class BEVBert(nn.Module):
    """The BEVBert pre-training / fine-tuning model (see the module doc).

    Param tree: ``text`` (embeddings, layer_i), ``pano``, ``topo``, ``metric``, and heads
    ``global_sap``, ``local_sap``, ``sap_fuse``, ``mlm_head``, ``msi_head``, ``mrc_head``,
    ``og_head`` — each only where the variant and tasks need it.
    """

    vocab_size: int = 30522
    hidden: int = 768
    num_heads: int = 12
    intermediate: int = 3072
    text_layers: int = 9
    pano_layers: int = 2
    topo_layers: int = 4
    metric_layers: int = 4
    max_positions: int = 512
    type_vocab_size: int = 2
    position_offset: int = 0
    view_feat_dim: int = 768
    grid_feat_dim: int = 768
    obj_feat_dim: int = 0
    obj_prob_size: int = 1000
    num_sem_classes: int = 40
    max_action_steps: int = 100
    map_scale: int = 21
    map_variant: str = "hybrid"
    tasks: Sequence[str] = ("mlm", "hsap", "msi")
    use_gasa: bool = True
    gasa_max_dist: float = 30.0
    fusion: str = "dynamic"  # dynamic | fixed
    fusion_rule: str = "paper"  # paper | reference
    mask_unobserved_cells: bool = False
    dropout: float = 0.1
    attention_dropout: float = 0.1
    feat_dropout: float = 0.0
    eps: float = 1e-12
    dtype: jnp.dtype = jnp.float32
    remat: bool = False
    msi_slots: int = 0  # Q of batch.msi_slots: MSI scores that many masked cells (0: every cell)

    # ---- structure ---------------------------------------------------------------------------
    @property
    def has_topo(self) -> bool:
        return self.map_variant in registry.HAS_TOPO

    @property
    def has_metric(self) -> bool:
        return self.map_variant in registry.HAS_METRIC

    @property
    def has_objects(self) -> bool:
        return self.obj_feat_dim > 0

    @property
    def task_set(self) -> frozenset:
        return frozenset(registry.canonical_task(t) for t in self.tasks)

    def setup(self):
        if self.map_variant not in registry.MAP_VARIANTS:
            raise ValueError(
                f"map_variant={self.map_variant!r}; use one of {registry.MAP_VARIANTS}"
            )
        tasks = self.task_set
        lang_side = "mlm" in tasks
        common = dict(
            hidden=self.hidden,
            num_heads=self.num_heads,
            intermediate=self.intermediate,
            dropout=self.dropout,
            eps=self.eps,
            dtype=self.dtype,
            remat=self.remat,
        )
        self.text = TextEncoder(
            self.vocab_size,
            num_layers=self.text_layers,
            max_positions=self.max_positions,
            type_vocab_size=self.type_vocab_size,
            position_offset=self.position_offset,
            attention_dropout=self.attention_dropout,
            **common,
        )
        if self.has_topo or self.has_objects:
            self.pano = PanoEncoder(
                num_layers=self.pano_layers,
                obj_separate_linear=(self.has_objects and self.obj_feat_dim != self.view_feat_dim),
                use_objects=self.has_objects,
                **common,
            )
        if self.has_topo:
            self.topo = TopoEncoder(
                num_layers=self.topo_layers,
                max_action_steps=self.max_action_steps,
                use_gasa=self.use_gasa,
                gasa_max_dist=self.gasa_max_dist,
                lang_side=lang_side,
                attention_dropout=self.attention_dropout,
                **common,
            )
            self.global_sap = ClsHead(self.hidden, 1, self.dtype)
        if self.has_metric:
            self.metric = MetricEncoder(
                num_layers=self.metric_layers,
                map_scale=self.map_scale,
                lang_side=lang_side,
                attention_dropout=self.attention_dropout,
                **common,
            )
            self.local_sap = ClsHead(self.hidden, 1, self.dtype)
            if "msi" in tasks:
                self.msi_head = ClsHead(self.hidden, self.num_sem_classes, self.dtype)
            if self.has_objects:
                self.og_head = ClsHead(self.hidden, 1, self.dtype)
                if "mrc" in tasks:
                    self.mrc_head = ClsHead(self.hidden, self.obj_prob_size, self.dtype)
        if self.has_topo and self.has_metric and self.fusion == "dynamic":
            self.sap_fuse = ClsHead(self.hidden, 1, self.dtype)
        if lang_side:
            self.mlm_head = MLMHead(self.hidden, self.vocab_size, self.eps, self.dtype)
        self.feat_drop = Dropout(self.feat_dropout)

    # ---- stages ------------------------------------------------------------------------------
    def encode_text(
        self, txt_ids: jax.Array, txt_mask: jax.Array, deterministic: bool = True
    ) -> jax.Array:
        """Stage 1: token ids [B, L] int32, mask [B, L] -> contextual words [B, L, D]."""
        return self.text(txt_ids, txt_mask, deterministic)

    def encode_pano(
        self,
        pano_feats,
        pano_angles,
        pano_nav_types,
        pano_mask,
        obj_feats=None,
        obj_angles=None,
        obj_boxes=None,
        obj_mask=None,
        deterministic: bool = True,
    ):
        """Stage 2: every step's panorama -> (tokens [B, T, V + O, D], mask [B, T, V + O]).

        Inputs as in :mod:`bevbert_jax.batch` (``pano_*`` [B, T, V, ...], ``obj_*``
        [B, T, O, ...] or None). Feature dropout is not applied here (see ``__call__``).
        """
        type_embed = self.text.embeddings.type_embedding(1)
        return self.pano(
            pano_feats,
            pano_angles,
            pano_nav_types,
            pano_mask,
            type_embed,
            obj_feats,
            obj_angles,
            obj_boxes,
            obj_mask,
            deterministic,
        )

    def _cell_tokens(self, map_feats, map_nav, map_mask, map_start_loc_fts, obj_embeds, obj_mask):
        cells = self.metric.embed(map_feats, map_nav, map_start_loc_fts)  # [B, S*S, D]
        b, m = cells.shape[:2]
        if self.mask_unobserved_cells:  # centre and candidate cells stay visible
            cell_mask = (map_mask | map_nav).reshape(b, m)
        else:
            cell_mask = jnp.ones((b, m), bool)
        if obj_embeds is not None:
            cells = jnp.concatenate([cells, obj_embeds.astype(cells.dtype)], axis=1)
            cell_mask = jnp.concatenate([cell_mask, obj_mask], axis=1)
        return cells, cell_mask

    def navigate(
        self,
        txt_embeds,
        txt_mask,
        node_feats,
        node_step_ids,
        node_loc_fts,
        node_mask,
        node_visited,
        node_dists,
        map_feats,
        map_nav,
        map_mask,
        map_start_loc_fts,
        node_cell,
        obj_embeds=None,
        obj_mask=None,
        deterministic: bool = True,
        all_cells: bool = False,
    ):
        """Stage 3: navigation scores over given node and cell inputs.

        Args:
          txt_embeds: [B, L, D] from :meth:`encode_text`; txt_mask [B, L].
          node_feats: [B, N, D] node features (:func:`gather_nodes` of :meth:`encode_pano`'s
            tokens; the reference's ``gmap_img_embeds``), zero for the stop node.
          node_step_ids, node_loc_fts, node_mask, node_visited, node_dists, node_cell: as in
            :mod:`bevbert_jax.batch` with a batch axis.
          map_feats [B, S, S, Dg], map_nav [B, S, S], map_mask [B, S, S],
          map_start_loc_fts [B, 7]: the metric map (features already masked for MSI if any).
          obj_embeds: [B, O, D] the current step's object tokens or None; obj_mask [B, O].
          deterministic: no dropout.
          all_cells: also return every cell's output (``cell_embeds``); otherwise the metric
            encoder's last layer runs on the cells the heads read only (the nodes' cells and
            the centre), with the same scores.

        Returns:
          dict with ``global_logits``, ``local_logits``, ``fused_logits`` [B, N] float32
          (NEG_INF where not choosable; see :func:`~bevbert_jax.models.heads.hsap_scores`),
          ``gate`` [B], plus ``node_embeds`` [B, N, D] (topo), ``node_cell_embeds`` [B, N, D]
          (metric: each node's cell, any value outside the local action space),
          ``cell_embeds`` [B, S*S, D] with ``all_cells``, and ``og_logits`` [B, O] /
          ``obj_embeds`` [B, O, D] with objects.
        """
        txt_bias = key_bias(txt_mask)
        out = {}
        nodes = node_cells = centre = None
        if self.has_topo:
            x = self.topo.embed(node_feats, node_step_ids, node_loc_fts)
            nodes = self.topo(txt_embeds, txt_bias, x, node_mask, node_dists, deterministic)
            out["node_embeds"] = nodes
        if self.has_metric:
            tokens, tok_mask = self._cell_tokens(
                map_feats, map_nav, map_mask, map_start_loc_fts, obj_embeds, obj_mask
            )
            s = map_feats.shape[1]
            m, c = s * s, geometry.centre_index(s)
            if all_cells:
                enc = self.metric(txt_embeds, txt_bias, tokens, tok_mask, deterministic)
                out["cell_embeds"] = enc[:, :m]
                node_cells, _ = gather_cells(enc[:, :m], node_cell)
                centre, objs = enc[:, c], enc[:, m:]
            else:
                b, n = node_cell.shape
                read = [jnp.clip(node_cell, 0, m - 1), jnp.full((b, 1), c, node_cell.dtype)]
                if obj_embeds is not None:
                    o = obj_embeds.shape[1]
                    read.append(jnp.broadcast_to(m + jnp.arange(o), (b, o)))
                rows = jnp.concatenate([r.astype(jnp.int32) for r in read], axis=1)
                enc = self.metric(txt_embeds, txt_bias, tokens, tok_mask, deterministic, rows)
                node_cells, centre, objs = enc[:, :n], enc[:, n], enc[:, n + 1 :]
            out["node_cell_embeds"] = node_cells
            if obj_embeds is not None:
                og = self.og_head(objs)[..., 0]
                out["og_logits"] = jnp.where(obj_mask, og, NEG_INF)
                out["obj_embeds"] = objs
        out.update(
            hsap_scores(
                nodes,
                node_cells,
                centre,
                node_cell,
                node_mask,
                node_visited,
                global_head=self.global_sap if self.has_topo else None,
                local_head=self.local_sap if self.has_metric else None,
                fuse_head=self.sap_fuse
                if self.has_topo and self.has_metric and self.fusion == "dynamic"
                else None,
                rule=self.fusion_rule,
            )
        )
        return out

    # ---- helpers over a full batch --------------------------------------------------------
    def _inputs(self, batch, deterministic, zero_cells=None, zero_cur_objs=None):
        """Shared preparation: feature dropout, panorama tokens, node features, objects."""
        drop = lambda x: self.feat_drop(x, deterministic=deterministic)
        has_obj = self.has_objects and "obj_feats" in batch
        need_pano = self.has_topo or has_obj
        prep = {}
        obj_feats = batch.get("obj_feats") if has_obj else None
        if has_obj and zero_cur_objs is not None:  # MRC: hide the masked current objects
            cur = self._cur_step(batch)
            t = obj_feats.shape[1]
            hide = (jnp.arange(t)[None, :, None] == cur[:, None, None]) & zero_cur_objs[:, None]
            obj_feats = jnp.where(hide[..., None], 0.0, obj_feats)
        if need_pano:
            tokens, _ = self.encode_pano(
                drop(batch["pano_feats"]),
                batch["pano_angles"],
                batch["pano_nav_types"],
                batch["pano_mask"],
                drop(obj_feats) if has_obj else None,
                batch.get("obj_angles") if has_obj else None,
                batch.get("obj_boxes") if has_obj else None,
                batch.get("obj_mask") if has_obj else None,
                deterministic,
            )
            if self.has_topo:
                prep["node_feats"] = gather_nodes(
                    tokens, batch["node_view_idx"], batch["node_view_w"]
                )
            if has_obj:
                cur = self._cur_step(batch)
                v = batch["pano_feats"].shape[2]
                step_tok = jnp.take_along_axis(tokens, cur[:, None, None, None], axis=1)[:, 0]
                prep["obj_embeds"] = step_tok[:, v:]
                prep["obj_mask"] = jnp.take_along_axis(
                    batch["obj_mask"], cur[:, None, None], axis=1
                )[:, 0]
        if self.has_metric:
            feats = batch["map_feats"]
            if zero_cells is not None:
                feats = jnp.where(zero_cells[..., None], 0.0, feats)
            prep["map_feats"] = drop(feats)
        return prep

    @staticmethod
    def _cur_step(batch) -> jax.Array:
        """Index of the current step [B]: the current node has the largest visit step."""
        return jnp.maximum(jnp.max(batch["node_step_ids"], axis=1) - 1, 0).astype(jnp.int32)

    def _map_args(self, batch, prep):
        return dict(
            map_feats=prep.get("map_feats", batch.get("map_feats")),
            map_nav=batch["map_nav"],
            map_mask=batch["map_mask"],
            map_start_loc_fts=batch["map_start_loc_fts"],
        )

    # ---- task forwards ------------------------------------------------------------------------
    def __call__(
        self, batch: dict, task: str = "hsap", deterministic: bool = True, all_cells: bool = False
    ) -> dict:
        """One task's forward over a batch laid out as :mod:`bevbert_jax.batch` says.

        Args:
          batch: ``{name: [B, ...] array}``.
          task: ``hsap`` (also fine-tuning navigation; ``sap``/``nav`` are aliases), ``mlm``,
            ``msi`` (``masksem``), ``mrc``, ``og``.
          deterministic: eval mode (no dropout); training needs a 'dropout' rng.
          all_cells: hsap: also every cell's output, ``cell_embeds`` (see :meth:`navigate`).

        Returns:
          hsap: :meth:`navigate`'s dict; mlm: ``mlm_logits`` [B, P, vocab]; msi:
          ``msi_logits`` [B, S, S, C] (0 outside ``msi_cells & map_mask``); mrc:
          ``mrc_logits`` [B, O, C_obj]; og: ``og_logits`` [B, O] — all float32.
        """
        task = registry.canonical_task(task)
        if task == "hsap":
            return self._forward_hsap(batch, deterministic, all_cells)
        if task == "mlm":
            return self._forward_mlm(batch, deterministic)
        if task == "msi":
            return self._forward_msi(batch, deterministic)
        if task in ("mrc", "og"):
            return self._forward_objects(batch, task, deterministic)
        raise ValueError(f"unknown task {task!r}; use one of {registry.TASKS}")

    def _forward_hsap(self, batch, deterministic, all_cells=False):
        txt = self.encode_text(batch["txt_ids"], batch["txt_mask"], deterministic)
        prep = self._inputs(batch, deterministic)
        b, n = batch["node_mask"].shape
        node_feats = prep.get("node_feats", jnp.zeros((b, n, self.hidden), self.dtype))
        return self.navigate(
            txt,
            batch["txt_mask"],
            node_feats,
            batch["node_step_ids"],
            batch["node_loc_fts"],
            batch["node_mask"],
            batch["node_visited"],
            batch["node_dists"],
            node_cell=batch["node_cell"],
            obj_embeds=prep.get("obj_embeds"),
            obj_mask=prep.get("obj_mask"),
            deterministic=deterministic,
            all_cells=all_cells,
            **self._map_args(batch, prep),
        )

    def _forward_mlm(self, batch, deterministic):
        if "mlm" not in self.task_set:
            raise ValueError(
                "the MLM forward needs 'mlm' in the model's tasks (it builds the "
                "language side of the cross-modal layers and the MLM head)"
            )
        txt = self.encode_text(batch["txt_ids"], batch["txt_mask"], deterministic)
        txt_bias = key_bias(batch["txt_mask"])
        prep = self._inputs(batch, deterministic)
        pos = batch["mlm_positions"]  # [B, P]: the last language layer runs on these only
        h = 0.0
        if self.has_topo:
            x = self.topo.embed(prep["node_feats"], batch["node_step_ids"], batch["node_loc_fts"])
            h = h + self.topo.lang(txt, txt_bias, x, batch["node_mask"], deterministic, pos)
        if self.has_metric:
            a = self._map_args(batch, prep)
            tokens, tok_mask = self._cell_tokens(
                a["map_feats"],
                a["map_nav"],
                a["map_mask"],
                a["map_start_loc_fts"],
                prep.get("obj_embeds"),
                prep.get("obj_mask"),
            )
            h = h + self.metric.lang(txt, txt_bias, tokens, tok_mask, deterministic, pos)
        return {"mlm_logits": self.mlm_head(h, self.text.embeddings.attend)}

    def _forward_msi(self, batch, deterministic):
        if not self.has_metric:
            raise ValueError("MSI needs the metric map (map_variant hybrid or metric)")
        txt = self.encode_text(batch["txt_ids"], batch["txt_mask"], deterministic)
        prep = self._inputs(batch, deterministic, zero_cells=batch["msi_cells"])
        a = self._map_args(batch, prep)
        tokens, tok_mask = self._cell_tokens(
            a["map_feats"],
            a["map_nav"],
            a["map_mask"],
            a["map_start_loc_fts"],
            prep.get("obj_embeds"),
            prep.get("obj_mask"),
        )
        b, s = batch["map_feats"].shape[:2]
        m = s * s
        q = self.msi_slots or m
        masked = (batch["msi_cells"] & batch["map_mask"]).reshape(b, m)
        rows = jnp.argsort(~masked, axis=1, stable=True)[:, :q].astype(jnp.int32)  # masked first
        enc = self.metric(
            txt, key_bias(batch["txt_mask"]), tokens, tok_mask, deterministic, rows
        )  # [B, Q, D]: the last layer and the head on the masked cells only
        logits = self.msi_head(enc)
        logits = jnp.where(jnp.take_along_axis(masked, rows, 1)[..., None], logits, 0.0)
        full = jnp.zeros((b, m, logits.shape[-1]), logits.dtype)
        full = full.at[jnp.arange(b)[:, None], rows].set(logits)
        return {"msi_logits": full.reshape(b, s, s, -1)}

    def _forward_objects(self, batch, task, deterministic):
        if not (self.has_objects and self.has_metric):
            raise ValueError(f"{task} needs objects (model.obj_feat_dim > 0) and the metric map")
        txt = self.encode_text(batch["txt_ids"], batch["txt_mask"], deterministic)
        prep = self._inputs(
            batch, deterministic, zero_cur_objs=batch["mrc_mask"] if task == "mrc" else None
        )
        a = self._map_args(batch, prep)
        tokens, tok_mask = self._cell_tokens(
            a["map_feats"],
            a["map_nav"],
            a["map_mask"],
            a["map_start_loc_fts"],
            prep["obj_embeds"],
            prep["obj_mask"],
        )
        enc = self.metric(txt, key_bias(batch["txt_mask"]), tokens, tok_mask, deterministic)
        m = batch["map_feats"].shape[1] * batch["map_feats"].shape[2]
        objs = enc[:, m:]
        if task == "mrc":
            return {"mrc_logits": self.mrc_head(objs)}
        return {"og_logits": jnp.where(prep["obj_mask"], self.og_head(objs)[..., 0], NEG_INF)}


def from_config(config, tasks: Sequence[str] | None = None, dtype: str | None = None) -> BEVBert:
    """Builds :class:`BEVBert` from a config's ``model`` (and ``maps``/``tasks``) groups.

    Args:
      config: the experiment config.
      tasks: override ``config.tasks.names`` (decides the language side and heads).
      dtype: override ``config.model.dtype``.
    """
    m = config.model
    tasks = tuple(config.tasks.names if tasks is None else tasks)
    problems = config_checks.model_problems(config, tasks)
    if problems:
        raise ConfigError("invalid model config:\n  " + "\n  ".join(problems))
    bf16 = (dtype or m.dtype) == "bfloat16"
    if bf16:
        cpu.warn_slow_bf16(jax.default_backend())
    return BEVBert(
        vocab_size=int(m.vocab_size),
        hidden=int(m.hidden_size),
        num_heads=int(m.num_heads),
        intermediate=int(m.intermediate_size),
        text_layers=int(m.text_layers),
        pano_layers=int(m.pano_layers),
        topo_layers=int(m.topo_layers),
        metric_layers=int(m.metric_layers),
        max_positions=int(m.max_position_embeddings),
        type_vocab_size=int(m.type_vocab_size),
        position_offset=int(m.text_position_offset),
        view_feat_dim=int(m.view_feat_dim),
        grid_feat_dim=int(m.grid_feat_dim),
        obj_feat_dim=int(m.obj_feat_dim),
        obj_prob_size=int(m.obj_prob_size),
        num_sem_classes=int(m.num_sem_classes),
        max_action_steps=int(m.max_action_steps),
        map_scale=int(m.map_scale),
        map_variant=str(m.map_variant),
        tasks=tasks,
        use_gasa=bool(m.gasa),
        gasa_max_dist=float(m.gasa_max_dist),
        fusion=str(m.fusion),
        fusion_rule=str(m.hsap_fusion_rule),
        mask_unobserved_cells=bool(m.mask_unobserved_cells),
        dropout=float(m.dropout),
        attention_dropout=float(m.attention_dropout),
        feat_dropout=float(m.feat_dropout),
        eps=float(m.layer_norm_eps),
        dtype=jnp.bfloat16 if bf16 else jnp.float32,
        remat=bool(m.remat),
        msi_slots=batch_lib.sizes(config)["Q"],
    )


def init_batch(config, batch_size: int = 1, tasks: Sequence[str] | None = None) -> dict:
    """Zero inputs of the config's layout (for ``init`` / ``eval_shape``), ``[batch_size, ...]``."""
    spec = batch_lib.batch_spec(config, tasks=tasks)
    return {k: jnp.zeros((batch_size,) + v.shape, v.dtype) for k, v in spec.items()}


def init_params(model: BEVBert, config, rng: jax.Array, tasks: Sequence[str] | None = None):
    """Initialises every parameter (all tasks' paths are traced once so each head exists)."""
    tasks = tuple(model.tasks if tasks is None else tasks)
    example = init_batch(config, 1, tasks=_batch_tasks(tasks))

    def run_all(module, batch):
        outs = {}
        for t in _init_tasks(module):
            outs[t] = module(batch, t, True)
        return outs

    return nn.init(run_all, model)({"params": rng}, example)["params"]


def _batch_tasks(tasks):
    return tuple({registry.canonical_task(t) for t in tasks} | {"hsap"})


def _init_tasks(module: BEVBert) -> list[str]:
    ts = module.task_set
    out = ["hsap"]
    if "mlm" in ts:
        out.append("mlm")
    if "msi" in ts and module.has_metric:
        out.append("msi")
    if "mrc" in ts and module.has_objects and module.has_metric:
        out.append("mrc")
    return out


def param_shapes(model: BEVBert, config):
    """Parameter ShapeDtypeStructs via ``jax.eval_shape`` (no allocation, no FLOPs)."""
    return jax.eval_shape(lambda k: init_params(model, config, k), jax.random.key(0))
