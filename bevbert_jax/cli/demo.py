"""``bevbert-jax demo``: world, maps, pre-training, fine-tuning and evaluation of a small BEVBert
on the built-in synthetic world, ending with a results table and a picture.

::

    bevbert-jax demo [--workdir workdirs/demo] [--config synthetic] [--quick] [--no-progress]
        [--config.demo.seeds=3] [--config.KEY=VALUE ...] [--config.finetune.KEY=VALUE ...]

A ``--config.KEY=VALUE`` reaches both stages (``tasks.*`` pre-training only); prefixed with
``pretrain.`` or ``finetune.``, one stage alone (``--config.finetune.optim.lr=1e-5``).

Everything is written under ``--workdir``; rerunning continues an interrupted demo. See
:mod:`bevbert_jax.demo`.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_config, add_no_progress, progress_overrides, writable_dir


def add_arguments(p) -> None:
    add_config(p, "config file serving both stages")
    p.add_argument(
        "--workdir", default="workdirs/demo", help="where everything goes (default workdirs/demo)"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny budgets (a smoke run of every stage, numbers meaningless)",
    )
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax import demo  # lazy: start-up

    workdir = writable_dir("--workdir", Path(args.workdir))
    demo.run(args.config, progress_overrides(args), workdir, quick=args.quick)
    return 0
