"""Offline map builder: every training sample's topo map and metric-map inputs, in shards.

What a sample is
  One instruction x one prefix of its expert path: for a path of ``L`` viewpoints, prefixes
  ``t = 0 .. L - 1`` (the agent stands on ``path[t]`` having walked ``path[: t + 1]``). The
  reference's pre-training draws, per task, the full path (MLM; HSAP's 'pos' samples, target
  stop) or an earlier prefix (HSAP's 'neg_in_gt_path' samples, target the next expert node), so
  every prefix is built once and ``samples.npy`` carries ``t`` and ``L`` for each sample so a
  task can pick ``t == L - 1`` (MLM) or any ``t`` (HSAP, MSI).

What is materialised (the choice, and its sizes)
  Instructions that share a path (R2R has 3 per path) share its *records*: one record per
  (scan, path, start heading, t). A record holds the finished topo-map arrays in compact
  dtypes, unpadded (node tables, 7-d location features, GASA distances, local-action cells,
  step ids, per-step view directions and candidate types, HSAP targets), the egocentric cell of
  every grid point of the kappa-order nodes (``int16 [k, 12, 14, 14]``, ``S * S`` = dropped),
  computed from depth and poses, and the finished metric map of its occupied cells: their ids
  (``map_cells``), the per-cell mean of the grid features (``map_cell_feats``, float32, so a
  sample is the one the loader averaged before maps held it) and the MSI labels as 40 packed bits
  (``map_cell_labels``). View features stay in the observation store, stored once; the loader
  scatters the map and pads everything to the batch layout of :mod:`bevbert_jax.batch`.

  The map is finished here because averaging the kappa nodes' grids per sample made the loader
  too slow to feed an accelerator at the authors' sizes (1.1 MiB per record buys ~3x the
  samples per core: docs/performance.md). ``maps.metric_in_records=False`` keeps records at
  ~12 KiB and lets the loader average the grids instead, for a dataset whose records would not
  fit the disk (Prevalent's ~1M instructions).

Layout of a maps folder (one folder per split)
  ``manifest.json`` (format, version, config hash, plan hash, sizes, the sizes the data needs
  (``data_sizes``: longest path, most nodes, most candidates), counts, finished shards with
  their size and SHA-256, the side files' sizes and SHA-256, the observation store's
  fingerprint, ``complete``), ``records-00000.array_record`` ... (ArrayRecord, one
  msgpack-encoded dict of numpy arrays per record, ``shard_size`` records per shard),
  ``samples.npy`` ``int32 [M, 4]`` = (instruction, record, t, L), ``text.npy``
  ``int32 [I, L]`` + ``text_len.npy`` ``[I]``, ``instr_ids.json``.

Resumable and never half-written
  The plan (records and their order) is a pure function of the inputs, so shard ``k`` always
  holds the same records. Each shard is written to ``*.tmp``, fsynced and renamed; the manifest
  is rewritten (atomically) after each finished shard, and ``complete`` is set last. A rerun
  with the same config and inputs skips the finished shards that are intact and rebuilds
  exactly the ones that are missing, truncated or corrupt (checked against the recorded
  checksums); a different config or observation store is refused (use another ``--out`` or
  ``--overwrite``, which deletes only the files build-maps wrote; a folder holding other files
  is refused). Bad input (a viewpoint without depth, NaN depth,
  a camera pose that is not rigid, a path step that is not a graph edge) raises DataError
  naming scan and viewpoint before the shard being written is renamed, so no corrupt shard
  is left behind.

Reading is :mod:`bevbert_jax.maps.dataset` (:func:`~bevbert_jax.maps.dataset.open_maps`: a
random-access dataset, ``ds[i]`` -> dict of numpy arrays matching
:func:`bevbert_jax.batch.batch_spec` minus the random MLM / MSI / MRC masks, also a grain
``RandomAccessDataSource``).

REVERIE objects (configs with ``model.obj_feat_dim > 0``)
  An object store (:mod:`bevbert_jax.world.objects`; ``data.objects``, the authors' HDF5
  layout) gives the objects seen from each viewpoint. A record keeps, per walked step, up to
  ``model.max_objects`` of them chosen by :func:`bevbert_jax.world.objects.select` (largest box
  first): ``obj_count`` ``[t + 1]``, and for the kept objects in step order their positions in
  the store's list (``obj_rows``) and ids (``obj_ids``); the topo map counts them into the
  visited nodes' token means. Features, class distributions, directions and boxes stay in the
  store; the loader reads them. The instructions' target object ids (``-1``: none) are the side
  file ``obj_targets.npy`` (records are shared by the instructions of a path, whose targets may
  differ); the OG target is the target's slot among the current (last) step's objects, -1
  where it is not kept there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from array_record.python.array_record_module import ArrayRecordWriter
from tqdm import tqdm

from bevbert_jax import batch, checksum, fileio, geometry, locks
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps import check, metric
from bevbert_jax.maps.records import FORMAT, MANIFEST, SHARD_PATTERN, VERSION, encode_record
from bevbert_jax.maps.topo import TopoMap, topo_kwargs
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import scenes as scenes_lib
from bevbert_jax.world import tokenizers

DEFAULT_SHARD_SIZE = 512
RIGID_TOL = 1e-3  # |R^T R - I| and |det R - 1| tolerance of a camera-to-world pose
DEPTH_CACHE = 1024  # checked viewpoints kept (19 KB each)


# ---- the plan ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PathKey:
    """A unique expert path: the records of all its prefixes are shared by its instructions."""

    scan: str
    path: tuple[str, ...]
    heading: float


@dataclasses.dataclass
class Plan:
    """Which records and samples a build holds, in their fixed order."""

    paths: list[PathKey]
    records: list[tuple[int, int]]  # (path index, t)
    samples: np.ndarray  # int32 [M, 4]: (instruction, record, t, L)

    def digest(self) -> str:
        h = hashlib.sha256()
        for p in self.paths:
            h.update(json.dumps([p.scan, list(p.path), round(p.heading, 9)]).encode())
        h.update(self.samples.tobytes())
        return h.hexdigest()[:16]


def make_plan(items: Sequence[Any]) -> Plan:
    """Records = every prefix of every unique (scan, path, heading); samples = item x prefix."""
    index: dict[PathKey, int] = {}
    paths: list[PathKey] = []
    first_record: list[int] = []
    records: list[tuple[int, int]] = []
    samples = []
    for i, it in enumerate(items):
        if not it.path:
            raise DataError(f"instruction {it.instr_id} (scan {it.scan}) has an empty path")
        key = PathKey(it.scan, tuple(it.path), float(it.heading))
        p = index.get(key)
        if p is None:
            p = index[key] = len(paths)
            paths.append(key)
            first_record.append(len(records))
            records.extend((p, t) for t in range(len(key.path)))
        n = len(key.path)
        samples.extend((i, first_record[p] + t, t, n) for t in range(n))
    return Plan(paths, records, np.asarray(samples, np.int32).reshape(-1, 4))


# ---- building one record ----------------------------------------------------------------------
def _check_pose(scan: str, vp: str, pose) -> None:
    m = np.asarray(pose, np.float64).reshape(4, 4)
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max()) if np.isfinite(m).all() else np.inf
    det = float(np.linalg.det(r)) if np.isfinite(err) else np.nan
    if not (
        err < RIGID_TOL
        and abs(det - 1.0) < RIGID_TOL
        and np.allclose(m[3], [0, 0, 0, 1], atol=RIGID_TOL)
    ):
        raise DataError(
            f"scan {scan} viewpoint {vp}: the camera pose is not rigid (|R^T R - I| "
            f"= {err:.3g}, det R = {det:.4g}, last row {m[3].tolist()}); fix the "
            "pose in the connectivity file"
        )


class RecordBuilder:
    """Builds records of one config from graphs and an observation store (numpy)."""

    def __init__(
        self, config, scenes, store, store_name: str = "the observation store", objects=None
    ):
        sizes = batch.sizes(config)  # the config is read here, once
        self.topo_kw = topo_kwargs(config)
        self.max_objects, self.grid_dim = int(sizes["O"]), int(sizes["Dg"])
        self.objects = objects
        self.geo = metric.MapGeometry.from_config(config)
        self.finish_map = bool(config.maps.get("metric_in_records", True))
        self.scenes, self.store, self.store_name = scenes, store, store_name
        # LRU of checked depth: a path's prefixes and neighbouring paths reuse nodes
        self._depths: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._views_ok: set[tuple[str, str]] = set()
        self._poses: dict[str, dict[str, list]] = {}

    def _scan_poses(self, scan: str) -> dict[str, list]:
        poses = self._poses.get(scan)
        if poses is None:
            poses = {}
            directory = getattr(self.scenes, "directory", None)
            if directory is not None:
                path = scenes_lib.connectivity_path(directory, scan)
                poses = {
                    d["image_id"]: d["pose"]
                    for d in json.loads(path.read_text())
                    if d.get("included", True)
                }
            self._poses[scan] = poses
        return poses

    def _get(self, scan: str, vp: str, field: str) -> np.ndarray:
        if (scan, vp) not in self.store:
            raise DataError(
                f"scan {scan} viewpoint {vp}: not in {self.store_name} (no depth, "
                "no features); add its observations or drop the paths through it"
            )
        if field not in self.store.fields:
            raise DataError(
                f"scan {scan} viewpoint {vp}: {self.store_name} has no {field} "
                f"(it holds {', '.join(self.store.fields)}); render / extract it "
                "or combine stores with open_store({field: path, ...})"
            )
        return np.asarray(self.store.get(scan, vp, fields=(field,))[field])

    def depth(self, scan: str, vp: str) -> np.ndarray:
        """A node's checked horizon-view depth [12, G, G] (cached; its grid features are
        checked with it)."""
        key = (scan, vp)
        hit = self._depths.get(key)
        if hit is not None:
            self._depths.move_to_end(key)
            return hit
        pose = self._scan_poses(scan).get(vp)
        if pose is not None:
            _check_pose(scan, vp, pose)
        depth = self._get(scan, vp, "depth").astype(np.float64)
        metric.check_observation(
            depth, self._get(scan, vp, "grid_feats"), f"scan {scan} viewpoint {vp}"
        )
        self._depths[key] = depth
        if len(self._depths) > DEPTH_CACHE:
            self._depths.popitem(last=False)
        return depth

    def point_cells(self, scan: str, kvps: Sequence[str], position, heading: float) -> np.ndarray:
        """Cells int16 [k, 12, G, G] of the kappa-order nodes' points around the agent: the
        jitted splat over the record's ``max_kappa_nodes`` node slots, in float64."""
        graph = self.scenes[scan]
        k = len(kvps)
        first = self.depth(scan, kvps[0])
        depth = np.zeros((self.geo.max_kappa_nodes,) + first.shape)
        pos = np.zeros((self.geo.max_kappa_nodes, 3))
        for i, vp in enumerate(kvps):
            d = self.depth(scan, vp)
            if d.shape != first.shape:
                raise DataError(
                    f"scan {scan}: depth of viewpoint {vp} has shape {d.shape}, of {kvps[0]} "
                    f"{first.shape}; every viewpoint's features need the same grid"
                )
            depth[i] = d
            pos[i] = graph.position(vp)
        headings = np.broadcast_to(
            geometry.MAP_VIEW_HEADINGS, (self.geo.max_kappa_nodes, metric.NUM_MAP_VIEWS)
        )
        with jax.enable_x64(True):
            cells = metric.point_cells(
                depth[None],
                headings[None],
                pos[None],
                np.asarray(position, np.float64)[None],
                np.array([heading], np.float64),
                (np.arange(self.geo.max_kappa_nodes) < k)[None],
                **self.geo.splat_kwargs(),
            )
        return np.asarray(cells)[0, :k].astype(np.int16)

    def metric_map(self, scan: str, kvps: Sequence[str], cells: np.ndarray) -> dict[str, Any]:
        """The finished metric map of a record, occupied cells only (module doc)."""
        s = self.geo.map_scale
        grids, sems = [], []
        for vp in kvps:
            g = self._get(scan, vp, "grid_feats")
            if g.shape[-1] != self.grid_dim:
                raise DataError(
                    f"scan {scan} viewpoint {vp}: grid_feats has {g.shape[-1]} channels, "
                    f"the config expects {self.grid_dim} (model.grid_feat_dim)"
                )
            grids.append(g.reshape(-1, self.grid_dim))
            if "semantics" in self.store.fields:
                sems.append(self._get(scan, vp, "semantics").reshape(-1))
        flat = np.asarray(cells).reshape(-1).astype(np.int64)
        means, counts = metric.mean_by_cell(np.concatenate(grids), flat, s * s)
        occupied = np.flatnonzero(counts > 0)
        out = {  # the grids are finite: self.depth checked them
            "map_cells": occupied.astype(np.int16),
            "map_cell_feats": means[occupied],  # float32: the means the loader used to compute
        }
        if sems:
            labels = metric.semantic_labels(np.concatenate(sems), flat, s * s)
            out["map_cell_labels"] = np.packbits(labels[occupied], axis=-1)
        return out

    def _check_views(self, scan: str, vp: str) -> None:
        if (scan, vp) not in self._views_ok:
            self._get(scan, vp, "view_feats")
            self._views_ok.add((scan, vp))

    def _objects(self, scan: str, walked: Sequence[str]) -> dict[str, np.ndarray]:
        """The objects kept at each walked step (module doc); {} without objects."""
        if not self.max_objects:
            return {}
        if self.objects is None:
            raise DataError(
                "the config has objects (model.obj_feat_dim > 0) but no object "
                "store was given; set --config.data.objects"
            )

        counts, rows, ids = [], [], []
        for vp in walked:
            objs = self.objects.get(scan, vp)
            keep = objects_lib.select(objs, self.max_objects)
            counts.append(len(keep))
            rows.extend(keep.tolist())
            ids.extend(objs.ids[keep].tolist())
        return {
            "obj_count": np.array(counts, np.int16),
            "obj_rows": np.array(rows, np.int16),
            "obj_ids": np.array(ids, np.int64),
        }

    def record(self, key: PathKey, t: int) -> dict[str, Any]:
        """The record of prefix ``t`` of a path (see the module doc)."""
        if key.scan not in self.scenes:
            raise DataError(f"unknown scan {key.scan!r}: no connectivity file for it")
        graph = self.scenes[key.scan]
        obj = self._objects(key.scan, key.path[: t + 1])
        topo = TopoMap.from_path(
            graph,
            key.path,
            t,
            key.heading,
            **self.topo_kw,
            num_objects=obj["obj_count"] if obj else None,
        )
        a = topo.arrays()
        n = topo.num_nodes
        walked = [st.viewpoint for st in topo.steps]
        for vp in walked:
            self._check_views(key.scan, vp)
        kvps = topo.kappa_nodes(self.geo.kappa, self.geo.max_kappa_nodes)
        cells = self.point_cells(key.scan, kvps, topo.positions[topo.current], topo.heading)
        finished = self.metric_map(key.scan, kvps, cells) if self.finish_map else {}
        h, e, nav = topo.pano_directions()
        if t + 1 < len(key.path):
            target = topo.slot[key.path[t + 1]]
        else:
            target = 0
        local = target if a["node_cell"][target] >= 0 else -1
        idx_dtype = np.int16 if topo.max_steps * topo.tokens_per_step < 2**15 else np.int32
        w = a["node_view_w"][:n]
        counts = np.where(w[:, 0] > 0, np.rint(1.0 / np.maximum(w[:, 0], 1e-9)), 0)
        return {
            **obj,
            **finished,
            "scan": key.scan,
            "vps": walked,
            "kappa_vps": kvps,
            "node_vps": topo.vps[1:],
            "t": int(t),
            "path_len": len(key.path),
            "step_headings": np.array([st.heading for st in topo.steps], np.float32),
            "pano_heading": h.astype(np.float32),
            "pano_elevation": e.astype(np.float32),
            "pano_nav": nav.astype(np.uint8),
            "node_view_idx": a["node_view_idx"][:n, : int(counts.max())].astype(idx_dtype),
            "node_view_count": counts.astype(np.int16),
            "node_step_ids": a["node_step_ids"][:n].astype(np.int16),
            "node_visited": a["node_visited"][:n],
            "node_loc_fts": a["node_loc_fts"][:n],
            "node_dists": a["node_dists"][:n, :n],
            "node_cell": a["node_cell"][:n].astype(np.int16),
            "node_positions": np.stack(topo.positions).astype(np.float32),
            "edges": np.array(sorted(topo.edges), np.int16).reshape(-1, 2),
            "map_start_loc_fts": a["map_start_loc_fts"],
            "point_cells": cells,
            "hsap_target": int(target),
            "hsap_local_target": int(local),
        }


def data_sizes(plan: Plan, scenes) -> dict[str, Any]:
    """The static sizes the plan's paths need: the longest path (viewpoints = walked
    panoramas, ``maps.max_steps``), the most topo nodes of a full path incl. the stop node
    (``maps.max_nodes``) and the most candidates of a walked node (``maps.max_cands``), each
    with where it was seen. Paths on unknown scans or with bad steps are left to the record
    builder, which names them."""
    best = {k: (0, "") for k in ("longest_path", "most_nodes", "most_cands")}
    for key in plan.paths:
        if key.scan not in scenes:
            continue
        graph = scenes[key.scan]
        if graph.bad_steps(key.path):
            continue
        nodes = set(key.path)
        most_cands = 0
        for vp in dict.fromkeys(key.path):
            cands = graph.candidates(vp)
            most_cands = max(most_cands, len(cands))
            nodes.update(c.viewpoint for c in cands)
        where = f"scan {key.scan}, path from {key.path[0]}"
        for k, v in (
            ("longest_path", len(key.path)),
            ("most_nodes", len(nodes) + 1),
            ("most_cands", most_cands),
        ):
            if v > best[k][0]:
                best[k] = (v, where)
    out: dict[str, Any] = {k: v for k, (v, _) in best.items()}
    out.update({f"{k}_at": w for k, (_, w) in best.items()})
    return out


def check_data_sizes(config, sizes: dict[str, Any], split: str) -> None:
    """Refuses data that does not fit the config's static sizes, naming the key to raise."""
    p = config.maps
    limits = (
        ("longest_path", "maps.max_steps", int(p.max_steps), "a path of {v} viewpoints"),
        ("most_nodes", "maps.max_nodes", int(p.max_nodes), "a topo map of {v} nodes (incl. stop)"),
        ("most_cands", "maps.max_cands", int(p.max_cands), "a node with {v} candidates"),
    )
    problems = [
        f"{what.format(v=sizes[k])} ({sizes[k + '_at']}) does not fit {key}={limit}; "
        f"raise {key} to at least {sizes[k]}"
        for k, key, limit, what in limits
        if sizes[k] > limit
    ]
    if problems:
        raise DataError(
            f"split {split}: the data does not fit the config:\n  " + "\n  ".join(problems)
        )


# ---- fingerprint ------------------------------------------------------------------------------
def build_sizes(config) -> dict[str, Any]:
    """The batch sizes and conventions a build (and its reader) depends on."""
    s = batch.sizes(config)
    s.update(
        view_angle_frame=str(config.maps.view_angle_frame), pad_id=int(config.model.pad_token_id)
    )
    return s


def config_hash(config, describe: dict[str, Any] | None = None) -> str:
    """Hash of everything that changes the records and texts: the maps group, sizes, inputs
    and the tokenizer file's checksum (``data.vocab``)."""
    blob = dict(
        maps=config_lib.to_json_dict(config.maps),
        sizes=build_sizes(config),
        inputs=describe or {},
        tokenizer=tokenizers.tokenizer_fingerprint(config),
        version=VERSION,
    )
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]


def _write_manifest(out: Path, manifest: dict) -> None:
    fileio.write_bytes(out / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())


def _owned(out: Path) -> list[Path]:
    return check.owned_files(out)


def _store_fingerprint(store) -> str | None:
    fp = getattr(store, "fingerprint", None)
    return fp() if callable(fp) else None


def _check_out_folder(out: Path) -> None:
    """Refuses to build into a folder build-maps did not make (it never deletes those)."""
    if out.exists() and not out.is_dir():
        raise DataError(f"{out} is a file, not a maps folder; choose another --out")
    if out.is_dir() and not (out / MANIFEST).exists():
        foreign = sorted(p.name for p in out.iterdir() if not check.is_owned(p.name))
        if foreign:
            shown = ", ".join(foreign[:3]) + (
                f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
            )
            raise DataError(
                f"{out} is not a maps folder (no {MANIFEST}) and holds other files "
                f"({shown}); build-maps only writes into an empty folder or one it "
                "built: choose another --out"
            )


# ---- the build --------------------------------------------------------------------------------
Hook = Callable[[str, int, int], None]


def build_maps(
    config,
    out_dir: str | os.PathLike,
    *,
    split: str = "train",
    inputs: inputs_lib.Inputs | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    overwrite: bool = False,
    progress: bool = True,
    hook: Hook | None = None,
    log: Callable[[str], None] | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Builds (or resumes building) the maps folder of one split.

    Args:
      config: the experiment config (``maps``, ``model`` sizes, ``data`` paths).
      out_dir: the split's maps folder.
      split: annotation split (used when ``inputs`` is None, and recorded).
      inputs: items, graphs and store to use instead of the config's files.
      shard_size: records per ArrayRecord shard.
      overwrite: replace a folder built with another config instead of refusing.
      progress: show a tqdm progress bar.
      hook: called as ``hook('record', shard, record)`` after each record is written and
        ``hook('shard', shard, -1)`` after each shard is committed (tests use it to
        interrupt a build).
      log: where to say which damaged or missing shards are rebuilt (None: silent).
      wait: wait for another process building ``out_dir`` instead of refusing (the builds
        a run makes for itself: the other build leaves nothing to do).

    Returns:
      The final manifest.

    Raises:
      DataError: bad inputs (the message says which and what to do), or another process is
        writing ``out_dir``.
    """
    out = Path(out_dir)
    with locks.hold(out, "build-maps", say=log, wait=wait):
        return _build(config, out, split, inputs, shard_size, overwrite, progress, hook, log)


def _build(config, out: Path, split, inputs, shard_size, overwrite, progress, hook, log):
    inputs = inputs if inputs is not None else inputs_lib.load_inputs(config, split)
    plan = make_plan(inputs.items)
    if not plan.records:  # a 0-sample split would pass verify and train on nothing
        src = inputs.describe.get("annotations", "the inputs given")
        raise DataError(
            f"split {split}: {src} has no instructions to build maps from; give a file "
            "with at least one instruction, or leave the split out (--split)"
        )
    seen = data_sizes(plan, inputs.scenes)
    check_data_sizes(config, seen, split)  # before anything is written
    chash, phash = config_hash(config, inputs.describe), plan.digest()
    store_fp = _store_fingerprint(inputs.store)
    _check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    old = _previous_build(out, overwrite, chash, phash, store_fp)
    done, damaged = _intact_shards(out, old)
    if _nothing_to_repair(out, old, damaged, log):
        return old
    for f in out.glob("*.tmp"):  # left by a killed build: never part of the result
        f.unlink()

    if old is not None and old.get("shard_size") != shard_size:
        shard_size = int(old["shard_size"])  # resume with the layout already on disk
    num_shards = (len(plan.records) + shard_size - 1) // shard_size
    text, lengths = _texts(config, inputs.items, split, log)
    manifest = dict(
        format=FORMAT,
        version=VERSION,
        split=split,
        config_hash=chash,
        plan_hash=phash,
        sizes=build_sizes(config),
        data_sizes=seen,
        maps=_maps_dict(config),
        files=_write_side_files(out, config, plan, inputs.items, text, lengths),
        store_fingerprint=store_fp,
        inputs=inputs.describe,
        shard_size=shard_size,
        num_shards=num_shards,
        num_records=len(plan.records),
        num_samples=int(len(plan.samples)),
        num_instructions=len(inputs.items),
        num_paths=len(plan.paths),
        shards=[done[k] for k in sorted(done)],
        complete=False,
    )
    _write_manifest(out, manifest)

    def drop_tmp():  # the shard being written: frees its space, never read
        for f in out.glob("*.tmp"):
            f.unlink(missing_ok=True)

    left = lambda: _bytes_left(done, plan)  # noqa: E731 (what the unwritten shards need)
    with fileio.no_space_is_one_line(out, f"the {split} maps", left, drop_tmp):
        _write_shards(out, config, inputs, plan, manifest, done, split, progress, hook)
    manifest["complete"] = True
    manifest["total_bytes"] = int(sum(s["bytes"] for s in done.values()))
    _write_manifest(out, manifest)
    return manifest


def _previous_build(out: Path, overwrite: bool, chash: str, phash: str, store_fp) -> dict | None:
    """The manifest of the build to resume (``{}``: unreadable, overwritten) or None (start
    afresh: the folder's own files are deleted); refuses another config's or store's maps."""
    old = None
    if (out / MANIFEST).is_file():
        try:
            old = check.read_manifest(out)
        except DataError:
            if not overwrite:
                raise
            old = {}
        old_fp = old.get("store_fingerprint")
        other_store = bool(old_fp and store_fp and old_fp != store_fp)
        if old.get("config_hash") != chash or old.get("plan_hash") != phash or other_store:
            if not overwrite and (old.get("complete") or old.get("shards")):
                what = (
                    "from another observation store (fingerprint "
                    f"{old_fp}, now {store_fp}: was the world regenerated?)"
                    if other_store
                    else f"with another config or inputs (config hash "
                    f"{old.get('config_hash')} / plan {old.get('plan_hash')}, now {chash} / "
                    f"{phash})"
                )
                raise DataError(f"{out} holds maps built {what}; use another --out or --overwrite")
            old = None
    if old is None:
        for f in _owned(out):
            f.unlink()
    return old


def _intact_shards(out: Path, old: dict | None) -> tuple[dict[int, dict], dict[str, str]]:
    """Finished shards that are still intact (size and checksum), and the damaged ones'
    problems (those are rebuilt)."""
    done, damaged = {}, {}
    for sh in (old or {}).get("shards", []):
        problem = check.shard_problem(out, sh)
        if problem:
            damaged[sh["file"]] = problem
        else:
            done[int(sh["index"])] = sh
    return done, damaged


def _nothing_to_repair(out: Path, old: dict | None, damaged: dict[str, str], log) -> bool:
    """True when ``old`` is a complete build with every file intact; else says what is rebuilt."""
    if old is not None and old.get("complete"):
        side = {
            n: checksum.check_file(out / n, r.get("bytes"), r.get("sha256"))
            for n, r in ((n, old.get("files", {}).get(n, {})) for n in check.side_files(old))
        }
        side = {n: p for n, p in side.items() if p}
        if not damaged and not side:
            return True
        if log is not None:
            bad = {**damaged, **side}
            log(
                f"{out}: repairing {len(bad)} damaged or missing file(s): "
                + "; ".join(f"{n} {p}" for n, p in sorted(bad.items()))
            )
    elif damaged and log is not None:
        log(
            f"{out}: rebuilding {len(damaged)} damaged shard(s): "
            + "; ".join(f"{n} {p}" for n, p in sorted(damaged.items()))
        )
    return False


def _texts(config, items, split: str, log) -> tuple[np.ndarray, np.ndarray]:
    """The instructions' token ids ``int32 [I, L]`` (padded, long ones cut) and lengths [I]."""
    lengths = np.array([len(it.instr_encoding) for it in items], np.int32)
    L = int(config.model.max_text_len)
    pad = int(config.model.pad_token_id)
    text = np.full((len(items), L), pad, np.int32)
    for i, it in enumerate(items):
        enc = tokenizers.truncate(it.instr_encoding, L)  # the closing token kept last
        text[i, : len(enc)] = enc
    cut = int(np.sum(lengths > L))
    if cut and log is not None:  # the cut end is where the path stops: worth knowing
        log(
            f"{split}: {cut} of {len(items)} instructions ({100 * cut / len(items):.1f} %) are "
            f"longer than model.max_text_len={L} tokens (the longest: {int(lengths.max())}); "
            "their ends are cut, the closing token kept. Raise model.max_text_len to keep them"
        )
    return text, np.minimum(lengths, L)


def _write_side_files(out: Path, config, plan: Plan, items, text, lengths) -> dict[str, Any]:
    """Writes samples, texts, instruction ids (and REVERIE targets); their file records."""
    files = {}
    for name, arr in (("samples.npy", plan.samples), ("text.npy", text), ("text_len.npy", lengths)):
        files[name] = checksum.file_record(fileio.write_npy(out / name, arr))
    files["instr_ids.json"] = checksum.file_record(
        fileio.write_bytes(
            out / "instr_ids.json", json.dumps([it.instr_id for it in items]).encode()
        )
    )
    if batch.sizes(config)["O"]:
        targets = np.array(
            [-1 if getattr(it, "obj_id", None) is None else int(it.obj_id) for it in items],
            np.int64,
        )
        files[check.OBJ_TARGETS] = checksum.file_record(
            fileio.write_npy(out / check.OBJ_TARGETS, targets)
        )
    return files


def _bytes_left(done: dict, plan) -> int | None:
    """The bytes the shards not yet written need, at the finished shards' bytes a record
    (None before the first shard is finished)."""
    recs = sum(int(s["num_records"]) for s in done.values())
    if not recs:
        return None
    per = sum(int(s["bytes"]) for s in done.values()) / recs
    return int(per * (len(plan.records) - recs))


def _write_shards(out, config, inputs, plan, manifest, done, split, progress, hook) -> None:
    """Writes every shard not in ``done``, recording each in ``done`` and the manifest."""
    builder = RecordBuilder(
        config,
        inputs.scenes,
        inputs.store,
        inputs.describe.get("observations", "the observation store"),
        objects=inputs.objects,
    )
    bar = None
    if progress:
        bar = tqdm(
            total=len(plan.records),
            desc=f"build-maps {split}",
            unit="rec",
            initial=sum(int(s["num_records"]) for s in done.values()),
        )
    try:
        for k in range(manifest["num_shards"]):
            if k in done:
                continue
            done[k] = _write_shard(out, k, manifest["shard_size"], plan, builder, bar, hook)
            manifest["shards"] = [done[j] for j in sorted(done)]
            _write_manifest(out, manifest)
            if hook is not None:
                hook("shard", k, -1)
    finally:
        if bar is not None:
            bar.close()


def _write_shard(out: Path, k: int, shard_size: int, plan: Plan, builder, bar, hook) -> dict:
    """Shard ``k``: written to ``*.tmp``, fsynced and renamed; its manifest entry."""
    name = SHARD_PATTERN.format(k)
    final, tmp = out / name, out / (name + ".tmp")
    lo, hi = k * shard_size, min((k + 1) * shard_size, len(plan.records))
    # stored maps barely compress and zstd decoding cost more than the read; cells compress 4x
    options = "group_size:1,uncompressed" if builder.finish_map else "group_size:1"
    writer = ArrayRecordWriter(str(tmp), options)
    try:
        nbytes = 0
        for r in range(lo, hi):
            p, t = plan.records[r]
            data = encode_record(builder.record(plan.paths[p], t))
            writer.write(data)
            nbytes += len(data)
            if bar is not None:
                bar.update(1)
            if hook is not None:
                hook("record", k, r)
        writer.close()
        writer = None
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        digest, size = checksum.file_sha256(tmp)
        fileio.commit(tmp, final)
    finally:
        if writer is not None:
            writer.close()
        if tmp.exists():
            tmp.unlink()
    return dict(
        index=k, file=name, num_records=hi - lo, bytes=size, sha256=digest, payload_bytes=nbytes
    )


def _maps_dict(config) -> dict[str, Any]:
    return config_lib.to_json_dict(config.maps)
