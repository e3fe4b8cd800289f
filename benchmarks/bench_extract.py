#!/usr/bin/env python
"""Feature extraction throughput: rendering and each image encoder, per viewpoint.

Rows: rendering the 36 views of the view features (480 x 640, 60 degree VFOV, from 512 px
faces: the simulator's ``_skybox_small``), the 12 horizon views at 224 x 224 for the grid
features, the 12 depth views pooled to 14 x 14; CLIP ViT-B/16 and timm's ImageNet ViT-B/16 on
one viewpoint's images (36 view images, preprocessing included, + 12 grid images), at random
weights. For each: seconds per viewpoint on this CPU (best of ``--reps`` after a compile),
viewpoints/s, XLA's FLOPs and bytes accessed per viewpoint, and from them the time for all
10,800 Matterport viewpoints here and, estimated, on one H100 (FLOPs at ``--mfu`` of the bf16
dense peak, 989 TFLOP/s; bytes at the HBM bandwidth, 3.35 TB/s; whichever is longer).
The simulator renders about 1000 RGB-D frames/s at 640 x 480 on a Titan X (its README): 36 ms
for one viewpoint's 36 views, the reference's rendering cost.

    python benchmarks/bench_extract.py [--viewpoints 1] [--reps 2] [--skip-encoders]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax.features import encode, render
from bevbert_jax.models import vit

H100_BF16 = 989e12
H100_HBM = 3.35e12
MATTERPORT_VIEWPOINTS = 10_800
SIM_MS_PER_VIEWPOINT = 36.0  # 36 frames at ~1000 frames/s (MatterSim README, Titan X)


def cpu_line() -> str:
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        return "cpu: unknown"
    model = next(
        (ln.split(":", 1)[1].strip() for ln in info.splitlines() if "model name" in ln), "?"
    )
    flags = set(
        next(
            (ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []
        )
    )
    have = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    shown = " ".join(have) or "none of avx2/avx512/amx"
    return f"cpu: {model}, {len(jax.devices())} device(s); flags {shown}"


def _cost(fn, args) -> dict:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return cost[0] if isinstance(cost, (list, tuple)) else cost


def measure(fn, args, reps: int, per: int, cost=None):
    """Best time per viewpoint; FLOPs/bytes from ``cost`` = (fn, args, multiplier) where given
    (XLA counts a loop's body once: the renderers' per-view loop is costed on one view)."""
    jf = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jf.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    if cost is None:
        cost = _cost(fn, args)
    else:
        one = _cost(cost[0], cost[1])
        cost = {k: float(one.get(k, 0.0)) * cost[2] for k in ("flops", "bytes accessed")}
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return dict(
        s=min(times) / per,
        flops=float(cost.get("flops", 0.0)) / per,
        bytes=float(cost.get("bytes accessed", 0.0)) / per,
        compile_s=compile_s,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewpoints", type=int, default=1, help="viewpoints per call")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--face", type=int, default=512, help="skybox face size")
    ap.add_argument("--mfu", type=float, default=0.4, help="assumed H100 utilisation of the ViT")
    ap.add_argument("--skip-encoders", action="store_true")
    a = ap.parse_args(argv)
    b = a.viewpoints
    rng = np.random.default_rng(0)
    faces = jnp.asarray(rng.integers(0, 256, (b, 6, a.face, a.face, 3)).astype(np.uint8))
    depth = jnp.asarray(rng.uniform(0.5, 8.0, (b, 6, a.face, a.face)).astype(np.float32))
    rot = jnp.asarray(np.broadcast_to(np.eye(3, dtype=np.float32)[[0, 2, 1]], (b, 3, 3)))
    rows = {}
    pano, grid = render.PANO_VIEWS, render.GRID_VIEWS

    def renderer(spec, fn):
        one = spec._replace(views=spec.views[:1])
        return (
            jax.vmap(lambda f, r: fn(f, r, spec)),
            (jax.vmap(lambda f, r: fn(f, r, one)), len(spec.views)),
        )

    def depth_fn(d, r, spec):
        return render.pool_depth(render.render_depth(d, r, spec))

    for name, spec, fn, x in (
        ("render 36 views 480x640", pano, render.render_rgb, faces),
        ("render 12 views 224x224", grid, render.render_rgb, faces),
        ("depth 12 views -> 14x14", grid, depth_fn, depth),
    ):
        f, (f1, mult) = renderer(spec, fn)
        rows[name] = measure(f, (x, rot), a.reps, b, cost=(f1, (x, rot), mult))
    if not a.skip_encoders:
        views = jnp.asarray(rng.uniform(0, 255, (b * 36, 480, 640, 3)).astype(np.float32))
        tiles = jnp.asarray(rng.uniform(0, 255, (b * 12, 224, 224, 3)).astype(np.float32))
        for name, cfg in (("CLIP ViT-B/16", vit.CLIP_B16), ("timm ViT-B/16", vit.IMAGENET_B16)):
            model = vit.ViT(cfg)
            params = model.init(jax.random.key(0), jnp.zeros((1, 224, 224, 3)))["params"]

            def run(p, v, t, model=model, cfg=cfg):
                a_ = model.apply({"params": p}, encode.preprocess(v, cfg))["embed"]
                g_ = model.apply({"params": p}, encode.preprocess(t, cfg))["patch_tokens"]
                return a_, g_

            rows[f"{name} 36 + 12 images"] = measure(run, (params, views, tiles), a.reps, b)
    print(cpu_line())
    print(
        "| step | s / viewpoint | viewpoints/s | GFLOP / vp | GB / vp | "
        f"all {MATTERPORT_VIEWPOINTS} here | one H100 (est.) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    total = dict(s=0.0, gpu=0.0)
    for name, r in rows.items():
        gpu = max(r["flops"] / (H100_BF16 * a.mfu), r["bytes"] / H100_HBM)
        total["s"] += r["s"]
        total["gpu"] += gpu
        print(
            f"| {name} | {r['s']:.3f} | {1 / r['s']:.2f} | {r['flops'] / 1e9:.1f} | "
            f"{r['bytes'] / 1e9:.2f} | {r['s'] * MATTERPORT_VIEWPOINTS / 3600:.1f} h | "
            f"{gpu * MATTERPORT_VIEWPOINTS / 60:.2f} min |"
        )
    print(
        f"| all | {total['s']:.3f} | {1 / total['s']:.2f} | | | "
        f"{total['s'] * MATTERPORT_VIEWPOINTS / 3600:.1f} h | "
        f"{total['gpu'] * MATTERPORT_VIEWPOINTS / 60:.2f} min |"
    )
    r = rows["render 36 views 480x640"]
    print(
        f"rendering the 36 views: {r['s'] * 1e3:.0f} ms a viewpoint on this CPU against the "
        f"simulator's ~{SIM_MS_PER_VIEWPOINT:.0f} ms on a Titan X GPU "
        f"({r['s'] * 1e3 / SIM_MS_PER_VIEWPOINT:.1f}x)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
