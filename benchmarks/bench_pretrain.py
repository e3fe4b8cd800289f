"""Pre-training throughput: examples/s, MFU and the data-wait share of the real train loop body.

Table 1, one row per (config, devices, dtype): the body of :func:`bevbert_jax.pretrain.train.train`
(``next(pipeline)`` -> :func:`~bevbert_jax.pretrain.input.to_global` -> the task's jitted
:class:`~bevbert_jax.pretrain.step.TrainSteps` step, tasks drawn by ``task_for_step`` with the
config's ratios, 5:5:1 MLM:HSAP:MSI) over ``--steps`` steps after compilation and ``--warmup``
untimed steps, dispatched asynchronously like the loop (one sync at the window's end). Each
repeat rewinds the pipeline to the same position (``set_state``), so every repeat times the same
steps, tasks and batches; the fastest of ``--repeats`` is reported.

- ``tiny``: configs/tiny.py with tests/test_pretrain_run.py's reduced world; ``synthetic``:
  configs/synthetic.py on its default world. Both read real maps, made once under ``--data``
  (``bevbert_jax.prepare.prepare_maps``: world + maps of every split) and reused after.
- ``full`` (only with ``--full``): configs/r2r_pretrain.py at its shipped shapes, batch
  ``--full-batch-per-device`` per device, on :func:`bevbert_jax.testing.dummy_batch` batches
  (no data, so no data wait: n/a).
- devices: each count runs in a fresh subprocess with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (the count is fixed when jax starts);
  the mesh is ``parallel.make_mesh`` over all of them (data parallel, global batch as configured).
- MFU = sum over the timed steps of the XLA cost-analysis FLOPs of that step's compiled task
  step (:func:`bench_model.step_flops`, per device, times the device count) / the window's wall
  time / this machine's peak matmul rate (:func:`bench_model.peak_matmul_flops`, measured in the
  parent before and after every row, the highest seen used for all rows). With N devices the
  count includes the optimiser update and clip that every device repeats on its replica.
- data wait = the pipeline's ``wait_seconds`` over the window / its wall time. The loop
  dispatches asynchronously, so the consumer may block on the queue while the device still
  computes: the wait is not all lost time. Hence also ``s/step, data ready``: the same steps
  (same tasks and batches) with every global batch made before the clock starts, and ``input
  overhead`` = 1 - that / the loop's time, what the input side (building examples on the same
  cores, ``to_global``) really costs the loop (can read slightly negative from noise).

Table 2: the full-size step at DESIGN.md's anchor shapes (:func:`bench_model.make_config` /
:func:`bench_model.bench_one`, batch 8, forward + backward + clip + AdamW on dummy batches)
beside the authors' PyTorch step times quoted in DESIGN.md, which are not re-run here
(``benchmarks/bench_official.py`` runs the authors' model and ours interleaved, the only
comparison DESIGN.md counts).

Usage::

    python benchmarks/bench_pretrain.py                       # tiny, synthetic at 1 and 8 devices
    python benchmarks/bench_pretrain.py --full --devices 1 --steps 3 --no-anchor
    python benchmarks/bench_pretrain.py --configs tiny --devices 1 --dtypes float32,bfloat16
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

from bevbert_jax import testing  # noqa: E402 - numpy only: jax starts later, per subprocess

# the tests' reduced world and the sizes that fit it (the logging, checkpoint
# and schedule overrides of that test are left out: the benchmark does not run train())
TINY_WORLD = [
    *testing.TINY_WORLD,
    "maps.max_kappa_nodes=8",
    "batch_size=8",
]
CONFIGS = {
    "tiny": "configs/tiny.py",
    "synthetic": "configs/synthetic.py",
    "full": "configs/r2r_pretrain.py",
}
# DESIGN.md "Speed anchors on this CPU": the authors' GlocalTextPathCMTPreTraining step, batch 8
THEIRS = {
    "float32": {"mlm": 4.2, "hsap": 8.4, "msi": 6.5},
    "bfloat16": {"mlm": 2.2, "hsap": 4.1, "msi": 3.4},
}
THEIRS_NOTE = "quoted, measured Dec 2026 on this machine type, not re-run"
MARK = "BENCH_PRETRAIN_RESULT "


def make_config(name: str, devices: int, dtype: str, data: Path, full_per_device: int):
    """The experiment config of a benchmark row (``name`` in CONFIGS)."""
    from bevbert_jax.config import load as config_lib

    cfg = config_lib.load_config(str(HERE.parent / CONFIGS[name]))
    over = [f"model.dtype={dtype}"]
    if name == "tiny":
        over += TINY_WORLD
    if name == "full":
        over += [f"batch_size={full_per_device * devices}"]
    else:
        over += [f"data.root={data / name}"]
    for o in over:
        k, v = o.split("=", 1)
        config_lib.apply_override(cfg, k, v)
    return cfg


def prepare(name: str, data: Path) -> None:
    """World + maps of every split of a data-reading config, made under ``data`` if absent."""
    from bevbert_jax import prepare as prepare_lib

    cfg = make_config(name, 1, "float32", data, 1)
    t = time.perf_counter()
    prepare_lib.prepare_maps(
        cfg, progress=False, say=lambda m: print(f"  [{name}] {m}", flush=True)
    )
    print(
        f"  [{name}] data ready under {cfg.data.root} ({time.perf_counter() - t:.1f} s)", flush=True
    )


# ---- one row, in a child process with N fake devices ----------------------------------------


def run_row(
    name: str, dtype: str, data: Path, steps: int, warmup: int, repeats: int, full_per_device: int
) -> dict:
    import bench_model
    import jax
    import numpy as np

    from bevbert_jax import parallel, testing
    from bevbert_jax import prepare as prepare_lib
    from bevbert_jax.config import names as registry
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain import tasks as tasks_lib
    from bevbert_jax.pretrain.step import TrainSteps
    from bevbert_jax.trees import count_params

    jax.config.update("jax_compilation_cache_dir", str(data / "jax-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    n_dev = jax.device_count()
    cfg = make_config(name, n_dev, dtype, data, full_per_device)
    mesh = parallel.make_mesh(cfg)
    model = bevbert.from_config(cfg)
    ts = TrainSteps(cfg, model, mesh)
    rng = jax.random.key(int(cfg.seed))
    state = ts.init(rng)
    seed, bsz = int(cfg.seed), int(cfg.batch_size)
    names, ratios = tuple(cfg.tasks.names), tuple(cfg.tasks.ratios)
    live = [registry.canonical_task(t) for t, r in zip(names, ratios) if r > 0]

    def task_of(s: int) -> str:
        return registry.canonical_task(tasks_lib.task_for_step(seed, s, names, ratios))

    pipe = None
    if name == "full":
        dummies = {t: testing.dummy_batch(cfg, bsz, 0, tasks=(t,)) for t in live}

        class _Dummy:  # the loop's next(pipe) without data: a fixed batch per task
            step, wait_seconds = 0, 0.0

            def __next__(self):
                t = task_of(self.step)
                self.step += 1
                return input_lib.Batch(
                    self.step - 1,
                    t,
                    dummies[t],
                    np.zeros(bsz, np.int64),
                    np.zeros(bsz, np.int64),
                    np.ones(bsz, bool),
                )

            def get_state(self):
                return self.step

            def set_state(self, s):
                self.step = s

            def close(self):
                pass

        pipe = _Dummy()
    else:
        ds = prepare_lib.prepare_maps(cfg, progress=False, say=lambda m: None)
        pipe = input_lib.TrainPipeline(cfg, ds[str(cfg.data.train_splits[0])])

    # compile: the loop's steps until every task of the mix has run once (as train() does)
    flops, compile_s, seen = {}, {}, {}
    while len(seen) < len(live):
        b = next(pipe)
        g = input_lib.to_global(b, mesh)
        t0 = time.perf_counter()
        state, m = ts(b.task, state, g, rng)
        jax.block_until_ready(m)
        if b.task not in seen:
            seen[b.task] = g
            compile_s[b.task] = time.perf_counter() - t0
    for t, g in seen.items():  # the same executable again (cached): its cost analysis
        flops[t] = bench_model.step_flops(ts.get(t).lower(state, g, rng).compile()) * n_dev
    del seen
    start = pipe.get_state()
    best, best_ready = None, float("inf")
    for _ in range(repeats):
        # (a) the loop body: next(pipe) -> to_global -> step, dispatched asynchronously
        pipe.set_state(start)
        for _ in range(warmup):
            b = next(pipe)
            state, m = ts(b.task, state, input_lib.to_global(b, mesh), rng)
        jax.block_until_ready((state, m))
        wait0, mix, pending = pipe.wait_seconds, [], []
        t0 = time.perf_counter()
        for _ in range(steps):
            b = next(pipe)
            state, m = ts(b.task, state, input_lib.to_global(b, mesh), rng)
            mix.append(b.task)
            pending.append(m)
        jax.block_until_ready((state, pending))
        wall = time.perf_counter() - t0
        wait = pipe.wait_seconds - wait0
        if best is None or wall < best["wall_s"]:
            best = dict(wall_s=wall, wait_s=wait, mix=mix)
        losses = [float(x["loss"]) for x in jax.device_get(pending)]
        if not all(np.isfinite(losses)):
            raise RuntimeError(f"{name}: non-finite loss in the timed steps: {losses}")
        # (b) the same steps with their global batches made before the clock starts: the
        # steps alone, so (a) - (b) is what the input side really costs the loop
        pipe.set_state(start)
        ready = [
            (b.task, input_lib.to_global(b, mesh))
            for b in (next(pipe) for _ in range(warmup + steps))
        ]
        for task, g in ready[:warmup]:
            state, m = ts(task, state, g, rng)
        jax.block_until_ready((state, m))
        t0 = time.perf_counter()
        for task, g in ready[warmup:]:
            state, m = ts(task, state, g, rng)
        jax.block_until_ready((state, m))
        best_ready = min(best_ready, time.perf_counter() - t0)
        del ready
    pipe.close()
    mix = best["mix"]
    return dict(
        config=name,
        devices=n_dev,
        dtype=dtype,
        batch=bsz,
        steps=steps,
        wall_s=best["wall_s"],
        ready_s=best_ready,
        wait_s=None if name == "full" else best["wait_s"],
        flops=sum(flops[t] for t in mix),
        task_flops=flops,
        compile_s=compile_s,
        mix={t: mix.count(t) for t in live},
        traces=dict(ts.traces),
        params=int(count_params(state.params)),
    )


def _child(args) -> int:
    r = run_row(
        args.child,
        args.dtypes,
        Path(args.data),
        args.steps,
        args.warmup,
        args.repeats,
        args.full_batch_per_device,
    )
    print(MARK + json.dumps(r), flush=True)
    return 0


def _spawn(args, name: str, devices: int, dtype: str) -> dict | None:
    env = dict(os.environ)
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}".strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep
    )
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        name,
        "--dtypes",
        dtype,
        "--data",
        str(args.data),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
        "--repeats",
        str(args.repeats),
        "--full-batch-per-device",
        str(args.full_batch_per_device),
    ]
    p = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, timeout=args.timeout)
    for line in p.stdout.splitlines():
        if line.startswith(MARK):
            return json.loads(line[len(MARK) :])
    why = " (killed: out of memory?)" if p.returncode == -9 else ""
    print(
        f"  {name} x{devices} {dtype}: failed (exit {p.returncode}{why})\n{p.stdout[-2000:]}",
        flush=True,
    )
    return None


# ---- the tables -------------------------------------------------------------------------------


def _loop_table(rows: list[dict], peaks: dict[str, float]) -> list[str]:
    out = [
        "| config | devices | dtype | global batch | params | tasks timed (mlm/hsap/msi) "
        "| GFLOP/step | s/step | examples/s | MFU | data wait | s/step, data ready "
        "| input overhead "
        "| first call s (compile; mlm/hsap/msi) |",
        "|---|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        order = [t for t in ("mlm", "hsap", "msi") if t in r["mix"]] + sorted(
            t for t in r["mix"] if t not in ("mlm", "hsap", "msi")
        )
        first = "/".join(f"{r['compile_s'][t]:.1f}" for t in order)
        wait = "n/a" if r["wait_s"] is None else f"{100 * r['wait_s'] / r['wall_s']:.1f}%"
        mfu = r["flops"] / r["wall_s"] / peaks[r["dtype"]]
        out.append(
            f"| {r['config']} | {r['devices']} | {r['dtype']} | {r['batch']} "
            f"| {r['params'] / 1e6:.2f}M | {'/'.join(str(r['mix'][t]) for t in order)} "
            f"| {r['flops'] / r['steps'] / 1e9:.2f} | {r['wall_s'] / r['steps']:.3f} "
            f"| {r['steps'] * r['batch'] / r['wall_s']:.1f} | {100 * mfu:.1f}% | {wait} "
            f"| {r['ready_s'] / r['steps']:.3f} | {100 * (1 - r['ready_s'] / r['wall_s']):.1f}% "
            f"| {first} |"
        )
    return out


def _anchor_table(dtypes, steps: int, warmup: int, peaks: dict[str, float]) -> list[str]:
    import bench_model

    weights = bench_model.WEIGHTS
    out = [
        "| dtype | task | GFLOP/step | ours s/step | MFU | theirs s/step (PyTorch, "
        f"{THEIRS_NOTE}) | ours / theirs |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for dt in dtypes:
        cfg = bench_model.make_config("full", 8, "anchor", False, dt)
        res = {}
        for task in ("mlm", "hsap", "msi"):
            res[task] = bench_model.bench_one(cfg, task, steps, warmup)
            r = res[task]
            print(
                f"  anchor {dt} {task}: {r['step_s']:.2f} s/step (compile {r['compile_s']:.0f}"
                f" s, {r['params']:,} params)",
                flush=True,
            )
        w = sum(weights.values())
        res["5:5:1"] = dict(
            step_s=sum(weights[t] * res[t]["step_s"] for t in weights) / w,
            flops=sum(weights[t] * res[t]["flops"] for t in weights) / w,
        )
        theirs = dict(THEIRS[dt])
        theirs["5:5:1"] = sum(weights[t] * theirs[t] for t in weights) / w
        peaks[dt] = max(peaks[dt], _peak(dt))
        for task, r in res.items():
            out.append(
                f"| {dt} | {task} | {r['flops'] / 1e9:.0f} | {r['step_s']:.2f} "
                f"| {100 * r['flops'] / r['step_s'] / peaks[dt]:.1f}% "
                f"| {theirs[task]:.2f} | {r['step_s'] / theirs[task]:.2f} |"
            )
    return out


def _peak(dtype: str) -> float:
    import bench_model
    import jax.numpy as jnp

    return bench_model.peak_matmul_flops(jnp.bfloat16 if dtype == "bfloat16" else jnp.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--configs",
        default="tiny,synthetic",
        help="comma separated, of tiny, synthetic (and full, or use --full)",
    )
    ap.add_argument(
        "--full",
        action="store_true",
        help="add the full config (r2r_pretrain at its shipped shapes, dummy batches; slow on CPU)",
    )
    ap.add_argument("--devices", default="1,8", help="fake CPU device counts, comma separated")
    ap.add_argument(
        "--dtypes", default="float32", help="model.dtype values, comma separated (both tables)"
    )
    ap.add_argument("--steps", type=int, default=11, help="timed loop steps per repeat")
    ap.add_argument("--warmup", type=int, default=2, help="untimed loop steps before them")
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="repeats of the same timed steps; the fastest is reported",
    )
    ap.add_argument("--full-batch-per-device", type=int, default=1, choices=(1, 2))
    ap.add_argument(
        "--data",
        type=Path,
        default=Path("/tmp/bevbert-bench-data"),
        help="cache folder of the tiny and synthetic worlds + maps (made if absent) "
        "and of the persistent compilation cache",
    )
    ap.add_argument("--no-anchor", action="store_true", help="skip the anchor-shape table")
    ap.add_argument(
        "--anchor-steps",
        type=int,
        default=2,
        help="timed steps per anchor task (bench_model's best of)",
    )
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per row's subprocess")
    ap.add_argument("--child", help=argparse.SUPPRESS)  # internal: one row, result as JSON
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)

    import jax

    configs = [c for c in args.configs.split(",") if c]
    if args.full and "full" not in configs:
        configs.append("full")
    bad = [c for c in configs if c not in CONFIGS]
    if bad:
        ap.error(f"unknown configs {bad}; use {sorted(CONFIGS)}")
    dtypes = args.dtypes.split(",")
    devices = [int(d) for d in args.devices.split(",")]
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPUs; {args.steps} timed steps after "
        f"{args.warmup} warm-up, best of {args.repeats}",
        flush=True,
    )
    for c in configs:
        if c != "full":
            prepare(c, args.data)
    peaks = {dt: _peak(dt) for dt in dtypes}
    rows = []
    for c in configs:
        for n in devices:
            for dt in dtypes:
                print(f"  running {c} on {n} device(s), {dt} ...", flush=True)
                t = time.perf_counter()
                r = _spawn(args, c, n, dt)
                if r is not None:
                    rows.append(r)
                    print(
                        f"  {c} x{n} {dt}: {r['steps'] * r['batch'] / r['wall_s']:.1f} "
                        f"examples/s, traces {r['traces']} ({time.perf_counter() - t:.0f} s)",
                        flush=True,
                    )
                peaks[dt] = max(peaks[dt], _peak(dt))
    anchor = None
    if not args.no_anchor:
        anchor = _anchor_table(dtypes, args.anchor_steps, 1, peaks)
    print()
    print(
        "peak matmul (highest seen, used for every MFU): "
        + ", ".join(f"{dt} {p / 1e9:.0f} GFLOP/s" for dt, p in peaks.items())
    )
    print()
    print("\n".join(_loop_table(rows, peaks)))
    if anchor is not None:
        print()
        print(
            "Full-size step at DESIGN.md's anchor shapes (batch 8, text 80, 5 x 37 views, 21 "
            "nodes, 21x21 map; forward + backward + clip + AdamW, bench_model.bench_one):"
        )
        print()
        print("\n".join(anchor))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
