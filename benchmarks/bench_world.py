"""Synthetic world numbers: generation time, disk size, graphs and instructions beside the real.

Usage::

    python benchmarks/bench_world.py [--workers 2] [--houses 100] [--keep DIR]

Prints tables: generation time of the default world (``configs/synthetic.py``) and of a
``--houses``-house world, the default world's size on disk, its navigation-graph statistics
beside the 90 Matterport graphs, instruction lengths beside R2R / REVERIE, and the fraction of
instructions holding the paper's spatial / numerical tokens (measured the same way on R2R).
The real data (``../shared/data``) is optional: its columns are left out when it is absent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from bevbert_jax import synthetic  # noqa: E402
from bevbert_jax.config import load as config_lib  # noqa: E402
from bevbert_jax.synthetic.language import has_numerical, has_spatial  # noqa: E402
from bevbert_jax.world import scenes  # noqa: E402
from bevbert_jax.world.instructions import BertTokenizer  # noqa: E402

SHARED = (REPO / ".." / "shared" / "data").resolve()


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def graph_stats(directory: Path, scans=None) -> dict:
    deg, length, nodes = [], [], []
    for scan in scans or scenes.list_scans(directory):
        g = scenes.load_graph(directory, scan)
        nodes.append(g.num_nodes)
        deg.extend(np.bincount(g.edges.ravel(), minlength=g.num_nodes))
        length.extend(g.weights)
    deg, length = np.array(deg), np.array(length)
    hist = np.bincount(np.minimum(deg, 9), minlength=10) / len(deg)
    return dict(
        scans=len(nodes),
        nodes_mean=np.mean(nodes),
        deg_mean=deg.mean(),
        deg_hist=hist,
        len_mean=length.mean(),
        len_pct=np.percentile(length, [5, 25, 50, 75, 95]),
        len_max=length.max(),
    )


def text_stats(texts, tok) -> dict:
    words = np.array([len(t.split()) for t in texts])
    toks = np.array([len(e) - 2 for e in tok.encode_batch(texts)])
    return dict(
        n=len(texts),
        words_mean=words.mean(),
        words_pct=np.percentile(words, [5, 25, 50, 75, 95]),
        tokens_mean=toks.mean(),
        spatial=np.mean([has_spatial(t) for t in texts]),
        numerical=np.mean([has_numerical(t) for t in texts]),
        both=np.mean([has_spatial(t) and has_numerical(t) for t in texts]),
    )


def r2r_paths(recs) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.array([len(r["path"]) - 1 for r in recs]),
        np.array([r.get("distance", np.nan) for r in recs], np.float64),
    )


def row(name, *cells):
    print(f"| {name:<34} | " + " | ".join(f"{c:>20}" for c in cells) + " |")


def fmt(a, p=2):
    return " ".join(f"{x:.{p}f}" for x in np.atleast_1d(a))


def make(overrides, out: Path, workers: int) -> tuple[float, dict]:
    cfg = config_lib.load_config("synthetic", overrides)
    t0 = time.perf_counter()
    manifest = synthetic.make_world(cfg, out, workers=workers, progress=False, log=None)
    return time.perf_counter() - t0, manifest


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--houses", type=int, default=100, help="size of the large world (0: skip)")
    ap.add_argument("--keep", default="", help="keep the default world in this folder")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_world_"))
    try:
        default = Path(args.keep) if args.keep else tmp / "default"
        if default.exists():
            shutil.rmtree(default)
        t_default, man = make([], default, args.workers)
        c = man["counts"]
        print(f"\nmachine: {os.cpu_count()} cores, workers={args.workers}\n")
        print("## Generation")
        row("world", "houses", "viewpoints", "seconds")
        row("default (configs/synthetic.py)", c["houses"], c["viewpoints"], f"{t_default:.1f}")
        if args.houses:
            n_unseen = max(1, args.houses // 8)
            t_big, man_big = make(
                [
                    f"world.train_houses={args.houses - n_unseen}",
                    f"world.val_unseen_houses={n_unseen}",
                ],
                tmp / "big",
                args.workers,
            )
            row(
                f"{args.houses} houses",
                man_big["counts"]["houses"],
                man_big["counts"]["viewpoints"],
                f"{t_big:.1f}",
            )
            shutil.rmtree(tmp / "big", ignore_errors=True)
        print("\n## Disk (default world)")
        row("part", "MB", "", "")
        for part in ("observations", "connectivity", "floorplans", "R2R", "REVERIE"):
            row(part, f"{du(default / part) / 1e6:.1f}", "", "")
        row("total", f"{du(default) / 1e6:.1f}", "", "")
        obs_fields = man["observation_fields"]
        per_vp = sum(int(np.prod(s)) * np.dtype(d).itemsize for s, d in obs_fields.values())
        row("observation bytes per viewpoint", per_vp, "", "")

        print("\n## Navigation graphs")
        ours = graph_stats(default / "connectivity")
        real_dir = SHARED / "matterport" / "connectivity"
        real = graph_stats(real_dir) if real_dir.is_dir() else None
        row("", "synthetic", "Matterport" if real else "(real absent)", "")
        for k, label, p in (
            ("scans", "scans", 0),
            ("nodes_mean", "nodes per scan", 1),
            ("deg_mean", "mean degree", 2),
            ("len_mean", "mean edge (m)", 2),
            ("len_max", "max edge (m)", 2),
        ):
            row(label, fmt(ours[k], p), fmt(real[k], p) if real else "", "")
        row(
            "edge m p5 p25 p50 p75 p95",
            fmt(ours["len_pct"], 1),
            fmt(real["len_pct"], 1) if real else "",
            "",
        )
        print("\ndegree distribution (fraction of nodes; 9 = 9 or more)")
        row("degree", "synthetic", "Matterport" if real else "", "")
        for d in range(1, 10):
            row(
                str(d),
                f"{ours['deg_hist'][d]:.3f}",
                f"{real['deg_hist'][d]:.3f}" if real else "",
                "",
            )

        print("\n## Instructions")
        tok = BertTokenizer()
        syn_r2r = json.loads((default / "R2R" / "R2R_train.json").read_text())
        syn_rev = json.loads((default / "REVERIE" / "REVERIE_train.json").read_text())
        cols = {
            "synthetic R2R": [t for r in syn_r2r for t in r["instructions"]],
            "synthetic REVERIE": [t for r in syn_rev for t in r["instructions"]],
        }
        for name, f in (
            ("R2R train", SHARED / "R2R" / "R2R_train.json"),
            ("REVERIE train", SHARED / "REVERIE" / "REVERIE_train.json"),
        ):
            if f.is_file():
                cols[name] = [t for r in json.loads(f.read_text()) for t in r["instructions"]]
        stats = {k: text_stats(v, tok) for k, v in cols.items()}
        names = list(stats)
        print("| " + " | ".join(f"{x:>24}" for x in ["", *names]) + " |")
        for k, label, p in (
            ("n", "instructions", 0),
            ("words_mean", "words, mean", 1),
            ("words_pct", "words p5 p25 p50 p75 p95", 0),
            ("tokens_mean", "BERT tokens, mean", 1),
            ("spatial", "with spatial tokens", 3),
            ("numerical", "with numerical tokens", 3),
            ("both", "with both", 3),
        ):
            print(
                "| "
                + " | ".join(f"{x:>24}" for x in [label, *(fmt(stats[n][k], p) for n in names)])
                + " |"
            )
        hops, dist = r2r_paths(syn_r2r)
        print("\nexpert paths (R2R train)")
        row("", "synthetic", "R2R" if (SHARED / "R2R").is_dir() else "", "")
        real_recs = (
            json.loads((SHARED / "R2R" / "R2R_train.json").read_text())
            if (SHARED / "R2R" / "R2R_train.json").is_file()
            else None
        )
        rh, rd = r2r_paths(real_recs) if real_recs else (None, None)
        row("edges, mean", f"{hops.mean():.2f}", f"{rh.mean():.2f}" if real_recs else "", "")
        row(
            "metres, mean",
            f"{np.nanmean(dist):.2f}",
            f"{np.nanmean(rd):.2f}" if real_recs else "",
            "",
        )
        for e in range(3, 8):
            row(
                f"fraction with {e} edges",
                f"{np.mean(hops == e):.3f}",
                f"{np.mean(rh == e):.3f}" if real_recs else "",
                "",
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
