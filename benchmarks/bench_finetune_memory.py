"""Peak memory of one fine-tuning iteration against episode length: the replayed, rematerialised
episode loss (ours) beside whole-episode autograd.

One row per (episode length T, remat): ``jax.jit(jax.value_and_grad(Policy.episode_loss))``
lowered and compiled (never run) on abstract inputs of ``E = 2 x batch`` episodes (teacher +
student forcing, as one :func:`bevbert_jax.navigate.finetune.finetune` iteration replays), at
configs/r2r_finetune.py's model and map sizes (hidden 768, 9/2/4/4 layers, L = 80 words,
N = 80 nodes, 21 x 21 map, view features 512, grid features 768), with ``maps.max_steps =
agent.max_steps = T``. Memory is XLA's compiled memory analysis:

- ``temp``: the live intermediates (activations kept for the backward pass, workspaces);
- ``arguments``: params + the recorded episode inputs (``recorded`` alone: what the rollout
  hands over, [E, T, ...]; the params are the same for every T);
- ``peak`` = temp + arguments (outputs: the gradient, the size of the params, are reported
  apart; XLA may alias them with temp).

``remat=True`` is ours (:meth:`Policy.episode_loss`: the panorama encoding and every scan step
rematerialised, so the backward pass keeps the recorded inputs and one step's activations);
``remat=False`` keeps every step's activations (whole-episode autograd, as the reference's
PyTorch loss does). The issue's target: ours at T = 15 costs at most 2x T = 1. The loss
replays the labelled rows packed by chunks (``pack=True``, the default); ``--pack false``
measures the step-by-step replay of every episode at every step instead.

Usage (compiling is slow at these sizes: ~1 min a row on 2 cores)::

    python benchmarks/bench_finetune_memory.py
    python benchmarks/bench_finetune_memory.py --steps 1,15 --remat true --batch-size 4
    python benchmarks/bench_finetune_memory.py --steps 1,15 --remat true --pack false
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TARGET = 2.0


def make_config(steps: int, batch_size: int, overrides=()):
    from bevbert_jax.config import load as config_lib

    return config_lib.load_config(
        str(ROOT / "configs/r2r_finetune.py"),
        [f"agent.max_steps={steps}", f"batch_size={batch_size}", *overrides],
        stage="finetune",
    )


def abstract_episodes(policy, n: int) -> dict[str, jax.ShapeDtypeStruct]:
    """The :meth:`Policy.episode_loss` input of ``n`` recorded episodes, as shapes (what
    :meth:`Recording.episodes` gives: every :func:`policy.step_spec` field [E, T, ...])."""
    s = policy.sizes
    T, L = s["T"], s["L"]
    sds = jax.ShapeDtypeStruct
    out = {k: sds((n, T) + shape, np.dtype(dt)) for k, (shape, dt) in policy.spec.items()}
    out.update(
        txt_ids=sds((n, L), np.int32),
        txt_mask=sds((n, L), np.bool_),
        target=sds((n, T), np.int32),
        og_target=sds((n, T), np.int32),
        weight=sds((n,), np.float32),
    )
    return out


def nbytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def measure(
    steps: int, remat: bool, batch_size: int, grid_dtype: str, overrides=(), pack: bool = True
) -> dict:
    """Compiled memory of the loss + gradient at episode length ``steps``."""
    from bevbert_jax.models import bevbert
    from bevbert_jax.navigate.policy import Policy

    cfg = make_config(steps, batch_size, overrides)
    model = bevbert.from_config(cfg)
    policy = Policy(cfg, model, np.dtype(grid_dtype))
    params = jax.eval_shape(lambda k: bevbert.init_params(model, cfg, k), jax.random.key(0))
    eps = abstract_episodes(policy, 2 * batch_size)

    def loss(params, episodes, rng):
        out, aux = policy.episode_loss(params, episodes, rng, remat=remat, pack=pack)
        return out, aux["steps"]

    fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    t = time.perf_counter()
    lowered = fn.lower(params, eps, jax.random.key(0))
    compiled = lowered.compile()
    secs = time.perf_counter() - t
    m = compiled.memory_analysis()
    return dict(
        T=steps,
        remat=remat,
        E=2 * batch_size,
        temp=int(m.temp_size_in_bytes),
        args=int(m.argument_size_in_bytes),
        out=int(m.output_size_in_bytes),
        alias=int(m.alias_size_in_bytes),
        params=nbytes(params),
        recorded=nbytes(eps),
        secs=secs,
    )


def gib(b: float) -> str:
    return f"{b / 2**30:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument("--steps", default="1,5,15", help="episode lengths T (comma list)")
    ap.add_argument("--remat", default="true,false", help="comma list of true (ours),false")
    ap.add_argument("--batch-size", type=int, default=8, help="episodes a rollout (E = 2x)")
    ap.add_argument(
        "--pack",
        default="true",
        choices=("true", "false"),
        help="replay the labelled rows packed (true, ours) or every step of every episode",
    )
    ap.add_argument(
        "--grid-dtype", default="float16", help="the store's grid-feature dtype (buffers keep it)"
    )
    ap.add_argument(
        "--override", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    args = ap.parse_args(argv)
    steps = [int(s) for s in args.steps.split(",") if s]
    remats = [{"true": True, "false": False}[r.strip().lower()] for r in args.remat.split(",")]
    pack = args.pack == "true"
    print(
        f"jax {jax.__version__}, {jax.devices()[0].platform}; configs/r2r_finetune.py sizes, "
        f"E = {2 * args.batch_size} episodes (teacher + student of batch {args.batch_size}), "
        f"{'packed' if pack else 'step-by-step'} replay",
        flush=True,
    )
    rows = []
    for remat in remats:
        for t in steps:
            r = measure(t, remat, args.batch_size, args.grid_dtype, args.override, pack)
            rows.append(r)
            print(
                f"  T={t:2d} remat={remat!s:5}: temp {gib(r['temp'])} GiB, args "
                f"{gib(r['args'])} GiB (compiled in {r['secs']:.0f} s)",
                flush=True,
            )
    print()
    print(
        "| T (steps) | loss | E | temp GiB | arguments GiB | of which recorded GiB "
        "| peak (temp + args) GiB | output GiB | vs T=1 (peak) | vs T=1 (temp) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    base = {r["remat"]: r for r in rows if r["T"] == min(steps)}
    for r in rows:
        b = base[r["remat"]]
        peak, bpeak = r["temp"] + r["args"], b["temp"] + b["args"]
        name = "ours (remat)" if r["remat"] else "whole-episode autograd"
        print(
            f"| {r['T']} | {name} | {r['E']} | {gib(r['temp'])} | {gib(r['args'])} "
            f"| {gib(r['recorded'])} | {gib(peak)} | {gib(r['out'])} | {peak / bpeak:.2f}x "
            f"| {r['temp'] / max(b['temp'], 1):.2f}x |"
        )
    lo, hi = min(steps), max(steps)
    print()
    for remat in remats:
        a = next(r for r in rows if r["remat"] == remat and r["T"] == lo)
        z = next(r for r in rows if r["remat"] == remat and r["T"] == hi)
        ratio = (z["temp"] + z["args"]) / (a["temp"] + a["args"])
        name = "ours (remat)" if remat else "whole-episode autograd"
        verdict = ""
        if remat:
            verdict = f" (target <= {TARGET:.0f}x: {'met' if ratio <= TARGET else 'MISSED'})"
        print(f"- {name}: peak at T={hi} / T={lo} = {ratio:.2f}x{verdict}")
    if True in remats and False in remats:
        for t in steps:
            a = next(r for r in rows if r["remat"] and r["T"] == t)
            z = next(r for r in rows if not r["remat"] and r["T"] == t)
            print(
                f"- T={t}: whole-episode autograd / ours = "
                f"{(z['temp'] + z['args']) / (a['temp'] + a['args']):.2f}x peak, "
                f"{z['temp'] / max(a['temp'], 1):.2f}x temp"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
