"""Reading a built maps folder: :class:`MapsDataset`, a random-access source of finished samples.

``ds[i]`` reads sample ``i``'s record (see :mod:`bevbert_jax.maps.records`), scatters the
metric map it holds (or, for records built with ``maps.metric_in_records=False``, averages the
kappa-order nodes' grid features and semantics from the observation store), reads the views
and pads everything to the batch layout of :mod:`bevbert_jax.batch`. It is also a
grain ``RandomAccessDataSource``. The writer is :mod:`bevbert_jax.maps.build`.

With objects (``model.obj_feat_dim > 0``) it also fills ``obj_feats``, ``obj_angles`` (the
object's direction in ``maps.view_angle_frame``, as ``pano_angles``), ``obj_boxes``,
``obj_mask`` for every walked step in the record's slot order, ``mrc_probs`` (the stored class
distributions of the current = last step's objects) and ``og_target`` (the slot of the
instruction's target object among the current step's objects, -1 if it is not there), reading
the object store (:mod:`bevbert_jax.world.objects`). ``mrc_mask`` is the MRC example
builder's (:mod:`bevbert_jax.pretrain.tasks`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from array_record.python.array_record_module import ArrayRecordReader

from bevbert_jax import batch, checksum, geometry
from bevbert_jax.errors import DataError
from bevbert_jax.maps import check, metric
from bevbert_jax.maps.records import MANIFEST, decode_record
from bevbert_jax.maps.topo import pano_fields
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import observations
from bevbert_jax.world.classes import NUM_CLASSES


# ---- reading ----------------------------------------------------------------------------------
class MapsDataset:
    """Random access to a built maps folder; ``ds[i]`` is one finished sample (numpy).

    Also a grain ``RandomAccessDataSource`` (``len`` and ``__getitem__``; picklable: files are
    reopened lazily in each worker process).

    Args:
      directory: the split's maps folder (with ``manifest.json``).
      store: the observation store (default: ``open_store`` of the manifest's path).
      objects: the object store of a build with objects (default: the manifest's file).
      allow_incomplete: read the finished shards of an interrupted build (samples whose
        records are not built yet raise IndexError).
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        store=None,
        *,
        objects=None,
        allow_incomplete: bool = False,
    ):
        self.directory = Path(directory)
        path = self.directory / MANIFEST
        if not path.is_file():
            raise DataError(
                f"{self.directory} is not a maps folder (no {MANIFEST}); run "
                "bevbert-jax build-maps --maps DIR first"
            )
        self.manifest = check.read_manifest(self.directory)
        if not self.manifest.get("complete") and not allow_incomplete:
            raise DataError(
                f"{self.directory}: the build is not complete "
                f"({len(self.manifest['shards'])}/{self.manifest['num_shards']} "
                "shards); rerun build-maps with the same arguments to finish it"
            )
        self.sizes = self.manifest["sizes"]
        self._load_index()
        self._store = store
        self._store_checked = False
        self._objects = objects
        self._readers: dict[int, Any] = {}
        self._shards = {int(s["index"]): s for s in self.manifest["shards"]}
        self._instr_ids: list[str] | None = None

    def __getstate__(self):
        # Open files do not travel to worker processes: readers and the store are reopened
        # lazily there (the store from the manifest's observation path).
        state = dict(self.__dict__)
        state["_readers"] = {}
        state["_store"] = None
        state["_store_checked"] = False
        for k in ("samples", "text", "text_len", "obj_targets"):
            state.pop(k, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._load_index()

    def _damaged(self, name: str, problem: str) -> DataError:
        return DataError(
            f"{self.directory / name} is {problem}; {check.rebuild_hint(self.directory)}"
        )

    def _check_side_file(self, name: str) -> None:
        rec = self.manifest.get("files", {}).get(name, {})
        problem = checksum.check_file(self.directory / name, rec.get("bytes"), None, full=False)
        if problem:
            raise self._damaged(name, problem)

    def _load_index(self) -> None:
        for name in ("samples", "text", "text_len"):
            self._check_side_file(f"{name}.npy")
            try:
                arr = np.load(self.directory / f"{name}.npy", mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:
                raise self._damaged(f"{name}.npy", f"unreadable ({e})") from None
            setattr(self, name, arr)
        self.obj_targets = None  # int64 [I] target object id per instruction (-1: none)
        if check.OBJ_TARGETS in self.manifest.get("files", {}):
            self._check_side_file(check.OBJ_TARGETS)
            try:
                self.obj_targets = np.load(self.directory / check.OBJ_TARGETS)
            except (ValueError, OSError, EOFError) as e:
                raise self._damaged(check.OBJ_TARGETS, f"unreadable ({e})") from None

    @property
    def store(self):
        """The observation store, checked against the fingerprint recorded at build time (maps
        of a regenerated world are refused, not drawn over the new observations)."""
        if self._store is None:
            path = self.manifest["inputs"].get("observations")
            if not path or not Path(path).exists():
                raise DataError(
                    f"{self.directory}: observation store {path!r} not found; pass "
                    "open_maps(DIR, store=...)"
                )
            self._store = observations.open_store(path)
        if not self._store_checked:
            problem = check.store_problem(self.manifest, self._store)
            if problem:
                raise DataError(f"{self.directory}: {problem}")
            self._store_checked = True
        return self._store

    @property
    def objects(self):
        """The object store of a build with objects (the manifest's file unless given)."""
        if self._objects is None:
            inputs = self.manifest["inputs"]
            path = inputs.get("objects")
            if not path or not Path(path).exists():
                raise DataError(
                    f"{self.directory}: object store {path!r} not found; pass "
                    "open_maps(DIR, objects=...)"
                )
            self._objects = objects_lib.H5ObjectStore(path, self.sizes["Fo"], self.sizes["Cobj"])
        return self._objects

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    @property
    def num_records(self) -> int:
        return int(self.manifest["num_records"])

    def record(self, r: int) -> dict[str, Any]:
        """The raw (compact, unpadded) record ``r``."""
        size = int(self.manifest["shard_size"])
        k, off = divmod(int(r), size)
        if k not in self._shards:
            raise IndexError(f"record {r} is in shard {k}, which is not built yet")
        shard = self._shards[k]
        reader = self._readers.get(k)
        if reader is None:
            # the checksum once per shard and process: a flipped byte is refused, not trained on
            problem = check.shard_problem(self.directory, shard)
            if problem:
                raise self._damaged(shard["file"], problem)
            try:
                reader = ArrayRecordReader(str(self.directory / shard["file"]))
            except RuntimeError as e:
                raise self._damaged(shard["file"], f"corrupt ({_first_line(e)})") from None
            self._readers[k] = reader
        try:
            return decode_record(reader.read([off])[0])
        except (RuntimeError, ValueError, TypeError, msgpack.UnpackException) as e:
            raise self._damaged(
                shard["file"], f"corrupt at record {r} ({_first_line(e)})"
            ) from None

    def instr_ids(self) -> list[str]:
        """The instruction ids, by the instruction index of the samples table's first column."""
        if self._instr_ids is None:
            self._check_side_file("instr_ids.json")
            try:
                self._instr_ids = json.loads((self.directory / "instr_ids.json").read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise self._damaged("instr_ids.json", f"corrupt ({e})") from None
        return self._instr_ids

    def meta(self, i: int) -> dict[str, Any]:
        """Ids of sample ``i``: instruction id, scan, walked viewpoints, t, path length (and
        with objects the kept object ids per step and the instruction's target object)."""
        instr, r, t, n = (int(x) for x in self.samples[i])
        rec = self.record(r)
        return dict(
            instr_id=self.instr_ids()[instr],
            scan=rec["scan"],
            vps=list(rec["vps"]),
            t=t,
            path_len=n,
            record=r,
            kappa_vps=list(rec["kappa_vps"]),
            node_vps=list(rec["node_vps"]),
            node_positions=rec["node_positions"],
            edges=rec["edges"],
            heading=float(rec["step_headings"][-1]),
            obj_ids=[
                a.tolist()
                for a in np.split(np.asarray(rec["obj_ids"]), np.cumsum(rec["obj_count"])[:-1])
            ]
            if "obj_count" in rec
            else [],
            target_obj=None if self.obj_targets is None else int(self.obj_targets[instr]),
        )

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)})")
        instr, r, _, _ = (int(x) for x in self.samples[i])
        target = None if self.obj_targets is None else int(self.obj_targets[instr])
        out = self.finish(self.record(r), target_obj=target)
        out["txt_ids"], out["txt_mask"] = self.instruction(i)
        return out

    def instruction(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``i``'s ``(txt_ids [L] int32, txt_mask [L] bool)`` alone (no record read)."""
        instr = int(self.samples[int(i)][0])
        ids = np.asarray(self.text[instr], np.int32)
        return ids, np.arange(self.sizes["L"]) < int(self.text_len[instr])

    def finish(self, rec: dict[str, Any], target_obj: int | None = None) -> dict[str, np.ndarray]:
        """Pads a record to the batch layout, with its metric map and the store's views.

        ``target_obj``: the instruction's target object id (builds with objects; None or -1:
        none), for ``og_target``.
        """
        s = self.sizes
        T, V, N, S, F, Dg = s["T"], s["V"], s["N"], s["S"], s["F"], s["Dg"]
        scan, store = rec["scan"], self.store
        out: dict[str, np.ndarray] = {}
        feats = np.zeros((T, V, F), np.float32)  # [T, V, F]
        for k, vp in enumerate(rec["vps"]):
            vf = store.get(scan, vp, fields=("view_feats",))["view_feats"]
            if vf.shape != (geometry.NUM_VIEWS, F):
                raise DataError(
                    f"scan {scan} viewpoint {vp}: view_feats has shape {vf.shape}, "
                    f"the config expects {(geometry.NUM_VIEWS, F)} "
                    "(model.view_feat_dim)"
                )
            feats[k, : geometry.NUM_VIEWS] = vf
        out["pano_feats"] = feats
        out.update(
            pano_fields(
                rec["pano_heading"],
                rec["pano_elevation"],
                rec["pano_nav"],
                rec["step_headings"],
                T,
                V,
                s["view_angle_frame"],
                s["A"],
            )
        )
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
        out["map_nav"] = metric.navigability(cell[cell >= 0], S) > 0  # stop -> centre cell
        out["map_start_loc_fts"] = np.asarray(rec["map_start_loc_fts"], np.float32)
        if "map_cells" in rec:
            out.update(_stored_map(rec, S, Dg, s["C"]))
        else:
            out.update(self._averaged_map(rec, scan, store))
        out["hsap_target"] = np.int32(rec["hsap_target"])
        out["hsap_local_target"] = np.int32(rec["hsap_local_target"])
        if s.get("O", 0):
            out.update(self._object_fields(rec, target_obj))
        return out

    def _averaged_map(self, rec: dict[str, Any], scan: str, store) -> dict[str, np.ndarray]:
        """``map_feats``, ``map_mask``, ``msi_labels`` averaged from the kappa nodes' grids
        (records built with ``maps.metric_in_records=False``)."""
        s = self.sizes
        S, Dg = s["S"], s["Dg"]
        grids, sems = [], []
        fields = tuple(f for f in ("grid_feats", "semantics") if f in store.fields)
        for vp in rec["kappa_vps"]:
            obs = store.get(scan, vp, fields=fields)
            g = obs["grid_feats"]
            if g.shape[-1] != Dg:
                raise DataError(
                    f"scan {scan} viewpoint {vp}: grid_feats has {g.shape[-1]} "
                    f"channels, the config expects {Dg} (model.grid_feat_dim)"
                )
            grids.append(g.reshape(-1, Dg))
            if "semantics" in obs:
                sems.append(np.asarray(obs["semantics"]).reshape(-1))
        cells = np.asarray(rec["point_cells"]).reshape(-1).astype(np.int64)
        means, counts = metric.mean_by_cell(np.concatenate(grids), cells, S * S)
        labels = np.zeros((S, S, s["C"]), np.float32)
        if len(sems) == len(grids):
            lab = metric.semantic_labels(np.concatenate(sems), cells, S * S)
            labels[..., : lab.shape[-1]] = lab.reshape(S, S, -1)[..., : s["C"]]
        return dict(
            map_feats=means.reshape(S, S, Dg),
            map_mask=(counts > 0).reshape(S, S),
            msi_labels=labels,
        )

    def _object_fields(self, rec: dict[str, Any], target_obj: int | None) -> dict[str, Any]:
        """The object fields of a record (module doc), from the object store."""
        s = self.sizes
        T, O, Fo, A, C = s["T"], s["O"], s["Fo"], s["A"], s["Cobj"]  # noqa: E741
        if "obj_count" not in rec:
            raise DataError(
                f"{self.directory}: the records hold no objects but the build "
                f"expects {O} per step; {check.rebuild_hint(self.directory)}"
            )
        feats = np.zeros((T, O, Fo), np.float32)
        angles = np.zeros((T, O, A), np.float32)
        boxes = np.zeros((T, O, 3), np.float32)
        mask = np.zeros((T, O), bool)
        probs = np.zeros((O, C), np.float32)
        counts = np.asarray(rec["obj_count"], np.int64)
        ends = np.cumsum(counts)
        rows, ids = np.asarray(rec["obj_rows"], np.int64), np.asarray(rec["obj_ids"], np.int64)
        cur_ids = np.zeros(0, np.int64)
        last = len(rec["vps"]) - 1
        for k, vp in enumerate(rec["vps"]):
            n = int(counts[k])
            if n == 0:
                continue
            sel = slice(int(ends[k]) - n, int(ends[k]))
            objs = self.objects.get(rec["scan"], vp)
            if len(objs) <= int(rows[sel].max()) or not np.array_equal(
                objs.ids[rows[sel]], ids[sel]
            ):
                raise DataError(
                    f"scan {rec['scan']} viewpoint {vp}: the object store "
                    f"{self.objects.path} no longer holds the objects these maps "
                    f"were built with; {check.rebuild_hint(self.directory)}"
                )
            objs = objs.take(rows[sel])
            h = objs.headings.astype(np.float64)
            if s["view_angle_frame"] == "agent":
                h = h - float(rec["step_headings"][k])
            angles[k, :n] = geometry.angle_features(geometry.wrap_angle(h), objs.elevations, A)
            feats[k, :n] = objs.feats
            boxes[k, :n] = objs.boxes()
            mask[k, :n] = True
            if k == last:
                probs[:n] = objs.probs
                cur_ids = ids[sel]
        og = -1
        if target_obj is not None and target_obj >= 0:
            hit = np.flatnonzero(cur_ids == int(target_obj))
            og = int(hit[0]) if hit.size else -1
        return dict(
            obj_feats=feats,
            obj_angles=angles,
            obj_boxes=boxes,
            obj_mask=mask,
            mrc_probs=probs,
            og_target=np.int32(og),
        )

    def grain_source(self) -> MapsDataset:
        """This dataset as a grain data source (it already implements the protocol)."""
        return self

    def __repr__(self) -> str:
        m = self.manifest
        return (
            f"MapsDataset({str(self.directory)!r}, split={m['split']!r}, samples={len(self)},"
            f" records={m['num_records']}, complete={m['complete']})"
        )


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else type(e).__name__


def _stored_map(rec: dict[str, Any], S: int, Dg: int, C: int) -> dict[str, np.ndarray]:
    """``map_feats``, ``map_mask``, ``msi_labels`` scattered from a record's occupied cells."""
    cells = np.asarray(rec["map_cells"], np.int64)
    stored = np.asarray(rec["map_cell_feats"])
    if stored.shape != (cells.size, Dg):
        raise DataError(
            f"the record's metric map has shape {stored.shape}, the config expects "
            f"{(cells.size, Dg)} (model.grid_feat_dim); rebuild the maps with this config"
        )
    feats = np.zeros((S * S, Dg), np.float32)
    feats[cells] = stored
    mask = np.zeros(S * S, bool)
    mask[cells] = True
    labels = np.zeros((S * S, C), np.float32)
    if "map_cell_labels" in rec:
        bits = np.unpackbits(np.asarray(rec["map_cell_labels"]), axis=-1)
        labels[cells, : min(C, NUM_CLASSES)] = bits[:, : min(C, NUM_CLASSES)]
    return dict(
        map_feats=feats.reshape(S, S, Dg),
        map_mask=mask.reshape(S, S),
        msi_labels=labels.reshape(S, S, C),
    )


def _pad(arr, shape, dtype) -> np.ndarray:
    out = np.zeros(shape, dtype)
    a = np.asarray(arr)
    out[tuple(slice(0, d) for d in a.shape)] = a
    return out


def open_maps(
    directory: str | os.PathLike,
    store=None,
    *,
    split: str | None = None,
    objects=None,
    allow_incomplete: bool = False,
) -> MapsDataset:
    """Opens a built maps folder (``directory`` or ``directory/split``) for reading."""
    d = Path(directory)
    if split is not None and not (d / MANIFEST).is_file():
        d = d / split
    return MapsDataset(d, store, objects=objects, allow_incomplete=allow_incomplete)
