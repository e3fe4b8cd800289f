"""The real inputs at full size: the authors' gzip HDF5 against our shards, and how many host
cores keep an accelerator fed.

On a few real Matterport scans (the smallest whose viewpoints add up to ``--viewpoints``; their
graphs from ``--connectivity``, their R2R training paths from ``--annotations``), the authors'
four feature files are written at their full sizes, names, dtypes and compression (random
values: CLIP views [36, 512] float32, grid patches [12, 196, 768] float16 gzip, depth [12, 14,
14] float32, semantics [12, 14, 14] uint8 gzip), then, one core each (``OMP_NUM_THREADS=1``, no
workers):

1. ``import-features``: viewpoints converted per second; bytes on disk per viewpoint;
2. reads: viewpoints per second, every field, from the HDF5 files and from our shards;
3. ``build-maps`` (``r2r_pretrain``: 21 x 21 maps of 0.5 m, kappa 1) over the same paths,
   with the metric map averaged by the loader (``maps.metric_in_records=False``; from each
   store) and stored in the records (the default): records per second, bytes per record;
4. the loader (:class:`bevbert_jax.maps.dataset.MapsDataset` samples) over each build:
   samples per second and bytes read per sample (the record's bytes plus, from the store, the
   views' and, where the loader averages the map, the kappa nodes' grids and semantics; HDF5:
   the chunks' stored bytes of the datasets it touched, shards: the rows' bytes);
5. the model's FLOPs per pre-training sample: XLA's cost analysis of one forward per task at
   the shipped ``r2r_pretrain`` sizes, x 3 for forward + backward, mixed MLM:HSAP:MSI 5:5:1;

and from those the host cores that feed one H100 (989 bf16 TFLOP/s dense) at 40 % MFU and one
TPU v5e host (8 chips of 197 bf16 TFLOP/s, 224 vCPUs). Full R2R (10,567 viewpoints, 14,039
training instructions) does not fit this disk at full size: its figures are the measured rates
extrapolated, and the table says so.

    python benchmarks/bench_real_inputs.py [--viewpoints 300] [--load 60]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402

from bevbert_jax import prepare  # noqa: E402
from bevbert_jax.cli.model_info import forward_flops  # noqa: E402
from bevbert_jax.config import load as config_lib  # noqa: E402
from bevbert_jax.maps import build, dataset  # noqa: E402
from bevbert_jax.models import bevbert  # noqa: E402
from bevbert_jax.world import inputs as inputs_lib  # noqa: E402
from bevbert_jax.world import layout, observations, scenes  # noqa: E402

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
H100_FLOPS, V5E_FLOPS, V5E_CHIPS, V5E_VCPUS, MFU = 989e12, 197e12, 8, 224, 0.4
R2R_VIEWPOINTS, R2R_TRAIN_INSTR = 10_567, 14_039
FILES = {  # field: (file under the root, shape, dtype, compression)
    "view_feats": (
        "datasets/R2R/features/pth_vit_base_patch16_224_clip.hdf5",
        (36, 512),
        np.float32,
        None,
    ),
    "grid_feats": ("img_features/vit_b16_224_clip_patch.hdf5", (12, 196, 768), np.float16, "gzip"),
    "depth": ("img_features/depth_14x14.hdf5", (12, 14, 14), np.float32, None),
    "semantics": ("img_features/semantic_14x14.hdf5", (12, 14, 14), np.uint8, "gzip"),
}


BUILDS = (  # row name, store, maps.metric_in_records
    ("HDF5, map averaged by the loader", "HDF5", "False"),
    ("shards, map averaged by the loader", "shards", "False"),
    ("shards, map stored in the records", "shards", "True"),
)


def pick_scans(conn: Path, want: int) -> list[str]:
    sizes = {}
    for p in conn.glob("*_connectivity.json"):
        sizes[p.name.split("_")[0]] = sum(d["included"] for d in json.loads(p.read_text()))
    out, n = [], 0
    for s in sorted(sizes, key=sizes.get):
        if n >= want:
            break
        out.append(s)
        n += sizes[s]
    return out


def write_root(root: Path, conn: Path, ann: Path, scans: list[str], rng) -> int:
    (root / "datasets/R2R/connectivity").mkdir(parents=True)
    (root / "datasets/R2R/annotations").mkdir(parents=True)
    vps = []
    for s in scans:
        shutil.copy(conn / f"{s}_connectivity.json", root / "datasets/R2R/connectivity")
        vps += [
            (s, d["image_id"]) for d in json.loads((conn / f"{s}_connectivity.json").read_text())
        ]
    recs = [r for r in json.loads(ann.read_text()) if r["scan"] in set(scans)]
    for r in recs:
        r["instr_encodings"] = [
            [101, *rng.integers(1000, 30000, 30).tolist(), 102] for _ in r["instructions"]
        ]
    for split in ("train", "val_seen", "val_unseen"):
        (root / f"datasets/R2R/annotations/R2R_{split}_enc.json").write_text(json.dumps(recs))
    for rel, shape, dtype, comp in FILES.values():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(root / rel, "w") as f:
            for s, vp in vps:
                if dtype == np.uint8:
                    x = rng.integers(0, 40, shape)
                elif "depth" in rel:  # the authors' depth is normalised to 0..1 (10 m)
                    x = rng.random(shape)
                else:
                    x = rng.standard_normal(shape)
                f.create_dataset(f"{s}_{vp}", data=x.astype(dtype), compression=comp)
    return len(vps)


class Counting:
    """A store that counts the bytes it serves: stored (HDF5 chunks) or raw (shards)."""

    def __init__(self, store, stored: dict | None):
        self.store, self.stored, self.bytes = store, stored, 0
        self.fields, self.path = store.fields, store.path

    def keys(self):
        return self.store.keys()

    def __contains__(self, key):
        return key in self.store

    def __len__(self):
        return len(self.store)

    def fingerprint(self):
        return self.store.fingerprint()

    def get(self, scan, vp, fields=None):
        out = self.store.get(scan, vp, fields)
        for f, v in out.items():
            self.bytes += self.stored[(f, scan, vp)] if self.stored else v.nbytes
        return out

    def __getattr__(self, name):
        return getattr(self.store, name)


def stored_sizes(root: Path) -> dict:
    out = {}
    for f, (rel, *_rest) in FILES.items():
        with h5py.File(root / rel) as h:
            for k in h:
                s, vp = k.split("_", 1)
                out[(f, s, vp)] = h[k].id.get_storage_size()
    return out


def disk_bytes(paths) -> int:
    return sum(
        p.stat().st_size
        for q in paths
        for p in ([q] if q.is_file() else q.rglob("*"))
        if p.is_file()
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connectivity", default=str(SHARED / "matterport" / "connectivity"))
    ap.add_argument("--annotations", default=str(SHARED / "R2R" / "R2R_train.json"))
    ap.add_argument("--viewpoints", type=int, default=300)
    ap.add_argument("--load", type=int, default=60, help="samples timed in the loader")
    args = ap.parse_args()
    conn, ann = Path(args.connectivity), Path(args.annotations)
    if not conn.is_dir() or not ann.is_file():
        raise SystemExit(
            "needs real graphs and R2R paths: pass --connectivity DIR and "
            "--annotations R2R_train.json"
        )
    rng = np.random.default_rng(0)
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "D"
        scans = pick_scans(conn, args.viewpoints)
        n_vp = write_root(root, conn, ann, scans, rng)
        cfg = config_lib.load_config("r2r_pretrain", {"data.root": str(root)})
        print(f"{len(scans)} scans, {n_vp} viewpoints at full feature sizes under {root}\n")

        t0 = time.perf_counter()
        prepare.import_features(cfg, progress=False, say=lambda s: None)
        t_imp = time.perf_counter() - t0
        h5_files = [root / rel for rel, *_ in FILES.values()]
        shards = root / "observations"
        h5_b, sh_b = disk_bytes(h5_files) / n_vp, disk_bytes([shards]) / n_vp
        rows += [
            (
                "import-features",
                f"{n_vp / t_imp:.1f} viewpoints/s",
                f"R2R: {R2R_VIEWPOINTS / (n_vp / t_imp) / 60:.0f} min on one core (extrapolated)",
            ),
            (
                "disk per viewpoint",
                f"HDF5 {h5_b / 2**20:.2f} MiB, shards {sh_b / 2**20:.2f} MiB",
                f"R2R: HDF5 {h5_b * R2R_VIEWPOINTS / 2**30:.0f} GiB, "
                f"shards {sh_b * R2R_VIEWPOINTS / 2**30:.0f} GiB (extrapolated)",
            ),
        ]

        found = {f: inp.get() for f, inp in layout.feature_files(cfg).items()}
        stores = {
            "HDF5": observations.open_store(found, feat_dim=512),
            "shards": observations.open_store(shards),
        }
        keys = stores["shards"].keys()
        for name, st in stores.items():
            order = rng.permutation(len(keys))[: min(100, len(keys))]
            t0 = time.perf_counter()
            for i in order:
                st.get(*keys[int(i)])
            rows.append(
                (
                    f"reads, {name}",
                    f"{len(order) / (time.perf_counter() - t0):.1f} viewpoints/s",
                    "every field",
                )
            )

        items = inputs_lib.load_items(cfg, "train")
        sc = scenes.Scenes(layout.connectivity(cfg).get())
        stored = stored_sizes(root)
        built = {}
        for name, st, in_records in BUILDS:
            bcfg = config_lib.load_config(
                "r2r_pretrain", {"data.root": str(root), "maps.metric_in_records": in_records}
            )
            out = Path(tmp) / f"maps_{name}_{in_records}"
            inputs = inputs_lib.Inputs(items, sc, stores[st], dict(observations=str(shards)))
            t0 = time.perf_counter()
            m = build.build_maps(bcfg, out, inputs=inputs, progress=False)
            rate = m["num_records"] / (time.perf_counter() - t0)
            built[name] = (out, m, st)
            per_instr = m["num_records"] / len(items)
            per_rec = sum(x["payload_bytes"] for x in m["shards"]) / m["num_records"]
            rows.append(
                (
                    f"build-maps, {name}",
                    f"{rate:.1f} records/s, {per_rec / 2**20:.3f} MiB/record",
                    f"R2R train: {R2R_TRAIN_INSTR * per_instr / rate / 3600:.1f} h on one core, "
                    f"{R2R_TRAIN_INSTR * per_instr * per_rec / 2**30:.1f} GiB "
                    f"(extrapolated; {per_instr:.1f} records per instruction)",
                )
            )

        fwd = {t: forward_flops(bevbert.from_config(cfg), cfg, t) for t in ("mlm", "hsap", "msi")}
        ratios = dict(zip(cfg.tasks.names, cfg.tasks.ratios))
        flops = 3 * sum(fwd[t] * ratios[t] for t in fwd) / sum(ratios[t] for t in fwd)
        need_h100 = MFU * H100_FLOPS / flops
        need_v5e = MFU * V5E_FLOPS * V5E_CHIPS / flops
        rows.append(
            (
                "FLOPs per training sample",
                f"{flops / 1e9:.1f} GFLOP",
                "3 x forward, MLM:HSAP:MSI 5:5:1 ("
                + ", ".join(f"{t} {v / 1e9:.1f}" for t, v in fwd.items())
                + " GFLOP fwd)",
            )
        )
        rows.append(
            ("samples/s to feed", f"H100 {need_h100:.0f}, v5e host {need_v5e:.0f}", "at 40 % MFU")
        )

        for name, (out, m, st) in built.items():
            counted = Counting(stores[st], stored if st == "HDF5" else None)
            ds = dataset.open_maps(out, counted)
            per_rec = sum(x["payload_bytes"] for x in m["shards"]) / m["num_records"]
            idx = rng.integers(0, len(ds), args.load)
            ds[int(idx[0])]
            counted.bytes = 0
            t0 = time.perf_counter()
            for i in idx:
                ds[int(i)]
            rate = len(idx) / (time.perf_counter() - t0)
            per = counted.bytes / len(idx) + per_rec
            rows.append(
                (
                    f"loader, {name}",
                    f"{rate:.1f} samples/s, {per / 2**20:.2f} MiB read/sample",
                    f"cores: H100 {need_h100 / rate:.1f}, "
                    f"v5e host {need_v5e / rate:.1f} (of {V5E_VCPUS} vCPUs)",
                )
            )

    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'what':<{w0}}  {'one core':<{w1}}  at scale")
    print(f"{'-' * w0}  {'-' * w1}  {'-' * 8}")
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:<{w1}}  {c}")


if __name__ == "__main__":
    main()
