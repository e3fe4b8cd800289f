"""glibc's malloc with and without transparent huge pages, on the synthetic pre-training loop.

``bevbert-jax`` starts itself again with ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``
(:func:`bevbert_jax.hugepages.hugepage_env`). This times why: each row is a fresh child process
(the tunable is read when a process starts) that runs the real loop body of
:func:`bevbert_jax.pretrain.train.train` (``next(pipeline)`` -> ``to_global`` -> the task's
jitted step, tasks drawn 5:5:1) on configs/synthetic.py: ``--warmup`` steps (compilation
included, from a compilation cache after the first row), then ``--steps`` timed steps. The
rows alternate, off / on / off / on ..., so that the box's drift hits both alike; the table
gives each row and the ratio of the medians. Per row: seconds a step, the process's user and
system CPU time over the window (in cores: 2.0 is both cores of a 2-core box all the time),
and its minor page faults a step. The timed steps see the same batches in every row (the
pipeline is seeded), and the last loss is printed: it is the same with and without.

Usage::

    python benchmarks/bench_hugepages.py                      # world under workdirs/world
    python benchmarks/bench_hugepages.py --world W --steps 44 --pairs 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARK = "BENCH_HUGEPAGES_RESULT "


def child(world: str, steps: int, warmup: int, cache: str) -> None:
    import resource
    import time

    import jax

    from bevbert_jax import parallel, prepare
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain.step import TrainSteps

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    cfg = config_lib.load_config(str(ROOT / "configs" / "synthetic.py"), [f"data.root={world}"])
    mesh = parallel.make_mesh(cfg)
    ts = TrainSteps(cfg, bevbert.from_config(cfg), mesh)
    rng = jax.random.key(int(cfg.seed))
    state = ts.init(rng)
    ds = prepare.prepare_maps(cfg, progress=False, say=lambda m: None)
    pipe = input_lib.TrainPipeline(cfg, ds[str(cfg.data.train_splits[0])])
    try:
        for _ in range(warmup):
            b = next(pipe)
            state, m = ts(b.task, state, input_lib.to_global(b, mesh), rng)
        jax.block_until_ready(m)
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        for _ in range(steps):
            b = next(pipe)
            state, m = ts(b.task, state, input_lib.to_global(b, mesh), rng)
        jax.block_until_ready((state, m))
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
    finally:
        pipe.close()
    out = dict(
        s_per_step=wall / steps,
        user_cores=(r1.ru_utime - r0.ru_utime) / wall,
        sys_cores=(r1.ru_stime - r0.ru_stime) / wall,
        faults_per_step=(r1.ru_minflt - r0.ru_minflt) / steps,
        last_loss=float(m["loss"]),
    )
    print(MARK + json.dumps(out), flush=True)


def run_row(hugepages: bool, args) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    env["BEVBERT_HUGEPAGES"] = "0"  # this script decides, not bevbert_jax.main
    if hugepages:
        env["GLIBC_TUNABLES"] = "glibc.malloc.hugetlb=1"
    cmd = [sys.executable, __file__, "--child", "--world", str(args.world)]
    cmd += ["--steps", str(args.steps), "--warmup", str(args.warmup), "--cache", str(args.cache)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    for line in p.stdout.splitlines():
        if line.startswith(MARK):
            return json.loads(line[len(MARK) :])
    raise SystemExit(f"a row failed (exit {p.returncode}):\n{p.stderr[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--world",
        type=Path,
        default=ROOT / "workdirs" / "world",
        help="the synthetic world (made with its maps if absent)",
    )
    ap.add_argument("--steps", type=int, default=44, help="timed steps per row (4 task cycles)")
    ap.add_argument("--warmup", type=int, default=20, help="untimed steps first (compiles)")
    ap.add_argument("--pairs", type=int, default=2, help="off/on row pairs")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bevbert-bench-hugepages-cache"))
    ap.add_argument("--timeout", type=int, default=1800)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(str(args.world), args.steps, args.warmup, str(args.cache))
        return
    rows = []
    print(f"synthetic pre-training loop, {args.steps} timed steps a row, world {args.world}")
    print("| row | huge pages | s/step | user cores | sys cores | page faults/step | last loss |")
    print("|---|---|---|---|---|---|---|")
    for i in range(2 * args.pairs):
        on = bool(i % 2)
        r = run_row(on, args)
        rows.append((on, r))
        print(
            f"| {i + 1} | {'on' if on else 'off'} | {r['s_per_step']:.3f} | "
            f"{r['user_cores']:.2f} | {r['sys_cores']:.2f} | {r['faults_per_step']:.0f} | "
            f"{r['last_loss']:.6f} |",
            flush=True,
        )
    med = {
        on: statistics.median(r["s_per_step"] for o, r in rows if o == on) for on in (False, True)
    }
    print(
        f"\nmedian s/step: off {med[False]:.3f}, on {med[True]:.3f}: "
        f"on takes {med[True] / med[False]:.2f}x the time of off"
    )


if __name__ == "__main__":
    main()
