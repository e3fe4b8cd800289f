"""Skyboxes + connectivity + encoders -> our observation store (views, grid, depth[, semantics]).

Per viewpoint (:func:`extract_features`): the 36 views rendered at the view features' settings
(:data:`render.PANO_VIEWS`) through the view encoder (its embedding; timm's with its 1000
logits, as DUET's files), the 12 horizon views at 90 degrees, at the grid encoder's input size
(224 x 224 for a ViT-B/16), through the grid encoder (its patch tokens, 14 x 14), the depth
skybox rendered at the same 12 views at 224 x 224 and pooled to 14 x 14 over known pixels, in
metres. Semantics need the Habitat meshes: they are copied
from a store the user has (the authors' ``semantic_14x14.hdf5`` or any observation store).

Batches of viewpoints are split over every local device (``jax.local_devices()``), and the
viewpoints over every process (host) of a ``jax.distributed`` run; JPEG/PNG decoding runs in
threads ahead of the device. The store is written shard by shard and a
stopped run resumes where it stopped; a store made with other encoders or settings is refused.
"""

from __future__ import annotations

import collections
import concurrent.futures
import functools
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from bevbert_jax import checksum, fileio, geometry, locks
from bevbert_jax.errors import DataError
from bevbert_jax.features import camera_depth, render, skybox
from bevbert_jax.features.encode import Encoder
from bevbert_jax.world import scenes
from bevbert_jax.world.observations import (
    ArrayStore,
    ArrayStoreWriter,
    ObservationStore,
    viewpoint_bytes,
)

Key = tuple[str, str]


def viewpoints(connectivity_dir: str | os.PathLike, scans: Sequence[str] | None = None):
    """``[(scan, vp, rotation [3, 3])]`` of every included viewpoint, scans in order."""
    conn = Path(connectivity_dir)
    if scans is None:
        scans = scenes.list_scans(conn)
        if not scans:
            raise DataError(f"{conn} holds no *_connectivity.json files; pass --connectivity DIR")
    out = []
    for scan in scans:
        p = scenes.connectivity_path(conn, scan)
        if not p.is_file():
            raise DataError(f"{p} does not exist: scan {scan!r} is not in {conn}")
        try:
            entries = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{p} is not valid JSON ({e}); download it again") from None
        for k, v in enumerate(entries):
            if not isinstance(v, dict) or "image_id" not in v or "pose" not in v:
                raise DataError(f"{p}: entry {k} has no image_id and pose; download it again")
            if v.get("included", True):
                where = f"{p}, viewpoint {v['image_id']}"
                out.append((scan, v["image_id"], skybox.pose_rotation(v["pose"], where)))
    return out


def _read(scans_dir, source: str, item):
    scan, vp, rot = item
    faces = skybox.read_faces(scans_dir, scan, vp, source)
    return faces, _depth(scans_dir, scan, vp, faces), rot


def _depth(scans_dir, scan: str, vp: str, faces: np.ndarray) -> np.ndarray:
    """The depth skybox where the simulator's script made one, else made from Matterport's
    undistorted depth images and camera parameters at the faces' size."""
    if skybox.depth_path(scans_dir, scan, vp).is_file() or not camera_depth.has_cameras(
        scans_dir, scan
    ):
        return skybox.read_depth(scans_dir, scan, vp)
    cams = _cameras(str(scans_dir), scan)
    return camera_depth.depth_faces(
        scans_dir, scan, vp, size=faces.shape[1], cameras=cams, guide=faces
    )


@functools.lru_cache(maxsize=2)  # a scan's viewpoints are read one after another
def _cameras(scans_dir: str, scan: str) -> dict:
    return camera_depth.read_cameras(scans_dir, scan)


def grid_spec(grid_enc: Encoder) -> render.ViewSpec:
    """The horizon views at the grid encoder's input size (224 for a ViT-B/16)."""
    return render.GRID_VIEWS._replace(height=grid_enc.cfg.image, width=grid_enc.cfg.image)


@functools.lru_cache(maxsize=4)  # one compile per (encoders, views, devices)
def _step_fn(view_enc: Encoder, grid_enc: Encoder, pano: render.ViewSpec, sharding):
    gspec = grid_spec(grid_enc)

    def step(vparams, gparams, faces, depth, rot):
        def one(f, d, r):
            views = render.render_rgb(f, r, pano)
            grid = render.render_rgb(f, r, gspec)
            dep = render.pool_depth(render.render_depth(d, r, render.GRID_VIEWS))
            return views, grid, dep

        views, grid, dep = jax.vmap(one)(faces, depth, rot)
        b = faces.shape[0]
        vf = view_enc.view_features(vparams, views.reshape(-1, *views.shape[2:]))
        gf = grid_enc.apply(gparams, grid.reshape(-1, *grid.shape[2:]))["patch_tokens"]
        g = geometry.GRID
        return vf.reshape(b, len(pano.views), -1), gf.reshape(b, 12, g, g, -1), dep

    return jax.jit(step, in_shardings=(None, None, sharding, sharding, sharding))


def store_attrs(view_enc, grid_enc, view_w, grid_w, pano, source, semantics) -> dict:
    """What the store was made from: a resumed run must agree."""

    def enc(e, w):
        return {"encoder": e.name, "weights": Path(w).name, "sha256": checksum.file_sha256(w)[0]}

    return {
        "made_by": "bevbert-jax extract-features",
        "views": {**enc(view_enc, view_w), "render": list(pano)},
        "grid": {**enc(grid_enc, grid_w), "render": list(grid_spec(grid_enc))},
        "skybox": source,
        "semantics": semantics,
    }


def _check_out(out: Path, attrs: dict) -> None:
    """Refuses a folder that holds anything but this extraction's store and host parts."""
    manifest = out / "manifest.json"
    if manifest.is_file():
        old = json.loads(manifest.read_text()).get("attrs", {})
        if old.get("made_by") != attrs["made_by"]:
            raise DataError(
                f"{out} holds an observation store extract-features did not write; extract "
                "into another folder (--observations DIR)"
            )
        if old != attrs:
            diff = sorted(k for k in set(old) | set(attrs) if old.get(k) != attrs.get(k))
            raise DataError(
                f"{out} holds features made otherwise ({', '.join(diff)} differ); "
                "extract into another folder (--observations DIR)"
            )
    elif out.exists() and any(not p.name.startswith(PART) for p in out.iterdir()):
        raise DataError(f"{out} exists and is not an observation store; pass another folder")


PART = "part-"  # one host's share while several hosts extract, merged into the store at the end


def extract_features(
    scans_dir: str | os.PathLike,
    connectivity_dir: str | os.PathLike,
    out: str | os.PathLike,
    view_enc: Encoder,
    grid_enc: Encoder,
    attrs: dict,
    *,
    scans: Sequence[str] | None = None,
    semantics: ObservationStore | None = None,
    batch_per_device: int = 1,
    pano: render.ViewSpec = render.PANO_VIEWS,
    source: str = "auto",
    shard_size: int = 1024,
    progress: bool = True,
    say: Callable[[str], None] = print,
    process: tuple[int, int] | None = None,
    barrier: Callable[[], None] | None = None,
) -> dict[str, int]:
    """Writes (or resumes) the observation store ``out``; returns ``{"written", "kept"}``.

    With several processes (``process`` = (index, count), default JAX's), each extracts every
    ``count``-th viewpoint still missing into ``out/part-{index}-of-{count}``; after
    ``barrier`` (default: every process reaching it) process 0 moves the parts' shards into
    ``out``.
    """

    if grid_enc.cfg.grid != geometry.GRID:
        raise DataError(
            f"the grid encoder gives {grid_enc.cfg.grid} x {grid_enc.cfg.grid} patches; the "
            f"store holds {geometry.GRID} x {geometry.GRID} (a ViT-B/16 at 224 px)"
        )
    pi, pn = process or (jax.process_index(), jax.process_count())
    items = viewpoints(connectivity_dir, scans)
    fields = {
        "view_feats": ((len(pano.views), view_enc.view_dim), "float16"),
        "grid_feats": ((12, geometry.GRID, geometry.GRID, grid_enc.cfg.width), "float16"),
        "depth": ((12, geometry.GRID, geometry.GRID), "float32"),
    }
    if semantics is not None:
        fields["semantics"] = ((12, geometry.GRID, geometry.GRID), "uint8")
        missing = [(s, v) for s, v, _ in items if (s, v) not in semantics]
        if missing:
            raise DataError(
                f"{semantics.path} has no semantics for {len(missing)} of the {len(items)} "
                f"viewpoints (e.g. {missing[0][0]}_{missing[0][1]})"
            )
    out = Path(out)
    part = f"process {pi} of {pn}" if pn > 1 else ""
    with locks.hold(out, "extract-features", part=part, say=say):
        attrs = json.loads(json.dumps(attrs))  # as the manifest will hold them
        _check_out(out, attrs)
        done = set()
        if (out / "manifest.json").is_file():
            done = set(ArrayStore(out, allow_incomplete=True).keys())
        mine = [it for it in items if (it[0], it[1]) not in done][pi::pn]
        target = out if pn == 1 else out / f"{PART}{pi:03d}-of-{pn:03d}"
        counts = {"written": 0, "kept": len(done)}
        need = viewpoint_bytes(fields) * len(mine)
        # a full disk: the store stays incomplete, a rerun continues it
        with fileio.no_space_is_one_line(target, "the features", need):
            with ArrayStoreWriter(
                target, fields, shard_size=shard_size, mode="a", attrs=attrs
            ) as w:
                todo = [it for it in mine if (it[0], it[1]) not in w]
                counts["kept"] += len(mine) - len(todo)
                if counts["kept"]:
                    say(f"{out}: {counts['kept']} viewpoints already extracted; {len(todo)} to go")
                counts["written"] = _write_features(
                    w, todo, scans_dir, source, view_enc, grid_enc, pano, semantics,
                    batch_per_device, progress,
                )  # fmt: skip
        if pn > 1:
            if barrier is None:
                from jax.experimental import multihost_utils

                multihost_utils.sync_global_devices("extract-features: parts written")
            else:
                barrier()
            if pi == 0:
                merge_parts(out, fields, shard_size, attrs)
        return counts


def _write_features(
    w, todo, scans_dir, source, view_enc, grid_enc, pano, semantics, batch_per_device, progress
) -> int:
    """Encodes ``todo``'s viewpoints on the local devices in batches (reading two batches
    ahead) into the store writer ``w``; returns how many it wrote."""
    from tqdm import tqdm

    devices = jax.local_devices()
    mesh = jax.sharding.Mesh(np.array(devices), ("data",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    step = _step_fn(view_enc, grid_enc, pano, sharding)
    bsz = batch_per_device * len(devices)
    batches = [todo[i : i + bsz] for i in range(0, len(todo), bsz)]
    bar = tqdm(total=len(todo), desc="extract-features", unit="viewpoint", disable=not progress)
    written, sizes, odd = 0, None, []
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        pending = [pool.map(lambda it: _read(scans_dir, source, it), b) for b in batches[:2]]
        for i, b in enumerate(batches):
            loaded = list(pending.pop(0))
            if i + 2 < len(batches):
                pending.append(pool.map(lambda it: _read(scans_dir, source, it), batches[i + 2]))
            sizes = sizes or collections.Counter(map(_sizes, loaded)).most_common(1)[0][0]
            fits = [_sizes(x) == sizes for x in loaded]
            odd += [
                _odd_size(it, x, sizes, scans_dir, source)
                for it, x, f in zip(b, loaded, fits)
                if not f
            ]
            b = [it for it, f in zip(b, fits) if f]
            loaded = [x for x, f in zip(loaded, fits) if f]
            if not b:
                continue
            loaded += [loaded[-1]] * (bsz - len(loaded))  # pad the last batch
            f, d, r = (np.stack(x) for x in zip(*loaded))
            vf, gf, dep = jax.device_get(
                step(view_enc.params, grid_enc.params, f, d, r.astype(np.float32))
            )
            for k, (scan, vp, _) in enumerate(b):
                row = dict(view_feats=vf[k], grid_feats=gf[k], depth=dep[k])
                if semantics is not None:
                    row["semantics"] = semantics.get(scan, vp, ["semantics"])["semantics"]
                w.add(scan, vp, **row)
            written += len(b)
            bar.update(len(b))
    bar.close()
    if odd:
        raise DataError(
            f"{len(odd)} skyboxes of another size than the other viewpoints', e.g. {odd[0]}; "
            f"the other {written} viewpoints are written: remake those skyboxes at that size "
            "and rerun to add them"
        )
    return written


def _sizes(loaded) -> tuple[int, int]:
    return int(loaded[0].shape[1]), int(loaded[1].shape[1])


def _odd_size(item, loaded, sizes: tuple[int, int], scans_dir, source: str) -> str:
    """What is wrong with a viewpoint whose faces are not ``sizes`` (they are encoded in
    batches, so every viewpoint's faces have one size): its file, its size, the others'."""
    scan, vp, _ = item
    got = _sizes(loaded)
    if got[0] == sizes[0]:
        what, i, path = "depth faces", 1, skybox.depth_path(scans_dir, scan, vp)
    elif skybox.faces_source(scans_dir, scan, vp, source) == "small":
        what, i, path = "faces", 0, skybox.small_path(scans_dir, scan, vp)
    else:
        what, i, path = "faces", 0, skybox.face_paths(scans_dir, scan, vp)[0]
    return f"{path} ({what} of {got[i]} pixels, the others' {sizes[i]})"


def merge_parts(out: Path, fields: dict, shard_size: int, attrs: dict) -> int:
    """Moves every host part's shards into the store ``out`` and removes the parts' folders."""
    moved = 0
    with ArrayStoreWriter(out, fields, shard_size=shard_size, mode="a", attrs=attrs) as w:
        for part in sorted(p for p in out.iterdir() if p.name.startswith(PART) and p.is_dir()):
            if (part / "manifest.json").is_file():
                moved += w.absorb(part)
            for leftover in part.glob("*.partial"):  # a part writer's unfinished shard
                leftover.unlink()
            part.rmdir()  # only this extraction's files were there, and they moved
    return moved


__all__ = ["extract_features", "merge_parts", "store_attrs", "viewpoints"]
