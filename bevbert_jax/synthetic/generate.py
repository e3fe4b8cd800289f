"""The synthetic world: procedurally generated houses written in the real datasets' formats.

``make_world(cfg, out)`` builds, deterministically from ``cfg.world.seed``:

- houses of typed rooms joined by doors and furnished with mpcat40 objects
  (:mod:`~bevbert_jax.synthetic.layout`), viewpoints on walkable floor and a navigation
  graph (:mod:`~bevbert_jax.synthetic.graph`);
- observations rendered from the floor plan by ray casting, with grid and pano features from a
  fixed seeded encoder (:mod:`~bevbert_jax.synthetic.render`);
- expert paths (shortest paths of ``path_min_edges``..``path_max_edges`` edges) with R2R-style
  instructions and REVERIE-style goal instructions with a target object
  (:mod:`~bevbert_jax.synthetic.language`).

House ``i`` depends only on ``(seed, i)``: adding houses never changes the existing ones. The
``val_seen`` split puts new paths in the first ``val_seen_houses`` training houses;
``val_unseen`` houses are new. Everything is written in the real formats, so the real-data code
paths read it::

  DIR/world.json                          manifest: seed, config, counts, files
  DIR/connectivity/{scan}_connectivity.json, scans.txt
  DIR/floorplans/{scan}.json              rooms, doors, walls, objects, viewpoints, edges
  DIR/observations/                       ArrayStore: view_feats, grid_feats, depth, semantics
  DIR/R2R/R2R_{split}.json, R2R_{split}_enc.json, R2R_{split}_enc.jsonl (pre-training)
  DIR/REVERIE/REVERIE_{split}.json, REVERIE_{split}_enc.jsonl, BBoxes.json
  DIR/REVERIE/objects.hdf5                object features in the authors' layout
                                          (:mod:`bevbert_jax.world.objects`)
  DIR/vocab.txt                           the word pieces of every instruction
                                          (``data.vocab='corpus'``)

The world is written to a temporary sibling folder ``.NAME.partial-PID`` and renamed into
place, so an interrupted run leaves no half world; the partial folder of a killed run is
removed by the next run (see :func:`clean_stale_partials`). ``--overwrite`` replaces only a
world folder make-world wrote (:func:`check_world_out`). The disk space a world needs is
estimated from its config first (:func:`estimate_bytes`; the default world is about 0.3 GB,
``r2r_pretrain``'s 768-d features about 3.5 GB); a disk that fills up anyway ends in a one-line
DataError, not a crash: observation shards are written with ordinary writes, never through a
memory map.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
import shutil
import socket
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from tqdm import tqdm

from bevbert_jax import fileio, geometry, locks
from bevbert_jax.checksum import human_bytes
from bevbert_jax.config.checks import check_world
from bevbert_jax.config.load import to_json_dict
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.maps import check
from bevbert_jax.synthetic import graph as graph_gen
from bevbert_jax.synthetic import language, layout, render
from bevbert_jax.synthetic.house import House
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import scenes, tokenizers
from bevbert_jax.world.observations import ArrayStoreWriter
from bevbert_jax.world.scenes import NavGraph
from bevbert_jax.world.tokenizers import BertTokenizer, tokenizer_from_config

logger = logging.getLogger(__name__)

FORMAT = "bevbert-jax synthetic world"
VERSION = 1
SPLITS = ("train", "val_seen", "val_unseen")
SPLIT_CODE = {"train": 11, "val_seen": 12, "val_unseen": 13}
REVERIE_CODE = 100
REVERIE_MAX_DIST = 3.0  # a REVERIE target is within this distance of its goal viewpoint (m)


def scan_id(index: int) -> str:
    """Scan id of house ``index`` (no underscore: keys are ``{scan}_{vp}``)."""
    return f"syn{index:04d}"


# ---- one house ---------------------------------------------------------------------------------


def default_workers(houses: int | None = None) -> int:
    """Processes that render houses when none is asked for: up to 2 (one per core), and 1 for
    a world of under 8 ``houses`` (a spawned worker takes seconds to start; a house about
    1-3 s on 2 cores)."""
    if houses is not None and houses < 8:
        return 1
    return min(2, os.cpu_count() or 1)


def house_tasks(wc) -> list[tuple[int, tuple[str, ...]]]:
    """(house index, splits it serves) for every house of the world, in order."""
    out = []
    for i in range(wc.train_houses):
        out.append((i, ("train", "val_seen") if i < wc.val_seen_houses else ("train",)))
    for i in range(wc.val_unseen_houses):
        out.append((wc.train_houses + i, ("val_unseen",)))
    return out


def build_house(wc, index: int) -> House:
    """The floor plan, viewpoints and graph of house ``index`` (no rendering)."""
    rng = np.random.default_rng([int(wc.seed), int(index), 1])
    house = layout.generate_floorplan(rng, wc, scan_id(index))
    graph_gen.make_graph(rng, house, wc)
    if len(house.vp_ids) < 2:
        raise ConfigError(
            f"house {house.scan} got {len(house.vp_ids)} viewpoints; lower "
            "world.viewpoint_spacing or raise world.room_min_size"
        )
    return house


def nav_graph(house: House) -> NavGraph:
    """The house's :class:`~bevbert_jax.world.scenes.NavGraph`."""
    e = house.edges
    w = np.linalg.norm(house.vp_pos[e[:, 0]] - house.vp_pos[e[:, 1]], axis=-1)
    return NavGraph(
        scan=house.scan,
        ids=list(house.vp_ids),
        positions=house.vp_pos,
        heights=np.full(len(house.vp_ids), house.camera_height),
        edges=e,
        weights=w,
    )


def eligible_paths(graph: NavGraph, lo: int, hi: int) -> list[list[int]]:
    """Shortest paths (by length) with ``lo``..``hi`` edges, for every ordered node pair."""
    return [
        graph.shortest_path_indices(i, int(j))
        for i in range(graph.num_nodes)
        for j in scenes.path_ends(graph, i, lo, hi)
    ]


def _sample_r2r(graph, wc, rng, n: int, exclude: set) -> list[tuple[list[int], float]]:
    paths = [
        p
        for p in eligible_paths(graph, wc.path_min_edges, wc.path_max_edges)
        if (p[0], p[-1]) not in exclude
    ]
    if not paths:
        raise ConfigError(
            f"house {graph.scan}: no shortest path has {wc.path_min_edges}..{wc.path_max_edges} "
            f"edges (the graph has {graph.num_nodes} viewpoints, diameter "
            f"{int(np.max(graph.hops[np.isfinite(graph.hops)]))} edges); lower "
            "world.path_min_edges or raise world.rooms_min / world.room_min_size"
        )
    pick = rng.permutation(len(paths))[:n]
    return [(paths[k], float(rng.uniform(0, 2 * math.pi))) for k in pick]


def _sample_reverie(graph, describer, wc, rng, n: int, exclude: set):
    """(path, heading, target object id, goal viewpoints) for up to n targets."""
    targets = describer.target_candidates(REVERIE_MAX_DIST)
    out = []
    hops = graph.hops
    for oid in rng.permutation(sorted(targets)):
        if len(out) >= n:
            break
        oid = int(oid)
        if oid in exclude:
            continue
        goal = int(targets[oid][int(rng.integers(len(targets[oid])))])
        starts = np.flatnonzero(
            (hops[:, goal] >= wc.path_min_edges) & (hops[:, goal] <= wc.path_max_edges)
        )
        rng.shuffle(starts)
        for s in starts:
            p = graph.shortest_path_indices(int(s), goal)
            if wc.path_min_edges <= len(p) - 1 <= wc.path_max_edges:
                out.append((p, float(rng.uniform(0, 2 * math.pi)), oid, targets[oid]))
                break
    return out


def process_house(wc, index: int, splits: tuple[str, ...]) -> dict[str, Any]:
    """Builds, renders and annotates one house (runs in a worker process).

    Returns:
      dict with the floor plan, connectivity, per-viewpoint arrays, REVERIE boxes and, per
      split, R2R items ``(path, heading, metres, [instructions])`` and REVERIE items
      ``(path, heading, obj_id, pos_vps, [instructions])``.
    """
    wc = _ns(wc)
    house = build_house(wc, index)
    arrays, bboxes, visible, objects = _render_house(wc, index, house)
    describer = language.Describer(house, visible)
    graph = nav_graph(house)
    out_r2r: dict[str, list] = {}
    out_rev: dict[str, list] = {}
    used_pairs: set = set()
    used_targets: set = set()
    for split in splits:
        out_r2r[split] = _r2r_items(wc, index, split, house, graph, describer, used_pairs)
        out_rev[split] = _reverie_items(wc, index, split, house, graph, describer, used_targets)
    conn = scenes.to_connectivity(
        house.vp_ids,
        house.vp_pos,
        [tuple(e) for e in house.edges],
        heights=[house.camera_height] * len(house.vp_ids),
    )
    stats = dict(
        viewpoints=len(house.vp_ids),
        edges=int(len(house.edges)),
        rooms=len(house.rooms),
        objects=len(house.objects),
        doors=len(house.doors),
    )
    return dict(
        index=index,
        scan=house.scan,
        splits=splits,
        floorplan=house.to_dict(),
        connectivity=conn,
        arrays=arrays,
        bboxes=bboxes,
        objects=objects,
        r2r=out_r2r,
        reverie=out_rev,
        stats=stats,
    )


def _render_house(wc, index: int, house: House):
    """Per viewpoint: the stored arrays, the objects it sees (REVERIE boxes, the describer's
    visibility) and the object observations."""
    prims = render.Primitives(house)
    enc = render.VisualEncoder(wc.seed, wc.grid_feat_dim, wc.view_feat_dim, wc.feature_noise)
    fdt = np.dtype(wc.feature_dtype)
    arrays, bboxes, visible, objects = [], {}, [], []
    horizon = geometry.HORIZON_VIEWS
    for k, vp in enumerate(house.vp_ids):
        obs = render.render_viewpoint(prims, house.vp_pos[k])
        rng = np.random.default_rng([int(wc.seed), int(index), 2, k])
        grid, view = enc.encode(obs, index, prims.room_type, rng)
        arrays.append(
            dict(
                view_feats=view.astype(fdt),
                grid_feats=grid.astype(fdt),
                depth=obs["depth"][horizon].astype(np.float32),
                semantics=obs["semantics"][horizon].astype(np.uint8),
            )
        )
        vis = render.visible_objects(obs, house)
        visible.append({int(o) for o in vis})
        objects.append(
            render.object_observations(  # its own stream: the fields above stay
                obs,
                house,
                enc,
                index,
                prims.room_type,
                np.random.default_rng([int(wc.seed), int(index), 3, k]),
            )
        )
        if vis:
            bboxes[f"{house.scan}_{vp}"] = vis
    return arrays, bboxes, visible, objects


def _r2r_items(wc, index: int, split: str, house, graph, describer, used_pairs: set) -> list:
    """A split's R2R items ``(path, heading, metres, [instructions])`` of one house."""
    rng = np.random.default_rng([int(wc.seed), int(index), SPLIT_CODE[split]])
    n = wc.paths_per_house if split == "train" else wc.val_paths_per_house
    k = wc.instructions_per_path if split == "train" else wc.val_instructions_per_path
    items = []
    for path, heading in _sample_r2r(graph, wc, rng, n, used_pairs) if n else []:
        used_pairs.update({(path[0], path[-1]), (path[-1], path[0])})
        texts = [describer.describe(path, heading, rng) for _ in range(k)]
        items.append(
            (
                [house.vp_ids[i] for i in path],
                heading,
                graph.path_length([house.vp_ids[i] for i in path]),
                texts,
            )
        )
    return items


def _reverie_items(wc, index: int, split: str, house, graph, describer, used: set) -> list:
    """A split's REVERIE items ``(path, heading, obj_id, pos_vps, [instructions])``."""
    rng = np.random.default_rng([int(wc.seed), int(index), SPLIT_CODE[split] + REVERIE_CODE])
    n = wc.reverie_paths_per_house if split == "train" else wc.reverie_val_paths_per_house
    items = []
    for path, heading, oid, goals in (
        _sample_reverie(graph, describer, wc, rng, n, used) if n else []
    ):
        used.add(oid)
        texts = [
            describer.describe_goal(oid, path[-1], rng) for _ in range(wc.instructions_per_path)
        ]
        items.append(
            (
                [house.vp_ids[i] for i in path],
                heading,
                oid,
                [house.vp_ids[g] for g in goals],
                texts,
            )
        )
    return items


def _ns(wc):
    """A picklable attribute view of the world config group (dict or ConfigDict)."""
    if isinstance(wc, SimpleNamespace):
        return wc
    d = to_json_dict(wc) if not isinstance(wc, dict) else wc
    return SimpleNamespace(**d)


# ---- the whole world ---------------------------------------------------------------------------


def observation_fields(wc) -> dict[str, tuple[tuple[int, ...], str]]:
    """The observation store's fields for a world config."""
    return {
        "view_feats": ((36, wc.view_feat_dim), wc.feature_dtype),
        "grid_feats": ((12, 14, 14, wc.grid_feat_dim), wc.feature_dtype),
        "depth": ((12, 14, 14), "float32"),
        "semantics": ((12, 14, 14), "uint8"),
    }


def make_world(
    cfg,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
    wait: bool = False,
) -> dict:
    """Generates the synthetic world of ``cfg.world`` into ``out``.

    Args:
      cfg: a full config (its ``world`` group is used) or the world group itself.
      out: destination folder; must not exist unless ``overwrite``.
      workers: processes rendering houses in parallel (1: in this process). Workers are
        spawned, so with more than one the calling script must be an importable file
        (the ``bevbert-jax`` command is); the world does not depend on ``workers``.
      overwrite: replace an existing world at ``out`` (only a world folder make-world wrote;
        anything else is refused, see :func:`check_world_out`).
      progress: show a progress bar.
      log: where to print a summary (None: silent).
      wait: wait for another process writing ``out`` instead of refusing.

    Returns:
      The ``world.json`` manifest.

    Raises:
      ConfigError: the config cannot make a world (what to change is in the message).
      DataError: ``out`` exists (and is not empty) and ``overwrite`` is False; ``out`` is not
        a world folder; the disk is too small for the world (estimated from the config and
        checked before starting; a disk that fills up on the way is the same one-line error);
        another process is writing ``out``.
    """
    t0 = time.perf_counter()
    wc_cfg = cfg.world if hasattr(cfg, "world") else cfg
    wc = _ns(wc_cfg)
    problems = list(check_world(SimpleNamespace(world=wc)))
    if problems:
        raise ConfigError("invalid config:\n  " + "\n  ".join(f"[world] {m}" for m in problems))
    out = Path(out)
    with locks.hold(out, "make-world", say=log, wait=wait):
        return _make(cfg, wc, out, t0, workers, overwrite, progress, log)


def _make(cfg, wc, out: Path, t0: float, workers, overwrite, progress, log) -> dict:
    check_world_out(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_partials(out, log)
    need = estimate_bytes(wc)
    free = shutil.disk_usage(out.parent).free
    if free < need:
        raise DataError(
            f"not enough disk space for the world in {out.parent}: it needs about "
            f"{human_bytes(need)}, {human_bytes(free)} is free; free some space, "
            "choose another --world or make a smaller world "
            "(--config.world.train_houses=N)"
        )
    if need > LARGE_WORLD and log:
        log(
            f"note: this world needs about {human_bytes(need)} of disk "
            f"({human_bytes(free)} free in {out.parent})"
        )
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    marker = tmp / OWNER_FILE
    fileio.write_json(marker, dict(pid=os.getpid(), host=socket.gethostname(), started=time.time()))
    tasks = house_tasks(wc)
    try:
        tokenizer = BertTokenizer()
        if hasattr(cfg, "data"):  # data.vocab='corpus': the world's own, once it has its text
            corpus = str(cfg.data.vocab) == tokenizers.CORPUS
            tokenizer = None if corpus else tokenizer_from_config(cfg)
        manifest = _generate_into(tmp, wc, tasks, workers, progress, tokenizer, ArrayStoreWriter)
        manifest["generation_seconds"] = round(time.perf_counter() - t0, 2)
        fileio.write_json(tmp / "world.json", manifest, indent=2)
        marker.unlink()
        if out.exists() and any(out.iterdir()):
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)  # an empty folder is replaced by the rename itself
        fileio.fsync_dir(out.parent)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        full = fileio.out_of_space(e, out, "the world (the partial world was removed)", need)
        if full is not None:
            raise full from None
        raise
    if log:
        c = manifest["counts"]
        log(
            f"wrote {out}: {c['houses']} houses, {c['viewpoints']} viewpoints, "
            f"{c['r2r_instructions']} R2R and {c['reverie_instructions']} REVERIE instructions "
            f"in {manifest['generation_seconds']:.1f} s"
        )
    return manifest


# ---- where a world may be written ------------------------------------------------------------

WORLD_ENTRIES = frozenset(
    {"world.json", "connectivity", "floorplans", "observations", "R2R", "REVERIE", "vocab.txt"}
)
OWNER_FILE = ".owner.json"  # pid and host of the make-world writing a partial folder
LARGE_WORLD = 1_000_000_000  # bytes: say how much disk a world takes before making it


def _shown(names: list[str], n: int = 3) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def _is_maps_tree(d: Path) -> bool:
    """A folder of split folders written by build-maps (the maps of this world)."""
    if not d.is_dir() or d.is_symlink():
        return False
    for split in d.iterdir():
        if not split.is_dir() or not (split / "manifest.json").is_file():
            return False
        if any(not check.is_owned(p.name) for p in split.iterdir()):
            return False
    return True


def check_world_out(out: Path, overwrite: bool) -> None:
    """Refuses an ``--out`` make-world must not replace.

    Accepted: a path that does not exist, an empty folder, and (with ``overwrite``) a world
    folder that make-world wrote (``world.json`` of this format, only the world's own entries
    and maybe its ``maps/``). Refused with a one-line DataError: the file system root, the home
    folder, the working directory or a folder above it, a file, and any folder holding
    something else.
    """
    r = out.resolve()
    cwd = Path.cwd().resolve()
    special = (
        "the file system root"
        if r == Path(r.anchor)
        else "your home folder"
        if r == Path.home().resolve()
        else "the working directory"
        if r == cwd
        else "a folder above the working directory"
        if cwd.is_relative_to(r)
        else None
    )
    if special:
        raise DataError(
            f"--world {out} is {special}; make-world writes a world folder of its "
            "own: pass a new folder, e.g. --world workdirs/world"
        )
    if not out.exists():
        return
    if not out.is_dir():
        raise DataError(f"--world {out} is a file, not a folder; choose another --world")
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return
    if not overwrite:
        raise DataError(
            f"{out} already exists; pass --overwrite to replace it or choose another --world folder"
        )
    manifest = out / "world.json"
    if not manifest.is_file():
        raise DataError(
            f"{out} is not a world made by make-world (no world.json; it holds "
            f"{_shown(entries)}); --overwrite replaces only a world: choose another "
            "--world"
        )
    try:
        fmt = json.loads(manifest.read_text()).get("format")
    except (ValueError, AttributeError):
        fmt = FORMAT  # a damaged manifest of ours: the entries below decide
    if fmt != FORMAT:
        raise DataError(
            f"{manifest} is not a bevbert-jax world manifest (format {fmt!r}); "
            "--overwrite replaces only a world made by make-world: choose another "
            "--world"
        )
    foreign = [
        n
        for n in entries
        if n not in WORLD_ENTRIES and not (n == "maps" and _is_maps_tree(out / n))
    ]
    if foreign:
        raise DataError(
            f"{out} holds files make-world did not write ({_shown(foreign)}); "
            "--overwrite replaces only what make-world wrote: move them out of "
            "the folder or choose another --out"
        )


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def clean_stale_partials(out: Path, log: Callable[[str], None] | None) -> list[Path]:
    """Removes the hidden ``.NAME.partial-PID`` / ``.NAME.old-PID`` folders that a killed
    make-world left beside ``out`` (its process is gone); names the ones still in use.

    Returns:
      The folders removed.
    """
    removed, busy = [], []
    for p in sorted(out.parent.glob(f".{out.name}.*-*")):
        kind, _, pid = p.name[len(out.name) + 2 :].rpartition("-")
        if kind not in ("partial", "old") or not pid.isdigit() or not p.is_dir():
            continue
        host = socket.gethostname()
        try:
            owner = json.loads((p / OWNER_FILE).read_text())
            host = owner.get("host", host)
        except (OSError, ValueError, AttributeError):
            pass
        if int(pid) == os.getpid() or host != socket.gethostname() or _alive(int(pid)):
            busy.append(p)
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    if log and removed:
        log(
            f"removed {len(removed)} folder(s) left by an interrupted make-world: "
            + ", ".join(str(p) for p in removed)
        )
    if log and busy:
        log(
            "note: " + ", ".join(str(p) for p in busy) + " belong(s) to a make-world that is "
            "still running (or runs on another host); not touched: delete them yourself if "
            "no make-world is running"
        )
    return removed


def estimate_bytes(wc, sample: int = 8) -> int:
    """Disk space a world takes, from its config: houses x viewpoints x observation bytes.

    The viewpoint count is the mean of up to ``sample`` houses' floor plans (no rendering);
    annotations and floor plans add a few percent.
    """
    wc = _ns(wc)
    idx = [i for i, _ in house_tasks(wc)]
    picked = idx[:: max(1, len(idx) // sample)][:sample]
    vps = float(np.mean([len(build_house(wc, i).vp_ids) for i in picked]))
    per_vp = sum(
        int(np.prod(shape)) * np.dtype(dt).itemsize for shape, dt in observation_fields(wc).values()
    )
    return int(len(idx) * vps * per_vp * 1.05)


def _results(wc, tasks, workers):
    d = vars(wc)
    if workers <= 1:
        for index, splits in tasks:
            yield process_house(d, index, splits)
        return

    ctx = multiprocessing.get_context("spawn")  # no forked copies of a caller's threads
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    done = 0
    try:
        futures = [pool.submit(process_house, d, index, splits) for index, splits in tasks]
        for f in futures:
            yield f.result()
            done += 1
    except BrokenProcessPool as e:
        # a worker died, e.g. it could not start: spawn re-imports the calling script, which
        # fails where that script starts the work without an `if __name__ == "__main__":` guard
        logger.warning("house workers stopped (%s); rendering the other houses in this process", e)
    finally:  # on an error or interrupt, drop the houses not started yet
        pool.shutdown(wait=True, cancel_futures=True)
    for index, splits in tasks[done:]:  # the same houses: the world does not depend on workers
        yield process_house(d, index, splits)


def _generate_into(root: Path, wc, tasks, workers, progress, tokenizer, writer_cls) -> dict:
    import h5py  # lazy: start-up (h5py only when the objects file is written)

    writer = writer_cls(
        root / "observations", observation_fields(wc), attrs={"source": FORMAT, "seed": wc.seed}
    )
    r2r = {s: [] for s in SPLITS}
    rev = {s: [] for s in SPLITS}
    bboxes: dict[str, dict] = {}
    split_scans: dict[str, list[str]] = {s: [] for s in SPLITS}
    stats = []
    bar = tqdm(total=len(tasks), desc="houses", unit="house", disable=not progress)
    (root / "REVERIE").mkdir(exist_ok=True)
    with writer, h5py.File(root / objects_lib.SYNTHETIC_FILE, "w") as obj_file:
        for res in _results(wc, tasks, workers):
            scan = res["scan"]
            vps = [v["id"] for v in res["floorplan"]["viewpoints"]]
            for vp, arr in zip(vps, res["arrays"]):
                writer.add(scan, vp, **arr)
            objects_lib.write_h5_objects(
                None,
                ((scan, vp, o) for vp, o in zip(vps, res["objects"])),
                image_size=(224, 224),
                h5file=obj_file,
            )
            fileio.write_json(
                root / "connectivity" / f"{scan}_connectivity.json", res["connectivity"]
            )
            fileio.write_json(root / "floorplans" / f"{scan}.json", res["floorplan"])
            bboxes.update(res["bboxes"])
            for s in res["splits"]:
                split_scans[s].append(scan)
                r2r[s].extend((scan, *it) for it in res["r2r"][s])
                rev[s].extend((scan, *it) for it in res["reverie"][s])
            stats.append(res["stats"])
            bar.update(1)
    bar.close()
    all_scans = sorted({s for v in split_scans.values() for s in v})
    (root / "connectivity" / "scans.txt").write_text("\n".join(all_scans) + "\n")
    texts = [t for s in SPLITS for it in r2r[s] for t in it[4]]
    texts += [t for s in SPLITS for it in rev[s] for t in it[5]]
    vocab = write_vocab(root, texts)
    counts = _write_annotations(root, r2r, rev, tokenizer or BertTokenizer(vocab))
    fileio.write_json(root / "REVERIE" / "BBoxes.json", bboxes)
    counts.update(
        houses=len(stats),
        viewpoints=sum(s["viewpoints"] for s in stats),
        edges=sum(s["edges"] for s in stats),
        objects=sum(s["objects"] for s in stats),
        rooms=sum(s["rooms"] for s in stats),
    )
    return dict(
        format=FORMAT,
        version=VERSION,
        seed=wc.seed,
        config=vars(wc),
        splits=split_scans,
        counts=counts,
        observation_fields={k: [list(s), d] for k, (s, d) in observation_fields(wc).items()},
        bbox_image_size=[224, 224],
        object_classes=list(render.OBJECT_CLASSES),  # objects.hdf5 logit columns
        files=sorted(
            str(p.relative_to(root))
            for p in root.rglob("*")
            if p.is_file()
            and p.name != OWNER_FILE
            and "observations" not in p.parts
            and "connectivity" not in p.parts
            and "floorplans" not in p.parts
        )
        + ["connectivity/", "floorplans/", "observations/"],
    )


def write_vocab(root: Path, texts=None) -> Path:
    """Writes ``root/vocab.txt``, the word pieces of ``texts`` (default: every R2R and REVERIE
    instruction of the world at ``root``; :func:`bevbert_jax.world.tokenizers.corpus_vocab`)."""
    if texts is None:
        texts = []
        for name in [f"R2R/R2R_{s}.json" for s in SPLITS] + [
            f"REVERIE/REVERIE_{s}.json" for s in SPLITS
        ]:
            try:
                recs = json.loads((root / name).read_text(encoding="utf-8"))
                texts += [t for rec in recs for t in rec["instructions"]]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise DataError(
                    f"{root / name}: cannot read the world's instructions ({e}); make the "
                    f"world again (bevbert-jax make-world --world {root} --overwrite)"
                ) from None
    path = root / tokenizers.CORPUS_VOCAB
    fileio.write_text(path, "\n".join(tokenizers.corpus_vocab(texts)) + "\n")
    return path


def _write_annotations(root: Path, r2r, rev, tokenizer) -> dict:
    """R2R / REVERIE JSON, their ``_enc`` versions and pre-training JSONL; returns counts."""
    counts: dict[str, Any] = {"r2r_paths": {}, "reverie_paths": {}}
    path_id = 0
    n_r2r = n_rev = 0
    for split in SPLITS:
        recs, enc_recs, lines = [], [], []
        texts = [t for it in r2r[split] for t in it[4]]
        encs = iter(tokenizer.encode_batch(texts) if texts else [])
        for scan, path, heading, dist, instrs in r2r[split]:
            e = [next(encs) for _ in instrs]
            rec = dict(
                distance=round(dist, 2),
                scan=scan,
                path_id=path_id,
                path=path,
                heading=round(heading, 4),
                instructions=instrs,
            )
            recs.append(rec)
            enc_recs.append({**rec, "instr_encodings": e})
            for k, (t, ids) in enumerate(zip(instrs, e)):
                lines.append(
                    dict(
                        instr_id=f"{path_id}_{k}",
                        path_id=path_id,
                        scan=scan,
                        path=path,
                        heading=round(heading, 4),
                        instruction=t,
                        instr_encoding=ids,
                    )
                )
            path_id += 1
        fileio.write_json(root / "R2R" / f"R2R_{split}.json", recs)
        fileio.write_json(root / "R2R" / f"R2R_{split}_enc.json", enc_recs)
        fileio.write_jsonl(root / "R2R" / f"R2R_{split}_enc.jsonl", lines)
        counts["r2r_paths"][split] = len(recs)
        n_r2r += len(lines)
    for split in SPLITS:
        recs, lines = [], []
        texts = [t for it in rev[split] for t in it[5]]
        encs = iter(tokenizer.encode_batch(texts) if texts else [])
        for scan, path, heading, oid, goals, instrs in rev[split]:
            e = [next(encs) for _ in instrs]
            recs.append(
                dict(
                    id=f"{path_id}_{oid}",
                    path_id=path_id,
                    scan=scan,
                    path=path,
                    heading=round(heading, 4),
                    instructions=instrs,
                    objId=oid,
                )
            )
            for k, (t, ids) in enumerate(zip(instrs, e)):
                lines.append(
                    dict(
                        instr_id=f"{path_id}_{oid}_{k}",
                        path_id=path_id,
                        scan=scan,
                        path=path,
                        heading=round(heading, 4),
                        instruction=t,
                        instr_encoding=ids,
                        objId=oid,
                        pos_vps=goals,
                    )
                )
            path_id += 1
        fileio.write_json(root / "REVERIE" / f"REVERIE_{split}.json", recs)
        fileio.write_jsonl(root / "REVERIE" / f"REVERIE_{split}_enc.jsonl", lines)
        counts["reverie_paths"][split] = len(recs)
        n_rev += len(lines)
    counts["r2r_instructions"] = n_r2r
    counts["reverie_instructions"] = n_rev
    return counts


def load_floorplan(world_dir: str | os.PathLike, scan: str) -> House:
    """The :class:`~bevbert_jax.synthetic.house.House` of ``scan`` in a written world."""
    p = Path(world_dir) / "floorplans" / f"{scan}.json"
    if not p.is_file():
        known = sorted(q.stem for q in (Path(world_dir) / "floorplans").glob("*.json"))
        raise DataError(
            f"{p} does not exist: {world_dir} is not a synthetic world or has no "
            f"scan {scan!r} (scans: {', '.join(known[:8])}"
            f"{'...' if len(known) > 8 else ''})"
        )
    return House.from_dict(json.loads(p.read_text()))
