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

from bevbert_jax.cli.common import writable_dir


def add_arguments(p) -> None:
    p.add_argument(
        "--config", required=True, help="config file[:variant], e.g. configs/synthetic.py"
    )
    p.add_argument("--workdir", required=True, help="run folder (resumed when it holds a run)")


def run(args) -> int:
    from pathlib import Path

    from bevbert_jax import parallel

    parallel.initialize_distributed()
    from bevbert_jax import config_lib
    from bevbert_jax.navigate import finetune

    cfg = config_lib.load_config(args.config, args.config_overrides, stage="finetune")
    workdir = writable_dir("--workdir", Path(args.workdir))
    finetune.finetune(cfg, workdir)
    return 0
