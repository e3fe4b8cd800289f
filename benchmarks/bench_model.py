"""Training-step speed of the BEVBert model: samples/s and model-FLOP utilisation (MFU).

One step = forward + the task's pre-training loss (:func:`bevbert_jax.pretrain.losses.task_losses`)
+ backward + global-norm clip + AdamW, on random valid batches
(:func:`bevbert_jax.testing.dummy_batch`), per pre-training task and compute dtype. MFU = XLA
cost-analysis FLOPs of the compiled step / step time / the measured peak matmul rate of this
machine for the same dtype (a large square jitted matmul). The 'weighted' row mixes the
tasks 5:5:1 (MLM:HSAP:MSI) like the paper's pre-training.

It first prints the cost of one full-size dropout keep-mask per generator (JAX's bernoulli with
threefry or rbg keys against :func:`bevbert_jax.models.cpu_ops.keep_mask`, which the model uses).

The default ``anchor`` shapes are those of the PyTorch speed anchors in DESIGN.md (text 80
tokens, 5 panoramas x 37 views, 21 topo nodes, 21 x 21 map, batch 8, dropout 0.1).
``--shipped`` adds one row per task of every shipped dataset config at its own static sizes
(T = maps.max_steps, N = maps.max_nodes, L = model.max_text_len, sized from the data), for the
tasks that config trains; ``--flops-only`` prints the FLOPs without compiling or timing.

Usage (a few steps; the full config is slow on 2 shared cores)::

    python benchmarks/bench_model.py --configs tiny,full --dtypes float32,bfloat16 --steps 2
    python benchmarks/bench_model.py --configs full --shipped --flops-only --dtypes float32
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bevbert_jax import cpu, testing, trees
from bevbert_jax.config import load as config_lib
from bevbert_jax.config import names as registry
from bevbert_jax.models import bevbert as M
from bevbert_jax.models.cpu_ops import keep_mask
from bevbert_jax.pretrain.losses import reduce_loss, task_losses
from bevbert_jax.train.optim import OptimSpec, make_optimizer

WEIGHTS = {"mlm": 5, "hsap": 5, "msi": 1}
# the dataset configs whose own shapes --shipped measures
SHIPPED = (
    "r2r_pretrain",
    "r2r_finetune",
    "reverie_pretrain",
    "reverie_finetune",
    "rxr_pretrain",
    "rxr_finetune",
    "synthetic",
)


def peak_matmul_flops(dtype, sizes=(1024, 2048, 3072), reps: int = 5) -> float:
    """Best sustained FLOP/s of square jitted matmuls (chains of 4, so none can be skipped).

    The best over a few sizes and repetitions: on a shared machine a single measurement
    under-reads the peak (and so over-reads the MFU).
    """
    best_rate = 0.0
    for n in sizes:
        a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32).astype(dtype)
        b = (jax.random.normal(jax.random.key(1), (n, n), jnp.float32) / np.sqrt(n)).astype(dtype)

        @jax.jit
        def f(x, b=b):
            for _ in range(4):
                x = jnp.dot(x, b, preferred_element_type=jnp.float32).astype(dtype)
            return x

        f(a).block_until_ready()
        for _ in range(reps):
            t = time.perf_counter()
            f(a).block_until_ready()
            best_rate = max(best_rate, 4 * 2.0 * n**3 / (time.perf_counter() - t))
    return best_rate


def step_flops(lowered_or_compiled) -> float:
    """XLA cost-analysis FLOPs of a lowered or compiled jitted function (0 when XLA gives none).

    For a program partitioned over several devices this is the FLOPs of ONE device's program.
    """
    cost = lowered_or_compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", 0.0)) if cost else 0.0


def dropout_mask_table(shape=(8, 12, 441, 441), reps: int = 5) -> None:
    """Keep-mask cost for one full-size attention-probability dropout, per generator."""
    gens = {
        "jax.random.bernoulli, threefry2x32": (
            jax.random.key(0, impl="threefry2x32"),
            lambda k: jax.random.bernoulli(k, 0.9, shape),
        ),
        "jax.random.bernoulli, rbg": (
            jax.random.key(0, impl="rbg"),
            lambda k: jax.random.bernoulli(k, 0.9, shape),
        ),
        "cpu_ops.keep_mask (counter hash, ours)": (
            jax.random.key(0),
            lambda k: keep_mask(k, shape, 0.9),
        ),
    }
    rows = []
    for name, (key, fn) in gens.items():
        f = jax.jit(lambda k, fn=fn: jnp.sum(fn(k)))
        f(key).block_until_ready()
        best = float("inf")
        for _ in range(reps):
            t = time.perf_counter()
            f(key).block_until_ready()
            best = min(best, time.perf_counter() - t)
        rows.append((name, best))
    print(f"dropout keep-mask over {shape} ({np.prod(shape) / 1e6:.1f}M elements):")
    for name, s in rows:
        print(f"  {name:40s} {1e3 * s:8.1f} ms  ({s / rows[-1][1]:5.1f}x ours)")


def make_config(name: str, batch_size: int, shapes: str, remat: bool, dtype: str):
    if name == "tiny":
        cfg = config_lib.load_config("tiny")
    elif name == "full":
        cfg = config_lib.load_config("configs/r2r_pretrain.py")
    else:
        cfg = config_lib.load_config(name)
    over = {"model.dtype": dtype, "model.remat": str(remat), "batch_size": str(batch_size)}
    if shapes == "anchor" and name == "full":
        over.update({"maps.max_steps": "5", "maps.max_nodes": "21", "model.max_text_len": "80"})
    for k, v in over.items():
        config_lib.apply_override(cfg, k, v)
    return cfg


def bench_one(cfg, task: str, steps: int, warmup: int, seed: int = 0, flops_only: bool = False):
    model = M.from_config(cfg)
    params = jax.jit(lambda k: M.init_params(model, cfg, k))(jax.random.key(seed))
    # the reference's AdamW, clip and schedule, as in training
    opt = make_optimizer(OptimSpec.from_config(cfg))
    opt_state = opt.init(params)
    b = {k: jnp.asarray(v) for k, v in testing.dummy_batch(cfg, int(cfg.batch_size), seed).items()}

    def step(params, opt_state, batch, key):
        def loss_fn(p):
            out = model.apply({"params": p}, batch, task, False, rngs={"dropout": key})
            return reduce_loss(*task_losses(task, out, batch))

        loss, grads = jax.value_and_grad(loss_fn)(params)
        upd, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, loss

    jstep = jax.jit(step, donate_argnums=(0, 1))
    if flops_only:
        return dict(
            step_s=float("nan"),
            compile_s=float("nan"),
            params=trees.count_params(params),
            flops=step_flops(jstep.lower(params, opt_state, b, jax.random.key(1))),
        )
    t0 = time.perf_counter()
    compiled = jstep.lower(params, opt_state, b, jax.random.key(1)).compile()
    compile_s = time.perf_counter() - t0
    flops = step_flops(compiled)
    times = []
    key = jax.random.key(2)
    for i in range(warmup + steps):
        key, sub = jax.random.split(key)
        t = time.perf_counter()
        params, opt_state, loss = compiled(params, opt_state, b, sub)
        loss.block_until_ready()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    if not np.isfinite(float(loss)):
        raise RuntimeError(f"non-finite loss in {task}")
    # best of the timed steps: on a shared machine the minimum is the least noisy estimate
    return dict(
        step_s=float(np.min(times)),
        flops=flops,
        compile_s=compile_s,
        params=trees.count_params(params),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--configs",
        default="tiny,full",
        help="tiny, full (= r2r_pretrain) or a config path, comma separated",
    )
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--tasks", default="hsap,mlm,msi")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=3, help="timed steps (the fastest is reported)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument(
        "--shapes",
        default="anchor",
        choices=("anchor", "config"),
        help="anchor: DESIGN.md's PyTorch speed-anchor shapes for the full config",
    )
    ap.add_argument("--remat", action="store_true")
    ap.add_argument(
        "--shipped",
        action="store_true",
        help=f"also measure {', '.join(SHIPPED)} at their own shapes",
    )
    ap.add_argument(
        "--flops-only", action="store_true", help="FLOPs per step only (no compile, no timing)"
    )
    args = ap.parse_args(argv)
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform} ({jax.device_count()} device),"
        f" {os.cpu_count()} CPUs ({cpu.describe()}); batch {args.batch_size};"
        " forward+backward+clip+AdamW"
    )

    def peak(dt):
        if args.flops_only:
            return float("nan")
        return peak_matmul_flops(jnp.bfloat16 if dt == "bfloat16" else jnp.float32)

    if not args.flops_only:
        dropout_mask_table()
    peaks = {}
    for dt in args.dtypes.split(","):
        peaks[dt] = peak(dt)
        print(f"measured peak matmul ({dt}): {peaks[dt] / 1e9:.1f} GFLOP/s")
    hdr = (
        f"{'config':16s} {'dtype':9s} {'task':9s} {'params':>8s} {'GFLOP/step':>11s} "
        f"{'compile s':>9s} {'step s':>8s} {'samples/s':>9s} {'MFU':>6s}"
    )
    print(hdr)
    print("-" * len(hdr))
    runs = [(n, args.shapes) for n in args.configs.split(",")]
    if args.shipped:
        runs += [(n, "config") for n in SHIPPED]
    for name, shapes in runs:
        for dt in args.dtypes.split(","):
            cfg = make_config(name, args.batch_size, shapes, args.remat, dt)
            peaks[dt] = max(peaks[dt], peak(dt))
            rows = {}
            tasks = args.tasks.split(",")
            if shapes == "config" and name in SHIPPED:  # the tasks this config trains
                tasks = [t for t in tasks if t in registry.canonical_tasks(cfg.tasks.names)]
            s = cfg.maps
            if name in SHIPPED:
                print(
                    f"{name}: T={s.max_steps} N={s.max_nodes} S={s.map_scale} "
                    f"L={cfg.model.max_text_len}",
                    flush=True,
                )
            for task in tasks:
                r = bench_one(cfg, task, args.steps, args.warmup, flops_only=args.flops_only)
                rows[task] = r
                # the box's speed drifts: re-measure the peak right after each row and keep the
                # highest seen, so that a slow moment never inflates an MFU
                peaks[dt] = max(peaks[dt], peak(dt))
                mfu = r["flops"] / r["step_s"] / peaks[dt]
                print(
                    f"{name:16s} {dt:9s} {task:9s} {r['params'] / 1e6:7.1f}M "
                    f"{r['flops'] / 1e9:11.1f} {r['compile_s']:9.1f} {r['step_s']:8.3f} "
                    f"{args.batch_size / r['step_s']:9.2f} {100 * mfu:5.1f}%",
                    flush=True,
                )
            print(
                f"{'':16s} {dt:9s} peak matmul so far {peaks[dt] / 1e9:.1f} GFLOP/s (MFU above "
                "uses the peak known when its row was printed)"
            )
            if all(t in rows for t in WEIGHTS):
                w = sum(WEIGHTS.values())
                step = sum(WEIGHTS[t] * rows[t]["step_s"] for t in WEIGHTS) / w
                flops = sum(WEIGHTS[t] * rows[t]["flops"] for t in WEIGHTS) / w
                print(
                    f"{name:16s} {dt:9s} {'weighted':9s} {'':8s} {flops / 1e9:11.1f} "
                    f"{'':9s} {step:8.3f} {args.batch_size / step:9.2f} "
                    f"{100 * flops / step / peaks[dt]:5.1f}%",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
