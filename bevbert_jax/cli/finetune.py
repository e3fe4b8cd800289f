"""``bevbert-jax finetune``: online fine-tuning of the agent (teacher + student forcing).

::

    bevbert-jax finetune --config configs/synthetic.py --workdir W2 \\
        --config.ckpt.init=W/best [--config.schedule.total_steps=300]

A config file serving both stages (``configs/synthetic.py``, ``configs/tiny.py``) is loaded with
``stage=finetune``; the real datasets have their own ``configs/*_finetune.py``. ``ckpt.init``
is a pre-training export (``W/best`` of a ``pretrain`` run, or ``bevbert-jax export``): the
parameters the fine-tuning model has are taken from it; a config that does not fit it (feature
sizes, vocabulary, map scale, ...) is refused, naming the key. ``W2`` gets ``config.json``,
``metrics.jsonl`` (``eval/val_unseen/sr``, ``.../spl``, ...), ``tensorboard/``,
``checkpoints/`` and ``best/`` (the best parameters by ``eval.best_metric``, e.g. SR + SPL on
val_unseen). Rerun with a larger ``schedule.total_steps`` to continue. See
:mod:`bevbert_jax.navigate.finetune`.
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

    parallel.initialize_distributed()
    from bevbert_jax.navigate import finetune  # lazy: start-up

    cfg = config_lib.load_config(args.config, progress_overrides(args), stage="finetune")
    workdir = writable_dir("--workdir", Path(args.workdir))
    finetune.finetune(cfg, workdir)
    return 0
