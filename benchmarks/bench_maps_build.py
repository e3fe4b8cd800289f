"""Offline map builder at R2R scale: bytes per record, build and load speed (one core).

A lattice house (``--side`` x ``--side`` viewpoints 2 m apart, 4-neighbour edges plus some
diagonals, R2R-like degree), an array store with full-size observations (36 x 768 view
features, 12 x 14 x 14 x 768 float16 grid features, depth of a 3 m box room around each node,
random semantics) and ``--paths`` random shortest paths of 5..7 viewpoints with 3 instructions
each. The config is ``r2r_pretrain`` (S = 21, 0.5 m cells, kappa 1, 50 nodes) unless overridden.

Columns: what one record stores (mean bytes, and the finished float16 map it replaces), records
built per second, samples finished per second by the loader (it reads the kappa nodes' grid
features and averages them per cell), and the disk size of the whole build.

    python benchmarks/bench_maps_build.py [--side 8] [--paths 40] [--kappa 0 1 2]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bevbert_jax.config import load as config_lib  # noqa: E402
from bevbert_jax.maps import build, dataset  # noqa: E402
from bevbert_jax.world import inputs as inputs_lib  # noqa: E402
from bevbert_jax.world import observations, scenes  # noqa: E402
from bevbert_jax.world.instructions import InstrItem  # noqa: E402


def make_world(root: Path, side: int, num_paths: int, rng: np.random.Generator):
    ids = [f"v{i:03d}" for i in range(side * side)]
    pos = np.array([[2.0 * (i % side), 2.0 * (i // side), 1.5] for i in range(side * side)])
    edges = []
    for i in range(side * side):
        x, y = i % side, i // side
        if x + 1 < side:
            edges.append((i, i + 1))
        if y + 1 < side:
            edges.append((i, i + side))
        if x + 1 < side and y + 1 < side and rng.random() < 0.3:
            edges.append((i, i + side + 1))
    conn = root / "connectivity"
    conn.mkdir(parents=True)
    (conn / "lattice_connectivity.json").write_text(
        json.dumps(scenes.to_connectivity(ids, pos, edges))
    )
    graph = scenes.load_graph(conn, "lattice")
    # depth of a 3 m box room around each camera (planar: distance / cos of the ray angle)
    g = 14
    c = (np.arange(g) + 0.5 - 7) / 7
    planar = np.minimum(3.0 / np.maximum(np.abs(c)[None, :], 1e-6), 3.0)  # walls at 3 m
    depth = np.broadcast_to(
        np.minimum(planar, 1.5 / np.maximum(np.abs(c)[:, None], 1e-6)), (12, g, g)
    ).astype(np.float32)
    fields = dict(
        view_feats=((36, 768), np.float16),
        grid_feats=((12, g, g, 768), np.float16),
        depth=((12, g, g), np.float32),
        semantics=((12, g, g), np.uint8),
    )
    with observations.ArrayStoreWriter(root / "observations", fields, shard_size=64) as w:
        for vp in ids:
            w.add(
                "lattice",
                vp,
                view_feats=rng.standard_normal((36, 768)).astype(np.float16),
                grid_feats=rng.standard_normal((12, g, g, 768)).astype(np.float16),
                depth=depth,
                semantics=rng.integers(0, 42, (12, g, g)).astype(np.uint8),
            )
    items = []
    while len(items) < 3 * num_paths:
        a, b = rng.choice(len(ids), 2, replace=False)
        path = graph.shortest_path(ids[a], ids[b])
        if not 5 <= len(path) <= 7:
            continue
        pid = len(items) // 3
        h = float(rng.uniform(0, 2 * np.pi))
        for k in range(3):
            enc = [101] + list(rng.integers(1000, 30000, 30)) + [102]
            items.append(InstrItem(f"{pid}_{k}", str(pid), "lattice", path, h, "", enc))
    return items, scenes.Scenes(conn), observations.open_store(root / "observations")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="r2r_pretrain")
    ap.add_argument("--side", type=int, default=8)
    ap.add_argument("--paths", type=int, default=40)
    ap.add_argument("--kappa", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--load", type=int, default=60, help="samples timed in the loader")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        items, sc, store = make_world(root, args.side, args.paths, rng)
        print(
            f"world: {args.side**2} viewpoints, {len(items)} instructions "
            f"({time.perf_counter() - t0:.1f} s to write the store)\n"
        )
        head = (
            f"{'kappa':>5} {'records':>7} {'B/record':>9} {'f16 map B':>10} "
            f"{'kappa nodes':>11} {'rec/s':>7} {'samples/s':>9} {'disk MiB':>8}"
        )
        print(head)
        print("-" * len(head))
        for kappa in args.kappa:
            cfg = config_lib.load_config(args.config, {"maps.kappa": str(kappa)})
            out = root / f"maps_k{kappa}"
            inputs = inputs_lib.Inputs(items, sc, store, dict(observations=str(root / "obs")))
            t0 = time.perf_counter()
            m = build.build_maps(cfg, out, inputs=inputs, progress=False)
            t_build = time.perf_counter() - t0
            ds = dataset.open_maps(out, store)
            payload = sum(s["payload_bytes"] for s in m["shards"]) / m["num_records"]
            knodes = np.mean([len(ds.record(r)["kappa_vps"]) for r in range(m["num_records"])])
            s = int(cfg.maps.map_scale)
            f16 = s * s * int(cfg.model.grid_feat_dim) * 2
            idx = rng.integers(0, len(ds), args.load)
            ds[int(idx[0])]  # warm the memory maps
            t0 = time.perf_counter()
            for i in idx:
                ds[int(i)]
            t_load = (time.perf_counter() - t0) / len(idx)
            print(
                f"{kappa:>5} {m['num_records']:>7} {payload:>9.0f} {f16:>10} {knodes:>11.2f} "
                f"{m['num_records'] / t_build:>7.1f} {1 / t_load:>9.1f} "
                f"{m['total_bytes'] / 2**20:>8.2f}"
            )


if __name__ == "__main__":
    main()
