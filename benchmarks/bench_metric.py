"""Metric-map throughput: a map as build-maps makes it and the jitted batch, beside the floor.

For each map scale and kappa (K = 1 + 2 kappa integrated nodes, the nodes before and after the
current one on a path) the inputs are the 12 horizon views of K nodes in a box-shaped room
(depth ray-cast from the camera, so the kept / dropped split of the points is realistic: ceiling
and high walls are dropped, the far room partly falls outside small maps). Features are random.

The floor is the bytes one map must read (features + depth; headings and poses are negligible)
divided by the copy bandwidth of this machine, measured in the same run for every row, between
its two measurements (``np.copyto`` of a 256 MiB float32 array, best of 5: bytes
copied per second, one thread; per row because the machine is shared and its bandwidth varies).
``kept`` is the fraction of grid points that land in the map. Inputs cycle through a pool larger
than the last-level cache so that every map reads its features from DRAM, as in a real build.

Usage::

    python benchmarks/bench_metric.py                         # D=768, kappa 0/1/2, scale 11/21/31
    python benchmarks/bench_metric.py --dtype float16 --devices 2

The "build" column is one map as build-maps makes it (the jitted splat of one record in float64,
then the host average of the kept features, ``metric.mean_by_cell``); the "jax" column is
``metric.build_metric_maps`` on batches of maps (the fine-tuning path). ``--devices N``
(default: the CPU count) fakes N XLA CPU devices; the "jax xN" column shards the batch over them
(one thread each), the "jax" column runs on one device.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=768)
    ap.add_argument("--kappas", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scales", type=int, nargs="+", default=[11, 21, 31])
    ap.add_argument("--cell-size", type=float, default=0.5)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float16"])
    ap.add_argument("--batch", type=int, default=8, help="maps per jax call")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--pool-mb",
        type=float,
        default=400.0,
        help="distinct input bytes cycled through (> last-level cache)",
    )
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum time per measurement")
    ap.add_argument("--semantics", action="store_true", help="also build MSI labels")
    return ap.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.devices > 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from bevbert_jax import geometry  # noqa: E402
from bevbert_jax.maps import metric  # noqa: E402

V, G = metric.NUM_MAP_VIEWS, geometry.GRID


_COPY = {}


def copy_bandwidth(nbytes: int = 256 << 20, repeats: int = 5) -> float:
    """Bytes copied per second by one large numpy copy (best of ``repeats``)."""
    if nbytes not in _COPY:
        _COPY[nbytes] = (np.ones(nbytes // 4, np.float32), np.zeros(nbytes // 4, np.float32))
    src, dst = _COPY[nbytes]
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return src.nbytes / best


def room_sample(rng, k: int, dim: int, dtype):
    """One map's inputs: K nodes 1.2 m apart inside a random box room, ray-cast depth."""
    half = np.array([rng.uniform(2.5, 6.0), rng.uniform(2.0, 5.0)])
    ceiling = rng.uniform(2.4, 3.0)
    path = (np.arange(k) - k // 2) * 1.2
    xy = np.stack([path, np.zeros(k)], -1) + rng.uniform(-0.3, 0.3, (k, 2))
    xy = np.clip(xy, -half + 0.3, half - 0.3)
    pos = np.concatenate([xy, np.full((k, 1), 1.5)], -1)  # [K, 3]
    hd = rng.uniform(0, 2 * np.pi, (k, 1)) + np.arange(V) * geometry.HEADING_STEP  # [K, V]
    rays = geometry.grid_rays(G)  # [G, G, 3]
    right, down, fwd = geometry.camera_axes(hd)  # [K, V, 3]
    r, d, f = (ax[:, :, None, None] for ax in (right, down, fwd))  # [K, V, 1, 1, 3]
    dirs = rays[..., 0, None] * r + rays[..., 1, None] * d + f  # [K, V, G, G, 3] per metre
    lo = np.array([-half[0], -half[1], 0.0])
    hi = np.array([half[0], half[1], ceiling])
    p = pos[:, None, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (hi - p) / dirs, (lo - p) / dirs)
    depth = np.nanmin(np.where(t > 0, t, np.inf), axis=-1).astype(np.float32)  # [K, V, G, G]
    feats = rng.standard_normal((k, V, G, G, dim), np.float32).astype(dtype)
    sem = rng.integers(0, 42, (k, V, G, G)).astype(np.int32)
    return dict(
        grid_feats=feats,
        depth=depth,
        view_headings=hd.astype(np.float32),
        positions=pos.astype(np.float32),
        agent_position=pos[k // 2].astype(np.float32),
        agent_heading=np.float32(rng.uniform(0, 2 * np.pi)),
        semantics=sem,
    )


def timed(fn, n_items: int, seconds: float) -> float:
    """Items per second: calls ``fn(i)`` for i = 0, 1, ... until ``seconds`` passed (best of 3)."""
    fn(0)  # warm-up / compile
    best = 0.0
    for _ in range(3):
        t0, i = time.perf_counter(), 0
        while True:
            fn(i)
            i += 1
            dt = time.perf_counter() - t0
            if dt >= seconds / 3 and i >= 2:
                break
        best = max(best, i * n_items / dt)
    return best


def main() -> int:
    a = ARGS
    dtype = np.dtype(a.dtype)
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("b",)) if len(devices) > 1 else None
    print(
        f"D={a.dim}, {a.dtype}, cell {a.cell_size} m, jax batch {a.batch}, "
        f"{len(devices)} CPU device(s), semantics={a.semantics}; rates in maps/s"
    )
    head = (
        f"{'scale':>5} {'kappa':>5} {'K':>2} {'MB/map':>7} {'kept':>5} {'GB/s':>5} "
        f"{'floor/s':>8} "
        f"{'build/s':>8} {'xfloor':>6} {'jax/s':>8} {'xfloor':>6}"
    )
    if mesh is not None:
        head += f" {'jax x' + str(len(devices)) + '/s':>9} {'xfloor':>6}"
    print(head)
    rng = np.random.default_rng(0)
    for scale in a.scales:
        for kappa in a.kappas:
            k = 1 + 2 * kappa
            one = room_sample(rng, k, a.dim, dtype)
            map_bytes = one["grid_feats"].nbytes + one["depth"].nbytes
            n_pool = max(2, math.ceil(a.pool_mb * 2**20 / map_bytes))
            pool = [one] + [room_sample(rng, k, a.dim, dtype) for _ in range(n_pool - 1)]
            kw = dict(map_scale=scale, cell_size=a.cell_size)

            def run_build(i, pool=pool, kw=kw, k=k, m=scale**2):
                s = pool[i % len(pool)]
                one = lambda x: np.asarray(x, np.float64)[None]
                with jax.enable_x64(True):
                    cells = metric.point_cells(
                        one(s["depth"]),
                        one(s["view_headings"]),
                        one(s["positions"]),
                        one(s["agent_position"]),
                        one(s["agent_heading"]).reshape(1),
                        np.ones((1, k), bool),
                        **kw,
                    )
                flat = np.asarray(cells).reshape(-1)
                out = metric.mean_by_cell(s["grid_feats"].reshape(flat.size, -1), flat, m)
                if a.semantics:
                    out += (metric.semantic_labels(s["semantics"], flat, m),)
                return out

            kept = run_build(0)[1].sum() / (k * V * G * G)
            np_rate = timed(run_build, 1, a.seconds)

            n_batches = max(2, math.ceil(n_pool / a.batch))
            stacked = []
            for j in range(n_batches):
                items = [pool[(j * a.batch + i) % len(pool)] for i in range(a.batch)]
                batch = {key: np.stack([it[key] for it in items]) for key in one}
                batch["node_mask"] = np.ones((a.batch, k), bool)
                if not a.semantics:
                    batch.pop("semantics")
                stacked.append(batch)
            del pool
            bw = copy_bandwidth()
            rates = []
            shardings = [None] + ([NamedSharding(mesh, PartitionSpec("b"))] if mesh else [])
            for sharding in shardings:
                if sharding is not None and a.batch % len(devices):
                    rates.append(float("nan"))
                    continue
                dev = [
                    jax.device_put(b, sharding if sharding is not None else devices[0])
                    for b in stacked
                ]

                def run_jax(i, dev=dev, kw=kw):
                    b = dev[i % len(dev)]
                    return jax.block_until_ready(
                        metric.build_metric_maps(
                            b["grid_feats"],
                            b["depth"],
                            b["view_headings"],
                            b["positions"],
                            b["agent_position"],
                            b["agent_heading"],
                            b["node_mask"],
                            **kw,
                            semantics=b.get("semantics"),
                        )
                    )

                rates.append(timed(run_jax, a.batch, a.seconds))
                del dev
            floor = bw / map_bytes
            row = (
                f"{scale:>5} {kappa:>5} {k:>2} {map_bytes / 1e6:>7.1f} {kept:>5.2f} "
                f"{bw / 1e9:>5.1f} {floor:>8.1f} {np_rate:>8.1f} {floor / np_rate:>6.2f} "
                f"{rates[0]:>8.1f} {floor / rates[0]:>6.2f}"
            )
            if mesh is not None:
                row += f" {rates[1]:>9.1f} {floor / rates[1]:>6.2f}"
            print(row, flush=True)
    print(
        "xfloor = floor rate / measured rate (1.0 = at the bandwidth floor; < 1 beats it, "
        "e.g. by not reading the features of dropped points)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
