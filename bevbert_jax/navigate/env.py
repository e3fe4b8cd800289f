"""The navigation environment: a scan's :class:`~bevbert_jax.world.scenes.NavGraph` plus an
observation store, no simulator (numpy only).

An agent stands on a viewpoint facing a heading. :meth:`NavEnv.observe` returns what it sees
there: the navigable candidates (``graph.candidates(vp, heading)``, graph order), the 36 view
features, the 12 horizon views' grid features and depth, semantics where the store has them,
and for REVERIE configs the objects kept by :func:`bevbert_jax.world.objects.select`.
:meth:`NavEnv.walk` moves along a path of graph edges and gives the trajectory entries
``(vp, heading, elevation)`` of the viewpoints reached, with the heading convention of
:meth:`bevbert_jax.maps.topo.TopoMap.from_path` (``discrete_heading=True``): arriving at ``b``
from ``a`` the agent faces the 30-degree heading of the panorama view of ``a`` that looks at
``b`` (``geometry.view_heading(candidate.view_index)``); staying put keeps the heading;
elevation is always 0.

Bad input raises :class:`~bevbert_jax.errors.DataError` naming what to fix: an episode on an
unknown scan, a path step that is not a graph edge, a viewpoint the store lacks (with the
scan and the store's file or folder), features whose size does not match the config
(``model.view_feat_dim`` / ``model.grid_feat_dim``).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bevbert_jax import batch, geometry
from bevbert_jax.errors import DataError
from bevbert_jax.maps import metric
from bevbert_jax.world import layout
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import scenes as scenes_lib
from bevbert_jax.world.inputs import open_observations
from bevbert_jax.world.scenes import Candidate, NavGraph
from bevbert_jax.world.tokenizers import truncate

CACHE_SIZE = 256  # viewpoints whose arrays are kept (an R2R episode sees ~10-20 panoramas)
REQUIRED_FIELDS = ("view_feats", "grid_feats", "depth")
Trajectory = list[tuple[str, float, float]]


@dataclass(frozen=True)
class Episode:
    """One instruction to follow from its start viewpoint.

    Attributes:
      instr_id: the instruction's id (the submission key).
      scan: Matterport scan id.
      path: the expert path (test splits: the start only).
      heading: start heading in radians (clockwise from +y).
      txt_ids: int32 ``[L]`` token ids padded with the pad id (``L = model.max_text_len``).
      txt_mask: bool ``[L]``, True on the real tokens.
      obj_id: REVERIE target object id (None elsewhere).
      instruction: the text ("" when the file holds only encodings).
    """

    instr_id: str
    scan: str
    path: tuple[str, ...]
    heading: float
    txt_ids: np.ndarray
    txt_mask: np.ndarray
    obj_id: int | None = None
    instruction: str = ""

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str:
        return self.path[-1]


def episodes_from_items(
    items: Sequence[Any], max_len: int, pad_id: int, blind: bool = False
) -> list[Episode]:
    """Episodes of instruction items (:class:`~bevbert_jax.world.instructions.InstrItem`).

    Encodings longer than ``max_len`` are cut with the closing token kept last (as the maps
    builder's ``text.npy``); shorter ones are padded with ``pad_id``. ``blind``: every
    instruction is reduced to its opening and closing tokens (``[CLS] [SEP]``), for the
    instruction-blind baseline agent.
    """
    out = []
    for it in items:
        if not it.path:
            raise DataError(f"instruction {it.instr_id} (scan {it.scan}) has an empty path")
        enc = truncate(list(it.instr_encoding), int(max_len))
        if blind and len(enc) > 2:
            enc = [enc[0], enc[-1]]
        ids = np.full(int(max_len), int(pad_id), np.int32)
        ids[: len(enc)] = enc
        mask = np.arange(int(max_len)) < len(enc)
        out.append(
            Episode(
                instr_id=str(it.instr_id),
                scan=str(it.scan),
                path=tuple(it.path),
                heading=float(it.heading),
                txt_ids=ids,
                txt_mask=mask,
                obj_id=None if it.obj_id is None else int(it.obj_id),
                instruction=str(it.instruction or ""),
            )
        )
    return out


@dataclass
class Observation:
    """What the agent sees standing on ``viewpoint`` facing ``heading``.

    Attributes:
      scan, viewpoint, heading: where it stands (heading in radians).
      position: float64 ``[3]`` camera position.
      candidates: navigable neighbours, ``graph.candidates(viewpoint, heading)`` (graph order).
      view_feats: float32 ``[36, F]`` one feature per panorama view.
      grid_feats: ``[12, G, G, Dg]`` horizon-view patch features, as stored (float16 ok).
      depth: float32 ``[12, G, G]`` planar depth in metres.
      objects: the kept objects (REVERIE, :func:`bevbert_jax.world.objects.select` order),
        else None.
      object_ids: int64 ``[n]`` ids of the kept objects (empty without objects).
      semantics: uint8 ``[12, G, G]`` mpcat40 indices where the store has them, else None.

    The arrays are shared with the environment's cache and read-only; copy before writing.
    """

    scan: str
    viewpoint: str
    heading: float
    position: np.ndarray
    candidates: tuple[Candidate, ...]
    view_feats: np.ndarray
    grid_feats: np.ndarray
    depth: np.ndarray
    objects: Any | None
    object_ids: np.ndarray
    semantics: np.ndarray | None = None


def _store_where(store, scan: str, vp: str) -> str:
    """The file(s)/folder(s) of the store (members of a composite) that lack ``(scan, vp)``."""
    members = getattr(store, "_by_field", None)
    if isinstance(members, Mapping):
        lacking = [f"{f}: {s.path}" for f, s in members.items() if (scan, vp) not in s]
        if lacking:
            return ", ".join(lacking)
    return str(getattr(store, "path", "") or type(store).__name__)


class NavEnv:
    """Navigation graphs + an observation store (+ an object store for REVERIE).

    Args:
      scenes: ``scan -> NavGraph`` (:class:`~bevbert_jax.world.scenes.Scenes` or a dict).
      store: an observation store with ``view_feats``, ``grid_feats`` and ``depth``
        (``semantics`` optional).
      objects: an object store (:mod:`bevbert_jax.world.objects`), or None.
      max_objects: objects kept per viewpoint (0: none, even with a store).
      view_feat_dim: ``model.view_feat_dim``, checked against the store (None: not checked).
      grid_feat_dim: ``model.grid_feat_dim``, checked against the store (None: not checked).
      max_steps: the episode step limit (``agent.max_steps``; None: the caller's).
      cache_size: viewpoints whose arrays are kept in an LRU cache.
    """

    def __init__(
        self,
        scenes,
        store,
        *,
        objects=None,
        max_objects: int = 0,
        view_feat_dim: int | None = None,
        grid_feat_dim: int | None = None,
        max_steps: int | None = None,
        cache_size: int = CACHE_SIZE,
    ):
        self.scenes = scenes
        self.store = store
        self.objects = objects
        self.max_objects = int(max_objects)
        self.view_feat_dim = None if view_feat_dim is None else int(view_feat_dim)
        self.grid_feat_dim = None if grid_feat_dim is None else int(grid_feat_dim)
        self.max_steps = None if max_steps is None else int(max_steps)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[str, str], dict[str, np.ndarray]] = OrderedDict()
        self._missing: dict[str, list[str]] = {}  # scan -> viewpoints the store lacks
        where = getattr(store, "path", "") or type(store).__name__
        fields = store.fields
        missing = [f for f in REQUIRED_FIELDS if f not in fields]
        if missing:
            raise DataError(
                f"observation store {where} has no {', '.join(missing)} (it holds "
                f"{', '.join(fields) or 'nothing'}); the environment needs "
                f"{', '.join(REQUIRED_FIELDS)}: combine stores with open_store({{field: path}})"
            )
        self.fields = [f for f in (*REQUIRED_FIELDS, "semantics") if f in fields]
        for f in ("view_feats", "grid_feats"):
            self._check_shape(f, tuple(fields[f][0]), f"observation store {where}")
        if self.max_objects > 0 and objects is None:
            raise DataError(
                f"max_objects={self.max_objects} but no object store was given; set "
                "--config.data.objects (REVERIE object features)"
            )

    @classmethod
    def from_config(cls, cfg) -> NavEnv:
        """The environment of a config: ``data.connectivity_dir`` / ``data.observations``
        (defaults under ``data.root``, as :mod:`bevbert_jax.world.layout` puts them), the
        object store of :func:`bevbert_jax.world.objects.open_objects` when the batch layout
        has objects, and the feature sizes of ``model``."""
        scenes = scenes_lib.Scenes(layout.connectivity(cfg).get())
        store = open_observations(cfg)
        n_obj = int(batch.sizes(cfg)["O"])
        objs = None
        if n_obj:
            objs = objects_lib.open_objects(cfg)
        max_steps = cfg.agent.max_steps if "agent" in cfg else None
        return cls(
            scenes,
            store,
            objects=objs,
            max_objects=n_obj,
            view_feat_dim=int(cfg.model.view_feat_dim),
            grid_feat_dim=int(cfg.model.grid_feat_dim),
            max_steps=None if max_steps is None else int(max_steps),
        )

    # ---- checks ---------------------------------------------------------------------------
    def _check_shape(self, field: str, shape: tuple[int, ...], where: str) -> None:
        if field == "view_feats":
            want, key = self.view_feat_dim, "model.view_feat_dim"
            ok_rank = len(shape) == 2 and shape[0] == geometry.NUM_VIEWS
            layout = "[36, F]"
        else:
            want, key = self.grid_feat_dim, "model.grid_feat_dim"
            ok_rank = len(shape) == 4 and shape[0] == geometry.NUM_HEADINGS
            layout = "[12, G, G, Dg]"
        if not ok_rank:
            raise DataError(f"{where}: {field} has shape {shape}, expected {layout}")
        if want is not None and shape[-1] != want:
            raise DataError(
                f"{where}: {field} are {shape[-1]}-d but {key}={want}; set {key}="
                f"{shape[-1]} or use features of size {want}"
            )

    def graph(self, scan: str) -> NavGraph:
        """The navigation graph of ``scan``; DataError for an unknown scan."""
        if scan not in self.scenes:
            n = len(self.scenes) if hasattr(self.scenes, "__len__") else "?"
            src = getattr(self.scenes, "directory", None)
            raise DataError(
                f"unknown scan {scan!r}: no navigation graph for it ({n} scans"
                f"{' in ' + str(src) if src is not None else ''})"
            )
        return self.scenes[scan]

    def check_episode(self, ep: Episode) -> None:
        """DataError for an unknown scan, a start that is not a node, or a path step that is
        not a graph edge (naming the instruction, the step and its viewpoints)."""
        where = f"episode {ep.instr_id}"
        if not ep.path:
            raise DataError(f"{where} (scan {ep.scan}) has an empty path")
        try:
            g = self.graph(ep.scan)
        except DataError as e:
            raise DataError(f"{where}: {e}") from None
        for k, a, b in g.bad_steps(ep.path):
            if a == b:
                what = "the start viewpoint" if k == 0 else f"viewpoint {k} of the path"
                raise DataError(
                    f"{where}: {what} {a} is not an included node of scan {ep.scan}"
                    f"{' (' + g.source + ')' if g.source else ''}"
                )
            raise DataError(
                f"{where}: path step {k} {a} -> {b} is not an edge of the navigation graph "
                f"of scan {ep.scan}; fix the path or the connectivity file"
            )

    def missing_viewpoints(self, scan: str) -> list[str]:
        """The graph's viewpoints of ``scan`` that the observation store lacks."""
        return [vp for vp in self.graph(scan).ids if (scan, vp) not in self.store]

    def check_reachable(self, ep: Episode) -> None:
        """DataError if the store lacks a viewpoint the agent can reach from the episode's
        start (naming it, the scan and the store's file or folder), so that a rollout fails
        before it runs the model rather than when it first walks there. The store is
        searched once per scan."""
        if ep.scan not in self._missing:
            self._missing[ep.scan] = self.missing_viewpoints(ep.scan)
        if not self._missing[ep.scan]:
            return
        g = self.graph(ep.scan)
        d = g.distances[g.node(ep.start)]
        reached = [vp for vp in self._missing[ep.scan] if np.isfinite(d[g.node(vp)])]
        if reached:
            vp = reached[0]
            more = f" (and {len(reached) - 1} more)" if len(reached) > 1 else ""
            raise DataError(
                f"episode {ep.instr_id}, scan {ep.scan}: the graph reaches viewpoint {vp}"
                f"{more} but the observation store {_store_where(self.store, ep.scan, vp)} "
                "has no entry for it; add its observations (or fix the connectivity / the store)"
            )

    # ---- observing and moving -------------------------------------------------------------
    def _arrays(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        key = (scan, vp)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        if key not in self.store:
            raise DataError(
                f"scan {scan}: the graph reaches viewpoint {vp} but the observation store "
                f"{_store_where(self.store, scan, vp)} has no entry for it; add its "
                "observations (or fix the connectivity / the store)"
            )
        got = self.store.get(scan, vp, self.fields)
        where = f"observation store {self.store.path}, scan {scan} viewpoint {vp}"
        for f in ("view_feats", "grid_feats"):
            self._check_shape(f, tuple(got[f].shape), where)
        # the jitted map step cannot raise: its inputs are checked here, as build-maps does
        metric.check_observation(got["depth"], got["grid_feats"], f"scan {scan} viewpoint {vp}")
        out = {
            "view_feats": np.asarray(got["view_feats"], np.float32),
            "grid_feats": np.asarray(got["grid_feats"]),
            "depth": np.asarray(got["depth"], np.float32),
        }
        if "semantics" in got:
            out["semantics"] = np.asarray(got["semantics"])
        for a in out.values():
            a.flags.writeable = False
        self._cache[key] = out
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out

    def observe(self, scan: str, vp: str, heading: float) -> Observation:
        """What the agent sees on ``vp`` of ``scan`` facing ``heading`` (radians)."""
        g = self.graph(scan)
        pos = np.array(g.position(vp), dtype=np.float64)
        arr = self._arrays(scan, vp)
        objs, ids = None, np.zeros(0, np.int64)
        if self.objects is not None and self.max_objects > 0:
            allobj = self.objects.get(scan, vp)
            keep = objects_lib.select(allobj, self.max_objects)
            objs = allobj.take(keep)
            ids = np.asarray(objs.ids, np.int64)
        return Observation(
            scan=scan,
            viewpoint=vp,
            heading=float(heading),
            position=pos,
            candidates=tuple(g.candidates(vp, float(heading))),
            view_feats=arr["view_feats"],
            grid_feats=arr["grid_feats"],
            depth=arr["depth"],
            objects=objs,
            object_ids=ids,
            semantics=arr.get("semantics"),
        )

    def reset(self, ep: Episode) -> Observation:
        """Checks the episode and observes its start (start viewpoint, start heading)."""
        self.check_episode(ep)
        return self.observe(ep.scan, ep.start, ep.heading)

    def walk(self, scan: str, vps: Sequence[str], heading: float) -> Trajectory:
        """Moves from ``vps[0]`` through ``vps[1:]``.

        Args:
          scan: scan id.
          vps: the viewpoints, starting where the agent stands; each hop a graph edge (a
            repeated viewpoint stays put).
          heading: the heading at ``vps[0]`` (radians).

        Returns:
          ``[(vp, heading, 0.0)]`` for ``vps[1:]``: the heading on arriving at ``b`` from
          ``a`` is the view heading of ``a``'s candidate that looks at ``b`` (the convention
          of ``TopoMap.from_path``); staying put keeps the heading.
        """
        g = self.graph(scan)
        if not len(vps):
            return []
        g.node(vps[0])
        h = float(heading)
        out: Trajectory = []
        for k, (a, b) in enumerate(zip(vps[:-1], vps[1:])):
            if a != b:
                if b not in g or not g.has_edge(a, b):
                    raise DataError(
                        f"scan {scan}: move {k} {a} -> {b} is not an edge of the navigation "
                        "graph (a planned path must follow graph edges)"
                    )
                cand = next(c for c in g.candidates(a) if c.viewpoint == b)
                h = float(geometry.view_heading(cand.view_index))
            out.append((b, h, 0.0))
        return out
