"""Rollout throughput: greedy episodes/s and the share of wall time spent outside jitted code.

One row per (config, walk): :func:`bevbert_jax.navigate.rollout.rollout` in ``argmax`` mode over
``--batches`` batches of ``batch_size`` episodes (val_unseen, then val_seen), after one untimed
pass over the same batches (which compiles the text encoder and every bucket of the policy step
those batches reach; a recompilation in the timed passes is reported). The fastest of
``--repeats`` passes is reported (defaults: synthetic 2 batches x 2 passes, full 1 x 1: a
full-size step takes seconds here). Compilations are cached under ``--cache``.

- ``in jit``: wall time inside :meth:`Policy.step` and :meth:`Policy.encode_text` calls, each
  timed up to ``block_until_ready`` of its outputs (includes moving the step's host inputs to
  the device); ``outside jit`` = 1 - that / the rollout's wall time: the host side (env reads,
  topo maps, experts, building the step inputs, buffers, acting). The issue's target: under
  25 % at the full config, batch 8.
- ``synthetic``: configs/synthetic.py (stage=finetune) on its default world, made under
  ``--data`` if absent (~40 s).
- ``full``: configs/r2r_finetune.py at its shipped model and map sizes (hidden 768, 9/2/4/4
  layers, N = 80 nodes, 21 x 21 map, 15 steps, view and grid features 768), batch 8, random
  parameters, on a small synthetic world with full-size features (:data:`FULL_WORLD`: 3
  houses), made under ``--data`` if absent (~20 s).
- walk ``as is``: random parameters choose the stop node early, so episodes are short;
  ``no stop``: the same with the stop score masked after each step (on the host, outside the
  timers), so episodes run to the step limit or until no ghost is left: the trained agent's
  regime (it walks ~5-7 decisions on R2R).

``--profile N`` adds, per row, the top N host-side costs of one more pass (cProfile, paused
inside the timed jitted calls, so only host time is profiled; profiling slows the host side):
by own time, and the bevbert_jax functions by cumulative time.

Usage::

    python benchmarks/bench_rollout.py                          # synthetic and full, both walks
    python benchmarks/bench_rollout.py --configs full --walks nostop --profile
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# a small synthetic world with the full config's feature sizes (3 houses, 16 episodes a split)
FULL_WORLD = (
    "data.dataset=synthetic",
    "data.make_world=True",
    "world.train_houses=1",
    "world.val_seen_houses=1",
    "world.val_unseen_houses=1",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=4",
    "world.val_paths_per_house=8",
    "world.instructions_per_path=2",
    "world.val_instructions_per_path=2",
    "world.reverie_paths_per_house=1",
    "world.reverie_val_paths_per_house=1",
)
CONFIGS = ("synthetic", "full")
WALKS = {"asis": "as is", "nostop": "no stop"}
TARGET_OUTSIDE = 0.25
# (batches a pass, timed passes) per config: a full-size step takes seconds on 2 cores
PASSES = {"synthetic": (2, 2), "full": (1, 1)}


def make_config(name: str, data: Path, overrides=()):
    """The fine-tuning config of a benchmark row, its world under ``data / name``."""
    from bevbert_jax.config import load as config_lib

    root = [f"data.root={data / name}"]
    if name == "synthetic":
        return config_lib.load_config(
            str(ROOT / "configs/synthetic.py"), [*root, *overrides], stage="finetune"
        )
    if name == "full":
        return config_lib.load_config(
            str(ROOT / "configs/r2r_finetune.py"),
            [*FULL_WORLD, *root, "batch_size=8", *overrides],
            stage="finetune",
        )
    raise SystemExit(f"unknown config {name!r}; use one of {CONFIGS}")


def setup(name: str, data: Path, overrides=(), seed: int = 0):
    """(cfg, env, episodes (val_unseen then val_seen), model, random params, policy); the
    world is made if absent."""
    from bevbert_jax import prepare
    from bevbert_jax.models import bevbert
    from bevbert_jax.navigate import agent
    from bevbert_jax.navigate.env import NavEnv

    cfg = make_config(name, data, overrides)
    prepare.ensure_world(cfg, say=lambda m: print(f"  [{name}] {m}", flush=True))
    env = NavEnv.from_config(cfg)
    eps = []
    for split in ("val_unseen", "val_seen"):
        eps += agent.load_split(cfg, split)[1]
    model = bevbert.from_config(cfg)
    params = bevbert.init_params(model, cfg, jax.random.key(seed))
    policy = agent.make_policy(cfg, model, env)
    return cfg, env, eps, model, params, policy


class Timers:
    """Wraps a policy's ``step`` and ``encode_text`` (instance attributes shadow the methods):
    wall time inside them up to ``block_until_ready``; ``no_stop`` masks the stop score of
    every step's output (on the host, outside the timer)."""

    def __init__(self, policy, no_stop: bool = False):
        from bevbert_jax.maps.topo import STOP
        from bevbert_jax.models.layers import NEG_INF

        self.policy, self.inside, self.calls = policy, 0.0, 0
        self.prof: cProfile.Profile | None = None  # paused inside the timed calls
        step, text = type(policy).step, type(policy).encode_text

        def timed_step(*a, **k):
            self._pause()
            t = time.perf_counter()
            bufs, out = jax.block_until_ready(step(policy, *a, **k))
            self.inside += time.perf_counter() - t
            self._resume()
            self.calls += 1
            if no_stop:
                out = dict(out)
                lg = np.array(out["fused_logits"])
                lg[:, STOP] = NEG_INF
                out["fused_logits"] = lg
            return bufs, out

        def timed_text(*a, **k):
            self._pause()
            t = time.perf_counter()
            out = jax.block_until_ready(text(policy, *a, **k))
            self.inside += time.perf_counter() - t
            self._resume()
            return out

        policy.step, policy.encode_text = timed_step, timed_text

    def _pause(self):
        if self.prof is not None:
            self.prof.disable()

    def _resume(self):
        if self.prof is not None:
            self.prof.enable()

    def reset(self):
        self.inside, self.calls = 0.0, 0

    def remove(self):
        del self.policy.step, self.policy.encode_text


def run_pass(policy, params, env, batches) -> tuple[float, list]:
    from bevbert_jax.navigate.rollout import rollout

    t = time.perf_counter()
    logs = []
    for b in batches:
        logs += rollout(policy, params, env, b, mode="argmax")[0]
    return time.perf_counter() - t, logs


def bench_row(setup_out, walk: str, batches: int, repeats: int, profile: int) -> dict:
    cfg, env, eps, _, params, policy = setup_out
    B = int(cfg.batch_size)
    if len(eps) < B * batches:
        raise SystemExit(f"{len(eps)} episodes for {batches} batches of {B}; use fewer batches")
    bs = [eps[i * B : (i + 1) * B] for i in range(batches)]
    timers = Timers(policy, no_stop=walk == "nostop")
    try:
        t = time.perf_counter()
        run_pass(policy, params, env, bs)  # compiles text + the buckets these batches reach
        compile_pass = time.perf_counter() - t
        traces = dict(policy.traces)
        best = None
        for _ in range(repeats):
            timers.reset()
            wall, logs = run_pass(policy, params, env, bs)
            row = dict(wall=wall, inside=timers.inside, calls=timers.calls, logs=logs)
            if best is None or wall < best["wall"]:
                best = row
        top = []
        if profile:
            timers.reset()
            prof = timers.prof = cProfile.Profile()
            prof.enable()
            wall_p, _ = run_pass(policy, params, env, bs)
            prof.disable()
            timers.prof = None
            top = host_costs(prof, wall_p - timers.inside, profile)
    finally:
        timers.remove()
    n_ep = len(best["logs"])
    decisions = sum(len(lg["decisions"]) for lg in best["logs"])
    return dict(
        batch=B,
        episodes=n_ep,
        decisions=decisions / n_ep,
        eps_per_s=n_ep / best["wall"],
        dec_per_s=decisions / best["wall"],
        ms_step=1e3 * best["inside"] / max(best["calls"], 1),
        outside=1.0 - best["inside"] / best["wall"],
        wall=best["wall"],
        compile_pass=compile_pass,
        recompiled=dict(policy.traces) != traces,
        top=top,
    )


def host_costs(prof: cProfile.Profile, host: float, n: int) -> dict[str, list[tuple]]:
    """The host side of a profiled pass (the profiler is paused inside the timed jitted calls):
    the ``n`` functions with the largest own time, and the ``n`` bevbert_jax functions with the
    largest cumulative time (the rollout itself left out), as (function, calls, own s,
    cumulative s, cumulative share of the host time ``host``)."""
    st = pstats.Stats(prof)
    rows = []
    for (file, line, fn), (_, ncalls, tt, ct, _) in st.stats.items():
        pkg = "bevbert_jax" in file and not fn.startswith("timed_") and fn != "rollout"
        name = f"{Path(file).parent.name}/{Path(file).name}:{line} {fn}"
        rows.append((name, ncalls, tt, ct, ct / max(host, 1e-9), pkg))
    own = sorted(rows, key=lambda r: -r[2])[:n]
    cum = sorted((r for r in rows if r[5]), key=lambda r: -r[3])[:n]
    return {"own time": [r[:5] for r in own], "cumulative, bevbert_jax": [r[:5] for r in cum]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument("--configs", default=",".join(CONFIGS), help="comma list of synthetic,full")
    ap.add_argument("--walks", default="asis,nostop", help="comma list of asis,nostop")
    ap.add_argument(
        "--batches",
        type=int,
        default=None,
        help="batches of batch_size episodes a pass (default: synthetic 2, full 1)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed passes, the fastest is kept (default: synthetic 2, full 1)",
    )
    ap.add_argument("--data", type=Path, default=Path("/tmp/navbench"), help="worlds go here")
    ap.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="persistent XLA compilation cache (default: DATA/jax-cache; 'none' disables)",
    )
    ap.add_argument(
        "--profile", type=int, default=0, metavar="N", help="print the top N host costs per row"
    )
    args = ap.parse_args(argv)
    cache = args.cache or args.data / "jax-cache"
    if str(cache) != "none":
        jax.config.update("jax_compilation_cache_dir", str(cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    configs = [c for c in args.configs.split(",") if c]
    walks = [w for w in args.walks.split(",") if w]
    for w in walks:
        if w not in WALKS:
            raise SystemExit(f"unknown walk {w!r}; use one of {tuple(WALKS)}")
    print(
        f"jax {jax.__version__}, {jax.devices()[0].platform}, {jax.device_count()} device(s); "
        "batches x timed passes: "
        + ", ".join(
            f"{c} {args.batches or PASSES[c][0]} x {args.repeats or PASSES[c][1]}" for c in CONFIGS
        ),
        flush=True,
    )
    rows = []
    for name in configs:
        t = time.perf_counter()
        s = setup(name, args.data)
        print(f"  [{name}] set up in {time.perf_counter() - t:.1f} s", flush=True)
        nb, nr = PASSES[name]
        nb, nr = args.batches or nb, args.repeats or nr
        for w in walks:
            r = bench_row(s, w, nb, nr, args.profile)
            r.update(config=name, walk=WALKS[w])
            rows.append(r)
            print(
                f"  [{name}/{w}] {r['eps_per_s']:.2f} episodes/s, outside jit "
                f"{100 * r['outside']:.0f}% (first pass {r['compile_pass']:.1f} s)",
                flush=True,
            )
        del s
    print()
    print(
        "| config | walk | batch | episodes | decisions/ep | episodes/s | decisions/s "
        "| ms/step in jit | outside jit | target (<25%, full) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        mark = ""
        if r["config"] == "full":
            mark = "met" if r["outside"] < TARGET_OUTSIDE else "MISSED"
        if r["recompiled"]:
            mark += " (recompiled in a timed pass)"
        print(
            f"| {r['config']} | {r['walk']} | {r['batch']} | {r['episodes']} "
            f"| {r['decisions']:.1f} | {r['eps_per_s']:.2f} | {r['dec_per_s']:.1f} "
            f"| {r['ms_step']:.1f} | {100 * r['outside']:.1f}% | {mark} |"
        )
    for r in rows:
        for order, top in (r["top"] or {}).items():
            print(f"\nTop host costs, {r['config']} / {r['walk']}, one pass (cProfile, {order}):\n")
            print("| function | calls | own s | cumulative s | cumulative / host time |")
            print("|---|---|---|---|---|")
            for name, n, tt, ct, share in top:
                print(f"| `{name}` | {n} | {tt:.3f} | {ct:.3f} | {100 * share:.1f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
