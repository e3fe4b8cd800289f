"""Our full-size training step against the authors' model, interleaved in fresh processes.

DESIGN.md's speed anchors: only ratios measured in one interleaved run count, because absolute
CPU times drift 2x between days. This script alternates, for every (task, dtype) and every
repetition, one fresh process of ours (:func:`bench_model.bench_one` at the anchor shapes:
batch 8, text 80, 5 x 37 views, 21 topo nodes, 21 x 21 map, dropout 0.1; forward + backward +
clip + AdamW) with one fresh process of the authors' runner, swapping which goes first on every
repetition. Each process reports its best step after ``--warmup`` untimed steps; the table gives
the median (``--stat min``: the best) over repetitions of those bests and ours / theirs. On a
machine that others load unevenly the best is the steadier estimate; ``--rotate K`` starts the
turn order K places later, so that a second run can go first with the other side.

The authors' side is a user-supplied command (``--official``), so none of their code lives in
this repository. It is run as ``<official> --task T --dtype D --steps S --warmup W
--batch-size B`` with T in mlm/hsap/msi (their sap/masksem) and D in float32/bfloat16, and must
print a JSON line holding ``"step_s"`` (seconds per step). DESIGN.md says how to make one from
their ``GlocalTextPathCMTPreTraining`` (torch CPU wheel; torch_scatter's scatter_mean replaced
by ``index_add_``; three ``.cuda()`` calls removed).

``--baseline ROOT`` adds a third side: the same step of another checkout of this repository
(its ``bevbert_jax`` and ``benchmarks/bench_model.py``), e.g. the commit before a speed change,
so that before / after ratios come from the same interleaved run. The sides take turns going
first.

Our processes share a persistent XLA compilation cache (``--cache``, one per side), so only the
first of each (task, dtype) pays the full compile.

Usage::

    python benchmarks/bench_official.py --official "python /tmp/official/run_official.py" \
        --tasks mlm,hsap,msi --dtypes float32,bfloat16 --reps 3
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WEIGHTS = {"mlm": 5, "hsap": 5, "msi": 1}  # the paper's R2R pre-training mix
MARK = "BENCH_OFFICIAL_JSON "


def _ours_child(
    task: str, dtype: str, steps: int, warmup: int, batch: int, cache: str, root: Path
) -> int:
    import jax  # the checkout's bevbert_jax comes first: env_for's PYTHONPATH

    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    # that checkout's bench_model (its own configs), not this file's sibling
    spec = importlib.util.spec_from_file_location("bench_model", root / "benchmarks/bench_model.py")
    bench_model = sys.modules["bench_model"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_model)

    cfg = bench_model.make_config("full", batch, "anchor", False, dtype)
    r = bench_model.bench_one(cfg, task, steps, warmup)
    print(MARK + json.dumps({"step_s": r["step_s"], "compile_s": r["compile_s"]}), flush=True)
    return 0


def _last_json(text: str) -> dict | None:
    for line in reversed(text.splitlines()):
        line = line.removeprefix(MARK).strip()
        if line.startswith("{") and '"step_s"' in line:
            return json.loads(line)
    return None


def _run(cmd: list[str], env: dict, timeout: int) -> float | None:
    t = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    r = _last_json(p.stdout)
    if r is None:
        print(f"  failed (exit {p.returncode}): {shlex.join(cmd)}\n{p.stderr[-1500:]}", flush=True)
        return None
    print(
        f"  {r['step_s']:7.2f} s/step  ({time.perf_counter() - t:5.0f} s wall)  {shlex.join(cmd)}",
        flush=True,
    )
    return float(r["step_s"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", help="the authors' runner command (see the module docstring)")
    ap.add_argument("--tasks", default="mlm,hsap,msi")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--reps", type=int, default=3, help="process pairs per (task, dtype)")
    ap.add_argument("--steps", type=int, default=2, help="timed steps per process (best kept)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--cache", default="/tmp/bevbert-bench-official-cache")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per process")
    ap.add_argument(
        "--baseline", type=Path, help="another checkout of this repository to time as well"
    )
    ap.add_argument("--stat", choices=("median", "min"), default="median")
    ap.add_argument("--rotate", type=int, default=0, help="turn-order offset of repetition 0")
    ap.add_argument("--ours-child", nargs=2, metavar=("TASK", "DTYPE"), help=argparse.SUPPRESS)
    ap.add_argument("--root", type=Path, default=HERE.parent, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ours_child:
        t, d = args.ours_child
        return _ours_child(t, d, args.steps, args.warmup, args.batch_size, args.cache, args.root)
    if not args.official:
        ap.error("--official is required (the authors' runner command)")
    from bevbert_jax import cpu  # the standard library only: no jax in this parent

    print(f"CPU: {cpu.describe()}", flush=True)

    def env_for(root: Path) -> dict:
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
        return env

    common = ["--steps", str(args.steps), "--warmup", str(args.warmup)]
    common += ["--batch-size", str(args.batch_size)]
    tasks, dtypes = args.tasks.split(","), args.dtypes.split(",")
    roots = {"ours": HERE.parent}
    if args.baseline:
        roots["base"] = args.baseline.resolve()
    res: dict[tuple[str, str, str], list[float]] = {}
    for rep in range(args.reps):
        for dtype in dtypes:
            for task in tasks:
                sides = []
                for who, root in roots.items():
                    cmd = [sys.executable, str(Path(__file__).resolve()), "--ours-child", task]
                    cmd += [dtype, "--root", str(root), "--cache", f"{args.cache}-{who}"]
                    sides.append((who, cmd + common, env_for(root)))
                theirs = shlex.split(args.official) + ["--task", task, "--dtype", dtype]
                sides.append(("theirs", theirs + common, dict(os.environ)))
                k = (rep + args.rotate) % len(sides)  # rotate who goes first
                print(f"rep {rep} {task} {dtype}", flush=True)
                for who, cmd, env in sides[k:] + sides[:k]:
                    s = _run(cmd, env, args.timeout)
                    if s is not None:
                        res.setdefault((task, dtype, who), []).append(s)

    def med(task, dtype, who):
        v = res.get((task, dtype, who))
        if not v:
            return float("nan")
        return statistics.median(v) if args.stat == "median" else min(v)

    for (task, dtype, who), v in sorted(res.items()):
        print(f"  {task:5s} {dtype:9s} {who:7s} " + " ".join(f"{x:.2f}" for x in v))
    print(
        f"\nbatch {args.batch_size}; {args.stat} over {args.reps} interleaved rounds of each "
        f"process's best of {args.steps} steps (after {args.warmup} warm-up); CPU: "
        f"{cpu.describe()}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '(unset)')}"
    )
    base = "base" in roots
    head = "| task | dtype | ours s/step |" + (" baseline s/step |" if base else "")
    head += " theirs s/step | ours / theirs |" + (" baseline / theirs |" if base else "")
    print(head + "\n|---|---|" + "---:|" * (5 if base else 3))

    def row(name, dtype, get):
        o, t = get("ours"), get("theirs")
        cells = [f"{o:.2f}"] + ([f"{get('base'):.2f}"] if base else []) + [f"{t:.2f}"]
        cells += [f"{o / t:.2f}"] + ([f"{get('base') / t:.2f}"] if base else [])
        print(f"| {name} | {dtype} | " + " | ".join(cells) + " |")

    for dtype in dtypes:
        for task in tasks:
            row(task, dtype, lambda who, task=task, dtype=dtype: med(task, dtype, who))
        if all(t in tasks for t in WEIGHTS):
            w = sum(WEIGHTS.values())
            row(
                "5:5:1 mix",
                dtype,
                lambda who, dtype=dtype, w=w: (
                    sum(WEIGHTS[t] * med(t, dtype, who) for t in WEIGHTS) / w
                ),
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
