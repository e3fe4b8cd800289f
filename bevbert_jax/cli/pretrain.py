"""``bevbert-jax pretrain``: pre-train with MLM, HSAP and MSI (+ MRC, OG) in a workdir.

::

    bevbert-jax pretrain --config configs/synthetic.py --workdir W \\
        [--config.schedule.total_steps=300]

Makes the synthetic world and its maps first when they are absent, then trains (or resumes the
run in ``W``: rerun with a larger ``schedule.total_steps`` to continue). ``W`` gets
``config.json``, ``metrics.jsonl``, ``tensorboard/``, ``checkpoints/`` and ``best/`` (the best
parameters by ``eval.best_metric``, an export). See :mod:`bevbert_jax.pretrain.train`.

Multi-host: every process runs this same command; :func:`bevbert_jax.parallel.
initialize_distributed` starts ``jax.distributed`` first when the environment asks for it
(``BEVBERT_COORDINATOR=host:port`` + ``BEVBERT_NUM_PROCESSES`` + ``BEVBERT_PROCESS_ID``, or
SLURM with more than one task, or ``BEVBERT_DISTRIBUTED=1``; a TPU pod slice needs nothing).
All processes must see the same ``--workdir`` and data (a shared filesystem); process 0 writes
the logs, the config and the exports. Examples: ``launch/``.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_config, add_no_progress, progress_overrides, writable_dir
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument("--workdir", required=True, help="run folder (resumed when it holds a run)")
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax import parallel  # lazy: start-up

    parallel.initialize_distributed()  # before anything touches a device
    from bevbert_jax.pretrain import train  # lazy: start-up

    cfg = config_lib.load_config(args.config, progress_overrides(args), stage="pretrain")
    workdir = writable_dir("--workdir", Path(args.workdir))
    train.train(cfg, workdir)
    return 0
