"""Accelerator readiness: per task and dtype, step time, MFU, peak memory, compile time, input
wait, and whether ``model.kernels=accelerator`` computes the ``cpu`` kernels' outputs.

Pre-training, one row per (dtype, task): the task's jitted train step
(:class:`~bevbert_jax.pretrain.step.TrainSteps`: forward + loss + backward + clip + AdamW, data
parallel over every local device) at ``--config`` (``full``: DESIGN.md's anchor shapes of
configs/r2r_pretrain.py, the default on a GPU or TPU; ``tiny``: configs/tiny.py, the default on
a CPU, where this runs as the suite's smoke test):

- ``compile s``: the first call (trace + compile); ``step ms``: the median of ``--steps`` timed
  steps after ``--warmup``; batches are made before the clock starts (dummy batches of the
  layout, :func:`bevbert_jax.testing.dummy_batch`);
- ``MFU``: the step's FLOPs (XLA's cost analysis of the compiled step, all devices) / step
  time / the devices' dense peak
  for the dtype (:data:`PEAKS` by device kind, ``--peak-tflops`` to give it; on a CPU the
  measured matmul peak, :func:`bench_model.peak_matmul_flops`);
- ``peak GiB``: the device's ``peak_bytes_in_use`` (n/a where the backend does not report it,
  as on CPU);
- ``input wait``: with ``--maps`` (a config whose maps are built: ``data.root`` set), the
  real :class:`~bevbert_jax.pretrain.input.TrainPipeline`'s wait per step over the same steps;
  n/a with dummy batches;
- ``kernels``: the largest difference between the task's eval-mode outputs under
  ``kernels=accelerator`` and ``kernels=cpu`` (same parameters and batch), relative to the
  outputs' scale; ``ok`` below ``--tol`` (1e-4 for float32, 5e-2 for bfloat16).

Fine-tuning (``--finetune synthetic|full``, ``benchmarks/bench_rollout.py``'s set-up, its world
made under ``--data`` if absent): greedy episodes/s over the val episodes and the share of the
rollout's wall time outside jitted code.

The header says the backend, device kind and count, and the host CPU with its bf16 flags
(:func:`bevbert_jax.cpu.describe`).

Usage::

    python benchmarks/bench_accelerator.py                           # on a GPU/TPU: full size
    python benchmarks/bench_accelerator.py --config tiny --dtypes float32 --steps 2   # CPU smoke
    python benchmarks/bench_accelerator.py --finetune full --data /tmp/bevbert-bench
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

# dense peak TFLOP/s per device by device_kind prefix (vendor data sheets, no sparsity)
PEAKS = {
    "NVIDIA H100": {"bfloat16": 989.0, "float32": 494.0},  # fp32 matmuls run as TF32
    "NVIDIA H200": {"bfloat16": 989.0, "float32": 494.0},
    "NVIDIA A100": {"bfloat16": 312.0, "float32": 156.0},
    "TPU v4": {"bfloat16": 275.0, "float32": 275.0},
    "TPU v5 lite": {"bfloat16": 197.0, "float32": 197.0},
    "TPU v5e": {"bfloat16": 197.0, "float32": 197.0},
    "TPU v5p": {"bfloat16": 459.0, "float32": 459.0},
    "TPU v6": {"bfloat16": 918.0, "float32": 918.0},
}
TOL = {"float32": 1e-4, "bfloat16": 5e-2}


def device_peak(dtype: str, given: float | None) -> tuple[float, str]:
    """(FLOP/s of all local devices, where the number comes from)."""
    n = jax.local_device_count()
    if given:
        return given * 1e12 * n, "--peak-tflops"
    kind = jax.devices()[0].device_kind
    for prefix, peaks in PEAKS.items():
        if kind.startswith(prefix):
            return peaks[dtype] * 1e12 * n, f"{kind} data sheet"
    if jax.default_backend() == "cpu":
        import bench_model

        dt = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
        return bench_model.peak_matmul_flops(dt, sizes=(512, 1024), reps=3), "measured matmul"
    return float("nan"), f"unknown for {kind}: give --peak-tflops"


def make_config(name: str, dtype: str, batch: int | None, kernels: str, maps: str | None):
    import bench_model

    from bevbert_jax.config import load as config_lib

    per_dev = batch or (8 if name == "full" else 4)
    cfg = bench_model.make_config(name, per_dev * jax.device_count(), "anchor", False, dtype)
    config_lib.apply_override(cfg, "model.kernels", kernels)
    if maps:
        config_lib.apply_override(cfg, "data.root", maps)
    return cfg


def kernels_gap(cfg_cpu, cfg_acc, task: str, params, batch) -> float:
    """max |accelerator - cpu| / max |cpu| over the task's float outputs (eval mode)."""
    from bevbert_jax.models import bevbert, ops

    outs = []
    for cfg in (cfg_cpu, cfg_acc):
        model = bevbert.from_config(cfg)
        f = jax.jit(lambda p, b, m=model: m.apply({"params": p}, b, task, True))
        with ops.using(cfg.model.kernels):  # traced under the config's kernel set
            outs.append(jax.device_get(f(params, batch)))
    gap, scale = 0.0, 0.0
    for k, ref in outs[0].items():
        ref = np.asarray(ref, np.float32)
        got = np.asarray(outs[1][k], np.float32)
        keep = np.abs(ref) < 1e8  # masked logits (NEG_INF) are not outputs
        if keep.any():
            gap = max(gap, float(np.max(np.abs(got - ref)[keep])))
            scale = max(scale, float(np.max(np.abs(ref)[keep])))
    return gap / max(scale, 1e-30)


def peak_gib() -> float | None:
    stats = [d.memory_stats() for d in jax.local_devices()]
    if not all(stats) or "peak_bytes_in_use" not in stats[0]:
        return None
    return max(s["peak_bytes_in_use"] for s in stats) / 2**30


def pretrain_row(args, dtype: str, task: str) -> dict:
    import bench_model

    from bevbert_jax import parallel, testing
    from bevbert_jax.models import bevbert, ops
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain.step import TrainSteps

    kernels = "accelerator" if jax.default_backend() != "cpu" else args.kernels
    cfg = make_config(args.config, dtype, args.batch_size, kernels, args.maps)
    ops.select(kernels)  # this row's run
    mesh = parallel.make_mesh(cfg)
    model = bevbert.from_config(cfg)
    ts = TrainSteps(cfg, model, mesh)
    rng = jax.random.key(0)
    state = ts.init(rng)
    bsz = int(cfg.batch_size)
    batches = [testing.dummy_batch(cfg, bsz, i, tasks=(task,)) for i in range(2)]
    glob = [input_lib.to_global(b, mesh) for b in batches]
    t0 = time.perf_counter()
    state, m = ts(task, state, glob[0], rng)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    flops = bench_model.step_flops(ts.get(task).lower(state, glob[0], rng).compile())
    flops *= jax.local_device_count()  # the cost analysis is one device's program
    times = []
    for i in range(args.warmup + args.steps):
        t = time.perf_counter()
        state, m = ts(task, state, glob[i % 2], rng)
        jax.block_until_ready(m)
        if i >= args.warmup:
            times.append(time.perf_counter() - t)
    if not np.isfinite(float(m["loss"])):
        raise RuntimeError(f"{task} {dtype}: non-finite loss")
    step_s = statistics.median(times)
    wait = None
    if args.maps:
        wait = input_wait(cfg, ts, state, rng, mesh, task, args.steps)
    # the kernels check: the same parameters and batch under both kernel sets
    other = make_config(args.config, dtype, args.batch_size, "cpu", args.maps)
    acc = make_config(args.config, dtype, args.batch_size, "accelerator", args.maps)
    gap = kernels_gap(other, acc, task, jax.device_get(state.params), batches[0])
    peak, where = device_peak(dtype, args.peak_tflops)
    return dict(
        task=task,
        dtype=dtype,
        batch=bsz,
        compile_s=compile_s,
        step_s=step_s,
        gflop=flops / 1e9,
        mfu=flops / step_s / peak,
        peak_from=where,
        peak_gib=peak_gib(),
        wait_ms=None if wait is None else 1e3 * wait,
        kernels_gap=gap,
        kernels_ok=gap < TOL[dtype],
    )


def input_wait(cfg, ts, state, rng, mesh, task, steps) -> float:
    """Seconds per step the real pipeline kept the loop waiting (its ``wait_seconds``)."""
    from bevbert_jax import prepare
    from bevbert_jax.pretrain import input as input_lib

    ds = prepare.prepare_maps(cfg, progress=False, say=lambda m: None)
    pipe = input_lib.TrainPipeline(cfg, ds[str(cfg.data.train_splits[0])])
    try:
        n, w0 = 0, pipe.wait_seconds
        while n < steps:
            b = next(pipe)
            if b.task != task:
                continue
            state, m = ts(task, state, input_lib.to_global(b, mesh), rng)
            jax.block_until_ready(m)
            n += 1
        return (pipe.wait_seconds - w0) / steps
    finally:
        pipe.close()


def finetune_row(args) -> dict:
    import bench_rollout

    out = bench_rollout.setup(args.finetune, Path(args.data))
    r = bench_rollout.bench_row(out, "as is", args.ft_batches, 1, 0)
    return dict(config=args.finetune, **{k: r[k] for k in ("batch", "episodes", "eps_per_s")},
                outside=r["outside"], ms_step=r["ms_step"])  # fmt: skip


def _fmt(x, spec, na="n/a"):
    return na if x is None else format(x, spec)


def main(argv=None) -> int:
    accel = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="full" if accel else "tiny", help="full, tiny or a path")
    ap.add_argument("--dtypes", default="float32,bfloat16" if accel else "float32")
    ap.add_argument("--tasks", default="mlm,hsap,msi")
    ap.add_argument("--batch-size", type=int, help="per device (default: full 8, else 4)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--kernels", default="cpu", help="the kernels timed on a CPU (cpu)")
    ap.add_argument("--peak-tflops", type=float, help="dense peak of one device, TFLOP/s")
    ap.add_argument("--maps", help="data.root of built maps, for the input pipeline's wait")
    ap.add_argument("--finetune", choices=("none", "synthetic", "full"), default="none")
    ap.add_argument("--data", default="/tmp/bevbert-bench", help="bench_rollout's worlds")
    ap.add_argument("--ft-batches", type=int, default=2)
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args(argv)
    from bevbert_jax import cpu

    devs = jax.devices()
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}: {len(devs)} x "
        f"{devs[0].device_kind}; host CPU: {cpu.describe()}",
        flush=True,
    )
    rows = []
    head = (
        "| dtype | task | batch | compile s | step ms | GFLOP/step | MFU | peak GiB | "
        "input wait ms/step | kernels (accelerator vs cpu) |"
    )
    print(head + "\n|" + "---|" * (head.count("|") - 1), flush=True)
    for dtype in args.dtypes.split(","):
        for task in args.tasks.split(","):
            r = pretrain_row(args, dtype, task)
            rows.append(r)
            print(
                f"| {dtype} | {task} | {r['batch']} | {r['compile_s']:.1f} | "
                f"{1e3 * r['step_s']:.1f} | {r['gflop']:.3g} | {100 * r['mfu']:.1f} % | "
                f"{_fmt(r['peak_gib'], '.2f')} | {_fmt(r['wait_ms'], '.1f')} | "
                f"{'ok' if r['kernels_ok'] else 'DIFFER'} ({r['kernels_gap']:.1e}) |",
                flush=True,
            )
    print(f"MFU against: {rows[0]['peak_from']}" if rows else "no rows")
    if args.finetune != "none":
        f = finetune_row(args)
        rows.append(f)
        print(
            f"fine-tuning ({f['config']}, batch {f['batch']}, {f['episodes']} greedy episodes): "
            f"{f['eps_per_s']:.2f} episodes/s, {100 * f['outside']:.0f} % of the wall time "
            f"outside jit, {f['ms_step']:.1f} ms per jitted call"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    bad = [r for r in rows if r.get("kernels_ok") is False]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
