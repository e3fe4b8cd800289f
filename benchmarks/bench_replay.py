"""The fine-tuning replay: one iteration's loss + gradient, packed rows against step by step.

One row per replay: ``jax.jit(jax.value_and_grad(Policy.episode_loss))`` on the episodes of one
fine-tuning iteration of configs/synthetic.py (stage=finetune) on its default world: a teacher
and a sampled (``agent.student``) rollout of ``batch_size`` train episodes each, recorded and
concatenated as :func:`bevbert_jax.navigate.finetune.finetune` hands them to its train step.

- ``packed`` (ours, ``pack=True``): the labelled (episode, step) rows, labelled first, by
  chunks of E rows, a chunk without one skipped; the panoramas likewise.
- ``step by step`` (``pack=False``): every episode at every step, T scan steps of E rows.

Both run the same ``--batches`` recorded iterations (the random or ``--init`` parameters walk
them), after one untimed call each (compilation); the rows alternate ``--repeats`` times and the
fastest pass of each is reported, so both see the same machine. ``labelled`` is the share of the
E x T rows with a label, ``chunks`` the mean number of chunks run of T; ``first call`` is
the untimed first call (compilation included). The losses of the two
are printed side by side (they differ only by rounding).

Usage::

    python benchmarks/bench_replay.py
    python benchmarks/bench_replay.py --init workdirs/demo/pretrain/best --batches 4
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def record(cfg, policy, params, env, eps, batches: int, seed: int) -> list[dict]:
    """``batches`` iterations' teacher + student episodes, as the train step gets them."""
    from bevbert_jax.navigate import finetune
    from bevbert_jax.navigate.rollout import rollout

    b = int(cfg.batch_size)
    out = []
    for i in range(batches):
        batch = [eps[j] for j in finetune.batch_indices(int(cfg.seed), i, b, len(eps))]
        rng = [np.random.default_rng([seed, 11, i, k]) for k in range(b)]
        kw = dict(record=True, batch_size=b)
        _, teacher = rollout(policy, params, env, batch, mode="teacher", **kw)
        _, student = rollout(policy, params, env, batch, mode=str(cfg.agent.student), rng=rng, **kw)
        parts = [teacher.episodes(float(cfg.agent.teacher_weight)), student.episodes(1.0)]
        out.append({k: jnp.concatenate([jnp.asarray(p[k]) for p in parts]) for k in parts[0]})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument("--data", type=Path, default=Path("/tmp/bevbert-bench-data"))
    ap.add_argument("--init", default="", help="a pre-training export (default: random params)")
    ap.add_argument("--batches", type=int, default=3, help="recorded iterations timed a pass")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import bench_rollout

    from bevbert_jax.navigate import agent
    from bevbert_jax.navigate.policy import IGNORE, pack_rows
    from bevbert_jax.train import start

    cfg, env, _, model, params, policy = bench_rollout.setup("synthetic", args.data)
    if args.init:
        params, _, _ = start.params_from_export(
            Path(args.init), cfg, jax.eval_shape(lambda: params)
        )
    _, train_eps = agent.load_split(cfg, "train")
    recorded = record(cfg, policy, params, env, train_eps, args.batches, args.seed)
    e, t = recorded[0]["target"].shape
    lab = np.mean([float(np.mean(np.asarray(r["target"]) != IGNORE)) for r in recorded])
    chunks = np.mean(
        [
            float(np.sum(np.asarray(pack_rows(jnp.asarray(r["target"]) != IGNORE)["active"])))
            for r in recorded
        ]
    )
    print(
        f"jax {jax.__version__}, {jax.devices()[0].platform}; configs/synthetic.py, "
        f"{'export ' + args.init if args.init else 'random params'}; E = {e} episodes, T = {t}; "
        f"labelled {lab:.0%} of the rows, {chunks:.1f} of {t} chunks run (packed)",
        flush=True,
    )

    def make(pack):
        def f(p, episodes, rng):
            loss, aux = policy.episode_loss(p, episodes, rng, pack=pack)
            return loss, aux["steps"]

        return jax.jit(jax.value_and_grad(f, has_aux=True))

    fns = {"packed": make(True), "step by step": make(False)}
    compile_s, best, losses = {}, {k: float("inf") for k in fns}, {k: [] for k in fns}
    key = jax.random.key(args.seed)
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, recorded[0], key))
        compile_s[name] = time.perf_counter() - t0
    for _ in range(args.repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out = [fn(params, r, key) for r in recorded]
            jax.block_until_ready(out)
            best[name] = min(best[name], (time.perf_counter() - t0) / len(recorded))
            losses[name] = [float(o[0][0]) for o in out]
    print()
    print("| replay | s / iteration | speed-up over step by step | first call s | losses |")
    print("|---|---:|---:|---:|---|")
    ref = best["step by step"]
    for name in fns:
        ls = ", ".join(f"{v:.6g}" for v in losses[name])
        print(
            f"| {name} | {best[name]:.3f} | {ref / best[name]:.2f}x "
            f"| {compile_s[name]:.1f} | {ls} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
