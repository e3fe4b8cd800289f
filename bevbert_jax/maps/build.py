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
  step ids, per-step view directions and candidate types, HSAP targets) and, for the metric
  map, the egocentric cell of every grid point of the kappa-order nodes (``int16 [k, 12, 14,
  14]``, ``S * S`` = dropped), computed from depth and poses at build time. Per-viewpoint
  arrays (view features, grid features, depth, semantics) stay in the observation store,
  stored once. The loader finishes the map: it reads the ``k`` nodes' grid features and
  semantics and averages them per cell (:func:`bevbert_jax.maps.metric.mean_by_cell`), and it
  pads everything to the batch layout of :mod:`bevbert_jax.batch`.

  Measured at R2R scale (``benchmarks/bench_maps_build.py``: config r2r_pretrain, S = 21,
  0.5 m cells, Dg = 768, 64-viewpoint lattice house, paths of 5..7 viewpoints): a record's
  payload is 8.8 / 12.7 / 15.8 KB at kappa 0 / 1 / 2 (1.0 / 1.8 / 2.5 integrated nodes; the
  cell assignment is 4.7 KB per node), and ArrayRecord's zstd brings it to ~2.4 / 3.0 / 3.5 KB
  on disk. A finished float16 map alone would be ``21 * 21 * 768 * 2 = 677 KB`` per record,
  ~200x more (R2R train, ~28k records: ~85 MB instead of ~19 GB). The loader finishes
  ~100-150 samples/s on one core at kappa 1 (reading ~3.6 MB of grid features per node from
  the memory-mapped store), far above what a training step consumes.

Layout of a maps folder (one folder per split)
  ``manifest.json`` (format, version, config hash, plan hash, sizes, the sizes the data needs
  (``data_sizes``: longest path, most nodes, most candidates), counts, finished shards,
  ``complete``), ``records-00000.array_record`` ... (ArrayRecord, one msgpack-encoded dict of
  numpy arrays per record, ``shard_size`` records per shard), ``samples.npy`` ``int32 [M, 4]``
  = (instruction, record, t, L), ``text.npy`` ``int32 [I, L]`` + ``text_len.npy`` ``[I]``,
  ``instr_ids.json``.

Resumable and never half-written
  The plan (records and their order) is a pure function of the inputs, so shard ``k`` always
  holds the same records. Each shard is written to ``*.tmp``, fsynced and renamed; the manifest
  is rewritten (atomically) after each finished shard, and ``complete`` is set last. A rerun
  with the same config and inputs skips the finished shards; a different config is refused
  (use another ``--out`` or ``--overwrite``). Bad input (a viewpoint without depth, NaN depth,
  a camera pose that is not rigid, a path step that is not a graph edge) raises DataError
  naming scan and viewpoint before the shard being written is renamed, so no corrupt shard
  is left behind.

Reading: :func:`open_maps` gives a random-access dataset (``len``, ``ds[i]`` -> dict of numpy
arrays matching :func:`bevbert_jax.batch.batch_spec` minus the random MLM / MSI masks), which
is also a grain ``RandomAccessDataSource``. Not built yet: the REVERIE object fields
(``obj_*``, MRC / OG targets) for configs with ``model.obj_feat_dim > 0``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from bevbert_jax import batch, geometry
from bevbert_jax.errors import DataError
from bevbert_jax.maps import metric
from bevbert_jax.maps.topo import TopoMap, pano_fields
from bevbert_jax.world import scenes as scenes_lib

FORMAT = "bevbert-jax-maps"
VERSION = 1
MANIFEST = "manifest.json"
SHARD_PATTERN = "records-{:05d}.array_record"
DEFAULT_SHARD_SIZE = 512
RIGID_TOL = 1e-3  # |R^T R - I| and |det R - 1| tolerance of a camera-to-world pose
POINT_CACHE = 1024  # lifted viewpoints kept (56 KB each)
MAP_VIEW_HEADINGS = geometry.view_heading(geometry.HORIZON_VIEWS)  # [12] absolute radians


# ---- record codec: msgpack with numpy arrays ------------------------------------------------
def _pack_default(o):
    if isinstance(o, np.ndarray):
        return {"__nd__": [o.dtype.str, list(o.shape), np.ascontiguousarray(o).tobytes()]}
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot encode {type(o).__name__}")


def _unpack_hook(d):
    nd = d.get("__nd__") if len(d) == 1 else None
    if nd is not None:
        dtype, shape, buf = nd
        return np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape)
    return d


def encode_record(record: dict[str, Any]) -> bytes:
    """Serialises a dict of numpy arrays / python values (msgpack)."""
    return msgpack.packb(record, default=_pack_default, use_bin_type=True)


def decode_record(data: bytes) -> dict[str, Any]:
    """Inverse of :func:`encode_record` (arrays are read-only views of ``data``)."""
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)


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
    if not (err < RIGID_TOL and abs(det - 1.0) < RIGID_TOL
            and np.allclose(m[3], [0, 0, 0, 1], atol=RIGID_TOL)):
        raise DataError(f"scan {scan} viewpoint {vp}: the camera pose is not rigid (|R^T R - I| "
                        f"= {err:.3g}, det R = {det:.4g}, last row {m[3].tolist()}); fix the "
                        "pose in the connectivity file")


class RecordBuilder:
    """Builds records of one config from graphs and an observation store (numpy)."""

    def __init__(self, config, scenes, store, store_name: str = "the observation store"):
        self.config = config
        p = config.maps
        self.map_scale, self.cell_size = int(p.map_scale), float(p.cell_size)
        self.height = float(p.height_threshold)
        self.kappa, self.max_kappa = int(p.kappa), int(p.max_kappa_nodes)
        self.scenes, self.store, self.store_name = scenes, store, store_name
        # LRU of lifted points: a path's prefixes and neighbouring paths reuse nodes
        self._points: OrderedDict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = \
            OrderedDict()
        self._views_ok: set[tuple[str, str]] = set()
        self._poses: dict[str, dict[str, list]] = {}

    def _scan_poses(self, scan: str) -> dict[str, list]:
        poses = self._poses.get(scan)
        if poses is None:
            poses = {}
            directory = getattr(self.scenes, "directory", None)
            if directory is not None:
                path = scenes_lib.connectivity_path(directory, scan)
                poses = {d["image_id"]: d["pose"] for d in json.loads(path.read_text())
                         if d.get("included", True)}
            self._poses[scan] = poses
        return poses

    def _get(self, scan: str, vp: str, field: str) -> np.ndarray:
        if (scan, vp) not in self.store:
            raise DataError(f"scan {scan} viewpoint {vp}: not in {self.store_name} (no depth, "
                            "no features); add its observations or drop the paths through it")
        if field not in self.store.fields:
            raise DataError(f"scan {scan} viewpoint {vp}: {self.store_name} has no {field} "
                            f"(it holds {', '.join(self.store.fields)}); render / extract it "
                            "or combine stores with open_store({field: path, ...})")
        return np.asarray(self.store.get(scan, vp, fields=(field,))[field])

    def points(self, scan: str, vp: str, position) -> tuple[np.ndarray, np.ndarray]:
        """World points [12, G, G, 3] and their validity of a node's horizon views (cached)."""
        key = (scan, vp)
        hit = self._points.get(key)
        if hit is not None:
            self._points.move_to_end(key)
            return hit
        pose = self._scan_poses(scan).get(vp)
        if pose is not None:
            _check_pose(scan, vp, pose)
        depth = self._get(scan, vp, "depth").astype(np.float64)
        if depth.ndim != 3 or depth.shape[0] != geometry.NUM_HEADINGS \
                or depth.shape[1] != depth.shape[2]:
            raise DataError(f"scan {scan} viewpoint {vp}: depth has shape {depth.shape}, "
                            "expected [12, G, G] (the horizon views)")
        bad = ~np.isfinite(depth)
        if bad.any():
            view = int(np.nonzero(bad)[0][0]) + int(geometry.HORIZON_VIEWS[0])
            raise DataError(f"scan {scan} viewpoint {vp}: depth has {int(bad.sum())} NaN/inf "
                            f"values (first in view {view}); re-render it (missing depth must "
                            "be 0)")
        if (depth < 0).any():
            raise DataError(f"scan {scan} viewpoint {vp}: depth has negative values; depth "
                            "must be planar metres >= 0")
        valid = depth > 0
        pts = metric.lift(depth[None], MAP_VIEW_HEADINGS[None], np.asarray(position)[None])[0]
        self._points[key] = (pts, valid)
        if len(self._points) > POINT_CACHE:
            self._points.popitem(last=False)
        return pts, valid

    def _check_views(self, scan: str, vp: str) -> None:
        if (scan, vp) not in self._views_ok:
            self._get(scan, vp, "view_feats")
            self._views_ok.add((scan, vp))

    def record(self, key: PathKey, t: int) -> dict[str, Any]:
        """The record of prefix ``t`` of a path (see the module doc)."""
        if key.scan not in self.scenes:
            raise DataError(f"unknown scan {key.scan!r}: no connectivity file for it")
        graph = self.scenes[key.scan]
        topo = TopoMap.from_path(graph, key.path, t, key.heading, **_topo_kwargs(self.config))
        a = topo.arrays()
        n = topo.num_nodes
        walked = [st.viewpoint for st in topo.steps]
        for vp in walked:
            self._check_views(key.scan, vp)
        kvps = topo.kappa_nodes(self.kappa, self.max_kappa)
        pts, valid = zip(*(self.points(key.scan, vp, graph.position(vp)) for vp in kvps))
        cells = metric.point_cells(np.stack(pts), topo.positions[topo.current], topo.heading,
                                   map_scale=self.map_scale, cell_size=self.cell_size,
                                   height_threshold=self.height, valid=np.stack(valid))
        h, e, nav = topo.pano_directions()
        if t + 1 < len(key.path):
            target = topo.slot[key.path[t + 1]]
        else:
            target = 0
        local = target if a["node_cell"][target] >= 0 else -1
        idx_dtype = np.int16 if topo.max_steps * topo.tokens_per_step < 2 ** 15 else np.int32
        w = a["node_view_w"][:n]
        counts = np.where(w[:, 0] > 0, np.rint(1.0 / np.maximum(w[:, 0], 1e-9)), 0)
        return {
            "scan": key.scan, "vps": walked, "kappa_vps": kvps, "node_vps": topo.vps[1:],
            "t": int(t), "path_len": len(key.path),
            "step_headings": np.array([st.heading for st in topo.steps], np.float32),
            "pano_heading": h.astype(np.float32), "pano_elevation": e.astype(np.float32),
            "pano_nav": nav.astype(np.uint8),
            "node_view_idx": a["node_view_idx"][:n, :int(counts.max())].astype(idx_dtype),
            "node_view_count": counts.astype(np.int16),
            "node_step_ids": a["node_step_ids"][:n].astype(np.int16),
            "node_visited": a["node_visited"][:n],
            "node_loc_fts": a["node_loc_fts"][:n],
            "node_dists": a["node_dists"][:n, :n],
            "node_cell": a["node_cell"][:n].astype(np.int16),
            "node_positions": np.stack(topo.positions).astype(np.float32),
            "edges": np.array(sorted(topo.edges), np.int16).reshape(-1, 2),
            "map_start_loc_fts": a["map_start_loc_fts"],
            "point_cells": cells.astype(np.int16),
            "hsap_target": int(target), "hsap_local_target": int(local),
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
        for k, v in (("longest_path", len(key.path)), ("most_nodes", len(nodes) + 1),
                     ("most_cands", most_cands)):
            if v > best[k][0]:
                best[k] = (v, where)
    out: dict[str, Any] = {k: v for k, (v, _) in best.items()}
    out.update({f"{k}_at": w for k, (_, w) in best.items()})
    return out


def check_data_sizes(config, sizes: dict[str, Any], split: str) -> None:
    """Refuses data that does not fit the config's static sizes, naming the key to raise."""
    p = config.maps
    limits = (("longest_path", "maps.max_steps", int(p.max_steps), "a path of {v} viewpoints"),
              ("most_nodes", "maps.max_nodes", int(p.max_nodes),
               "a topo map of {v} nodes (incl. stop)"),
              ("most_cands", "maps.max_cands", int(p.max_cands), "a node with {v} candidates"))
    problems = [f"{what.format(v=sizes[k])} ({sizes[k + '_at']}) does not fit {key}={limit}; "
                f"raise {key} to at least {sizes[k]}"
                for k, key, limit, what in limits if sizes[k] > limit]
    if problems:
        raise DataError(f"split {split}: the data does not fit the config:\n  "
                        + "\n  ".join(problems))


def _topo_kwargs(config) -> dict[str, Any]:
    p, m = config.maps, config.model
    objs = int(m.max_objects) if int(m.obj_feat_dim) > 0 else 0
    return dict(max_nodes=int(p.max_nodes), max_cands=int(p.max_cands),
                max_steps=int(p.max_steps), max_views=int(p.max_views), max_objects=objs,
                map_scale=int(p.map_scale), cell_size=float(p.cell_size),
                gasa_distances=str(p.gasa_distances))


# ---- inputs from a config ---------------------------------------------------------------------
@dataclasses.dataclass
class Inputs:
    """What a build reads; ``describe`` names the files (for the manifest and the hash)."""

    items: list
    scenes: Any
    store: Any
    describe: dict[str, Any]


def data_paths(config) -> dict[str, Path]:
    """The data folders a config points at (``data.*`` with their defaults under the root)."""
    d = config.data
    root = Path(d.root)
    return dict(root=root,
                connectivity=Path(d.connectivity_dir) if d.connectivity_dir
                else root / "connectivity",
                observations=Path(d.observations) if d.observations else root / "observations",
                maps=Path(d.maps_dir) if d.maps_dir else root / "maps")


def annotation_file(config, split: str) -> tuple[Path, str]:
    """(annotation file, reader dataset name) of ``split`` for a config."""
    from bevbert_jax.world import instructions

    d = config.data
    dataset = "r2r" if d.dataset == "synthetic" else str(d.dataset)
    if d.annotations:
        return Path(str(d.annotations).format(split=split)), dataset
    return instructions.annotation_path(data_paths(config)["root"], dataset, split), dataset


def load_inputs(config, split: str) -> Inputs:
    """Annotations of ``split``, the navigation graphs and the observation store of a config."""
    from bevbert_jax.world import instructions, observations, tokenizers

    paths = data_paths(config)
    ann, dataset = annotation_file(config, split)
    items = instructions.load_annotations(ann, dataset=dataset,
                                          tokenizer=tokenizers.tokenizer_from_config(config),
                                          max_len=int(config.model.max_text_len))
    scenes = scenes_lib.Scenes(paths["connectivity"])
    if not paths["observations"].exists():
        raise DataError(f"observation store {paths['observations']} does not exist; set "
                        "--config.data.observations or build the world first")
    store = observations.open_store(paths["observations"])
    ann_stat = ann.stat()
    return Inputs(items, scenes, store, dict(
        annotations=str(ann.resolve()), annotations_bytes=ann_stat.st_size,
        connectivity=str(paths["connectivity"].resolve()),
        observations=str(paths["observations"].resolve())))


# ---- fingerprint ------------------------------------------------------------------------------
def build_sizes(config) -> dict[str, Any]:
    """The batch sizes and conventions a build (and its reader) depends on."""
    s = batch.sizes(config)
    s.update(view_angle_frame=str(config.maps.view_angle_frame),
             pad_id=int(config.model.pad_token_id))
    return s


def config_hash(config, describe: dict[str, Any] | None = None) -> str:
    """Hash of everything that changes the records and texts: the maps group, sizes, inputs
    and the tokenizer file's checksum (``data.vocab``)."""
    from bevbert_jax import config_lib
    from bevbert_jax.world import tokenizers

    blob = dict(maps=config_lib.to_json_dict(config.maps), sizes=build_sizes(config),
                inputs=describe or {}, tokenizer=tokenizers.tokenizer_fingerprint(config),
                version=VERSION)
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]


# ---- atomic files -----------------------------------------------------------------------------
def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _atomic_npy(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.save(f, arr)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_manifest(out: Path, manifest: dict) -> None:
    _atomic_bytes(out / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())


def _owned(out: Path) -> list[Path]:
    pats = ("records-*.array_record", "records-*.array_record.tmp", "*.npy", "*.npy.tmp",
            "instr_ids.json", "instr_ids.json.tmp", MANIFEST, MANIFEST + ".tmp")
    return [p for pat in pats for p in out.glob(pat)]


# ---- the build --------------------------------------------------------------------------------
Hook = Callable[[str, int, int], None]


def build_maps(config, out_dir: str | os.PathLike, *, split: str = "train",
               inputs: Inputs | None = None, shard_size: int = DEFAULT_SHARD_SIZE,
               overwrite: bool = False, progress: bool = True,
               hook: Hook | None = None) -> dict[str, Any]:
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

    Returns:
      The final manifest.
    """
    from array_record.python.array_record_module import ArrayRecordWriter

    out = Path(out_dir)
    inputs = inputs if inputs is not None else load_inputs(config, split)
    plan = make_plan(inputs.items)
    seen = data_sizes(plan, inputs.scenes)
    check_data_sizes(config, seen, split)  # before anything is written
    chash, phash = config_hash(config, inputs.describe), plan.digest()
    out.mkdir(parents=True, exist_ok=True)
    old = None
    if (out / MANIFEST).is_file():
        old = json.loads((out / MANIFEST).read_text())
        if old.get("config_hash") != chash or old.get("plan_hash") != phash:
            if not overwrite and (old.get("complete") or old.get("shards")):
                raise DataError(f"{out} holds maps built with another config or inputs (config "
                                f"hash {old.get('config_hash')} / plan {old.get('plan_hash')}, "
                                f"now {chash} / {phash}); use another --out or --overwrite")
            old = None
    if old is None:
        for f in _owned(out):
            f.unlink()
    elif old.get("complete"):
        return old
    for f in out.glob("*.tmp"):  # left by a killed build: never part of the result
        f.unlink()

    num_shards = (len(plan.records) + shard_size - 1) // shard_size
    if old is not None and old.get("shard_size") != shard_size:
        shard_size = int(old["shard_size"])  # resume with the layout already on disk
        num_shards = (len(plan.records) + shard_size - 1) // shard_size
    items = inputs.items
    lengths = np.array([len(it.instr_encoding) for it in items], np.int32)
    L = int(config.model.max_text_len)
    pad = int(config.model.pad_token_id)
    text = np.full((len(items), L), pad, np.int32)
    for i, it in enumerate(items):
        enc = list(it.instr_encoding)
        if len(enc) > L:  # keep the closing token last
            enc = enc[: L - 1] + enc[-1:]
        text[i, :len(enc)] = enc
    lengths = np.minimum(lengths, L)
    _atomic_npy(out / "samples.npy", plan.samples)
    _atomic_npy(out / "text.npy", text)
    _atomic_npy(out / "text_len.npy", lengths)
    _atomic_bytes(out / "instr_ids.json", json.dumps([it.instr_id for it in items]).encode())

    done = {int(s["index"]): s for s in (old or {}).get("shards", [])
            if (out / s["file"]).is_file() and (out / s["file"]).stat().st_size == s["bytes"]}
    manifest = dict(format=FORMAT, version=VERSION, split=split, config_hash=chash,
                    plan_hash=phash, sizes=build_sizes(config), data_sizes=seen,
                    maps=_maps_dict(config),
                    inputs=inputs.describe, shard_size=shard_size, num_shards=num_shards,
                    num_records=len(plan.records), num_samples=int(len(plan.samples)),
                    num_instructions=len(items), num_paths=len(plan.paths),
                    shards=[done[k] for k in sorted(done)], complete=False)
    _write_manifest(out, manifest)

    builder = RecordBuilder(config, inputs.scenes, inputs.store,
                            inputs.describe.get("observations", "the observation store"))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(plan.records), desc=f"build-maps {split}", unit="rec",
                   initial=sum(int(s["num_records"]) for s in done.values()))
    try:
        for k in range(num_shards):
            if k in done:
                continue
            name = SHARD_PATTERN.format(k)
            final, tmp = out / name, out / (name + ".tmp")
            lo, hi = k * shard_size, min((k + 1) * shard_size, len(plan.records))
            writer = ArrayRecordWriter(str(tmp), "group_size:1")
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
                os.replace(tmp, final)
                _fsync_dir(out)
            finally:
                if writer is not None:
                    writer.close()
                if tmp.exists():
                    tmp.unlink()
            done[k] = dict(index=k, file=name, num_records=hi - lo,
                           bytes=final.stat().st_size, payload_bytes=nbytes)
            manifest["shards"] = [done[j] for j in sorted(done)]
            _write_manifest(out, manifest)
            if hook is not None:
                hook("shard", k, -1)
    finally:
        if bar is not None:
            bar.close()
    manifest["complete"] = True
    manifest["total_bytes"] = int(sum(s["bytes"] for s in done.values()))
    _write_manifest(out, manifest)
    return manifest


def _maps_dict(config) -> dict[str, Any]:
    from bevbert_jax import config_lib

    return config_lib.to_json_dict(config.maps)


def remove_maps(out_dir: str | os.PathLike) -> None:
    """Deletes a maps folder's own files (and the folder when it is left empty)."""
    out = Path(out_dir)
    for f in _owned(out):
        f.unlink()
    if out.is_dir() and not any(out.iterdir()):
        shutil.rmtree(out)


# ---- reading ----------------------------------------------------------------------------------
class MapsDataset:
    """Random access to a built maps folder; ``ds[i]`` is one finished sample (numpy).

    Also a grain ``RandomAccessDataSource`` (``len`` and ``__getitem__``; picklable: files are
    reopened lazily in each worker process).

    Args:
      directory: the split's maps folder (with ``manifest.json``).
      store: the observation store (default: ``open_store`` of the manifest's path).
      allow_incomplete: read the finished shards of an interrupted build (samples whose
        records are not built yet raise IndexError).
    """

    def __init__(self, directory: str | os.PathLike, store=None, *,
                 allow_incomplete: bool = False):
        self.directory = Path(directory)
        path = self.directory / MANIFEST
        if not path.is_file():
            raise DataError(f"{self.directory} is not a maps folder (no {MANIFEST}); run "
                            "bevbert-jax build-maps --out DIR first")
        self.manifest = json.loads(path.read_text())
        if self.manifest.get("format") != FORMAT or self.manifest.get("version") != VERSION:
            raise DataError(f"{path}: format {self.manifest.get('format')} v"
                            f"{self.manifest.get('version')}, expected {FORMAT} v{VERSION}; "
                            "rebuild it")
        if not self.manifest.get("complete") and not allow_incomplete:
            raise DataError(f"{self.directory}: the build is not complete "
                            f"({len(self.manifest['shards'])}/{self.manifest['num_shards']} "
                            "shards); rerun build-maps with the same arguments to finish it")
        self.sizes = self.manifest["sizes"]
        self._load_index()
        self._store = store
        self._readers: dict[int, Any] = {}
        self._shards = {int(s["index"]): s for s in self.manifest["shards"]}
        self._instr_ids: list[str] | None = None

    def __getstate__(self):
        # Open files do not travel to worker processes: readers and the store are reopened
        # lazily there (the store from the manifest's observation path).
        state = dict(self.__dict__)
        state["_readers"] = {}
        state["_store"] = None
        for k in ("samples", "text", "text_len"):
            state.pop(k)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._load_index()

    def _load_index(self) -> None:
        self.samples = np.load(self.directory / "samples.npy", mmap_mode="r")
        self.text = np.load(self.directory / "text.npy", mmap_mode="r")
        self.text_len = np.load(self.directory / "text_len.npy", mmap_mode="r")

    @property
    def store(self):
        if self._store is None:
            from bevbert_jax.world import observations

            path = self.manifest["inputs"].get("observations")
            if not path or not Path(path).exists():
                raise DataError(f"{self.directory}: observation store {path!r} not found; pass "
                                "open_maps(DIR, store=...)")
            self._store = observations.open_store(path)
        return self._store

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    @property
    def num_records(self) -> int:
        return int(self.manifest["num_records"])

    def record(self, r: int) -> dict[str, Any]:
        """The raw (compact, unpadded) record ``r``."""
        from array_record.python.array_record_module import ArrayRecordReader

        size = int(self.manifest["shard_size"])
        k, off = divmod(int(r), size)
        if k not in self._shards:
            raise IndexError(f"record {r} is in shard {k}, which is not built yet")
        reader = self._readers.get(k)
        if reader is None:
            reader = self._readers[k] = ArrayRecordReader(
                str(self.directory / self._shards[k]["file"]))
        return decode_record(reader.read([off])[0])

    def meta(self, i: int) -> dict[str, Any]:
        """Ids of sample ``i``: instruction id, scan, walked viewpoints, t, path length."""
        if self._instr_ids is None:
            self._instr_ids = json.loads((self.directory / "instr_ids.json").read_text())
        instr, r, t, n = (int(x) for x in self.samples[i])
        rec = self.record(r)
        return dict(instr_id=self._instr_ids[instr], scan=rec["scan"], vps=list(rec["vps"]),
                    t=t, path_len=n, record=r, kappa_vps=list(rec["kappa_vps"]),
                    node_vps=list(rec["node_vps"]), node_positions=rec["node_positions"],
                    edges=rec["edges"], heading=float(rec["step_headings"][-1]))

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)})")
        instr, r, _, _ = (int(x) for x in self.samples[i])
        out = self.finish(self.record(r))
        L = self.sizes["L"]
        out["txt_ids"] = np.asarray(self.text[instr], np.int32)
        out["txt_mask"] = np.arange(L) < int(self.text_len[instr])
        return out

    def finish(self, rec: dict[str, Any]) -> dict[str, np.ndarray]:
        """Pads a record to the batch layout and finishes its metric map from the store."""
        s = self.sizes
        T, V, N, S, F, Dg = s["T"], s["V"], s["N"], s["S"], s["F"], s["Dg"]
        scan, store = rec["scan"], self.store
        out: dict[str, np.ndarray] = {}
        feats = np.zeros((T, V, F), np.float32)  # [T, V, F]
        for k, vp in enumerate(rec["vps"]):
            vf = store.get(scan, vp, fields=("view_feats",))["view_feats"]
            if vf.shape != (geometry.NUM_VIEWS, F):
                raise DataError(f"scan {scan} viewpoint {vp}: view_feats has shape {vf.shape}, "
                                f"the config expects {(geometry.NUM_VIEWS, F)} "
                                "(model.view_feat_dim)")
            feats[k, :geometry.NUM_VIEWS] = vf
        out["pano_feats"] = feats
        out.update(pano_fields(rec["pano_heading"], rec["pano_elevation"], rec["pano_nav"],
                               rec["step_headings"], T, V, s["view_angle_frame"], s["A"]))
        n = len(rec["node_cell"])
        cnt = rec["node_view_count"].astype(np.int64)
        idx = np.zeros((N, s["K"]), np.int32)
        w = np.zeros((N, s["K"]), np.float32)
        width = rec["node_view_idx"].shape[1]
        idx[:n, :width] = rec["node_view_idx"]
        cols = np.arange(s["K"])[None, :]
        w[:n] = np.where(cols < cnt[:, None], 1.0 / np.maximum(cnt, 1)[:, None], 0.0)
        out["node_view_idx"], out["node_view_w"] = idx, w
        out["node_step_ids"] = _pad(rec["node_step_ids"], (N,), np.int32)
        out["node_loc_fts"] = _pad(rec["node_loc_fts"], (N, batch.LOC_DIM), np.float32)
        out["node_mask"] = np.arange(N) < n
        out["node_visited"] = _pad(rec["node_visited"], (N,), bool)
        out["node_dists"] = _pad(rec["node_dists"], (N, N), np.float32)
        cell = np.full(N, -1, np.int32)
        cell[:n] = rec["node_cell"]
        out["node_cell"] = cell
        nav = np.zeros(S * S, bool)
        nav[cell[cell >= 0]] = True
        out["map_nav"] = nav.reshape(S, S)
        out["map_start_loc_fts"] = np.asarray(rec["map_start_loc_fts"], np.float32)
        grids, sems = [], []
        for vp in rec["kappa_vps"]:
            obs = store.get(scan, vp, fields=tuple(f for f in ("grid_feats", "semantics")
                                                  if f in store.fields))
            g = obs["grid_feats"]
            if g.shape[-1] != Dg:
                raise DataError(f"scan {scan} viewpoint {vp}: grid_feats has {g.shape[-1]} "
                                f"channels, the config expects {Dg} (model.grid_feat_dim)")
            grids.append(g.reshape(-1, Dg))
            if "semantics" in obs:
                sems.append(np.asarray(obs["semantics"]).reshape(-1))
        cells = np.asarray(rec["point_cells"]).reshape(-1).astype(np.int64)
        means, counts = metric.mean_by_cell(np.concatenate(grids), cells, S * S)
        out["map_feats"] = means.reshape(S, S, Dg)
        out["map_mask"] = (counts > 0).reshape(S, S)
        labels = np.zeros((S, S, s["C"]), np.float32)
        if len(sems) == len(grids):
            lab = metric.semantic_labels(np.concatenate(sems), cells, S * S)
            labels[..., :lab.shape[-1]] = lab.reshape(S, S, -1)[..., :s["C"]]
        out["msi_labels"] = labels
        out["hsap_target"] = np.int32(rec["hsap_target"])
        out["hsap_local_target"] = np.int32(rec["hsap_local_target"])
        return out

    def grain_source(self) -> MapsDataset:
        """This dataset as a grain data source (it already implements the protocol)."""
        return self

    def __repr__(self) -> str:
        m = self.manifest
        return (f"MapsDataset({str(self.directory)!r}, split={m['split']!r}, samples={len(self)},"
                f" records={m['num_records']}, complete={m['complete']})")


def _pad(arr, shape, dtype) -> np.ndarray:
    out = np.zeros(shape, dtype)
    a = np.asarray(arr)
    out[tuple(slice(0, d) for d in a.shape)] = a
    return out


def open_maps(directory: str | os.PathLike, store=None, *, split: str | None = None,
              allow_incomplete: bool = False) -> MapsDataset:
    """Opens a built maps folder (``directory`` or ``directory/split``) for reading."""
    d = Path(directory)
    if split is not None and not (d / MANIFEST).is_file():
        d = d / split
    return MapsDataset(d, store, allow_incomplete=allow_incomplete)
