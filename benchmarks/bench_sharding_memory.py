"""Per-device train-state memory of the full pre-training model at N devices: parameters
replicated (``sharding=replicate``, the default) beside FSDP (``sharding=fsdp``).

Nothing at full size is allocated: 8 replicas of the 239M-parameter model with AdamW's two
moments (~23 GB) ran this 2-core box out of host memory before. Two measures per rule set:

- ``state``: the train state (params, AdamW ``mu`` / ``nu``, step) from ``jax.eval_shape`` of
  its init, each leaf counted at the shape of one device's shard
  (``NamedSharding.shard_shape`` of :func:`bevbert_jax.train.state.state_shardings`); the
  largest over the devices (they are all equal here).
- with ``--compile TASK``: the real jitted train step of that task
  (:func:`bevbert_jax.pretrain.step.make_train_step`, state donated) lowered on abstract inputs
  and compiled, never run; XLA's memory analysis of one device's program: ``arguments``
  (state shard + batch shard), ``temp`` (activations, gathered kernels, gradients) and their
  sum, the step's ``peak``. Slow at full size (minutes a rule set on 2 cores).

The device count is fixed when jax starts, so the script sets
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` itself (fake CPU devices; on a real
8-accelerator host the same numbers hold per accelerator).

Usage::

    python benchmarks/bench_sharding_memory.py                      # state only, 8 devices
    python benchmarks/bench_sharding_memory.py --compile mlm --batch-per-device 1
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RULE_SETS = ("replicate", "fsdp")


def _fake_devices(n: int) -> None:
    flag = f"--xla_force_host_platform_device_count={n}"
    old = " ".join(
        f
        for f in os.environ.get("XLA_FLAGS", "").split()
        if not f.startswith("--xla_force_host_platform_device_count")
    )
    os.environ["XLA_FLAGS"] = f"{old} {flag}".strip()


def state_bytes_per_device(state_shapes, shardings) -> tuple[int, int]:
    """(one device's bytes, the whole state's bytes) of a state's ShapeDtypeStructs."""
    import jax
    import numpy as np

    per, whole = 0, 0
    for x, s in zip(jax.tree.leaves(state_shapes), jax.tree.leaves(shardings), strict=True):
        item = np.dtype(x.dtype).itemsize
        per += int(np.prod(s.shard_shape(x.shape))) * item
        whole += int(np.prod(x.shape)) * item
    return per, whole


def measure(config: str, rules: str, task: str | None, batch_per_device: int, overrides) -> dict:
    import jax

    from bevbert_jax import parallel, trees
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain import step as S
    from bevbert_jax.train import state as state_lib

    cfg = config_lib.load_config(f"{config}:sharding={rules}", list(overrides))
    n = jax.device_count()
    config_lib.apply_override(cfg, "batch_size", str(batch_per_device * n))
    model = bevbert.from_config(cfg)
    mesh = parallel.make_mesh(cfg)
    shapes = state_lib.state_shapes(cfg, model)
    shardings = state_lib.state_shardings(cfg, model, mesh)
    per, whole = state_bytes_per_device(shapes, shardings)
    row = dict(
        rules=rules,
        devices=n,
        params=trees.count_params(shapes.params),
        state_per_device=per,
        state_total=whole,
    )
    if task:
        fn = S.make_train_step(cfg, model, mesh, task, shardings=shardings)
        batch = jax.eval_shape(
            lambda: bevbert.init_batch(
                cfg, int(cfg.batch_size), tasks=bevbert._batch_tasks(model.tasks)
            )
        )
        t = time.perf_counter()
        compiled = fn.lower(shapes, batch, jax.random.key(0)).compile()
        m = compiled.memory_analysis()
        row.update(
            task=task,
            args=int(m.argument_size_in_bytes),
            temp=int(m.temp_size_in_bytes),
            out=int(m.output_size_in_bytes),
            alias=int(m.alias_size_in_bytes),
            compile_s=time.perf_counter() - t,
        )
    return row


def gib(b: float) -> str:
    return f"{b / 2**30:.3f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument("--config", default=str(ROOT / "configs/r2r_pretrain.py"))
    ap.add_argument("--devices", type=int, default=8, help="fake CPU devices (default 8)")
    ap.add_argument("--rules", default=",".join(RULE_SETS), help="rule sets, comma separated")
    ap.add_argument("--compile", default="", metavar="TASK", help="also compile TASK's step")
    ap.add_argument("--batch-per-device", type=int, default=1, help="for --compile (default 1)")
    ap.add_argument(
        "--override", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    args = ap.parse_args(argv)
    _fake_devices(args.devices)
    import jax  # after XLA_FLAGS

    assert jax.device_count() == args.devices, (jax.device_count(), args.devices)
    print(f"jax {jax.__version__}, {args.devices} x {jax.devices()[0].platform}; {args.config}")
    head = "| rules | params | state / device GiB | state total GiB | share |"
    sep = "|---|---:|---:|---:|---:|"
    if args.compile:
        head += f" {args.compile} step: arguments GiB | temp GiB | peak GiB | compile s |"
        sep += "---:|---:|---:|---:|"
    print(head)
    print(sep)
    for rules in [r for r in args.rules.split(",") if r]:
        r = measure(args.config, rules, args.compile or None, args.batch_per_device, args.override)
        line = (
            f"| {r['rules']} | {r['params']:,} | {gib(r['state_per_device'])} | "
            f"{gib(r['state_total'])} | {r['state_per_device'] / r['state_total']:.3f} |"
        )
        if args.compile:
            line += (
                f" {gib(r['args'])} | {gib(r['temp'])} | {gib(r['args'] + r['temp'])} | "
                f"{r['compile_s']:.0f} |"
            )
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
