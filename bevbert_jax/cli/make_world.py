"""``bevbert-jax make-world``: generate the synthetic world (:mod:`bevbert_jax.synthetic`).

Example: ``bevbert-jax make-world --config configs/synthetic.py --world workdirs/world``; the
world group is overridden like any config field (``--config.world.train_houses=100``).
"""

from __future__ import annotations

from bevbert_jax.cli.common import (
    add_config,
    add_no_progress,
    positive_int,
    writable_dir,
)
from bevbert_jax.config import load as config_lib
from bevbert_jax.synthetic.generate import default_workers


def add_arguments(p) -> None:
    add_config(p, "config file[:variant] with a world group")
    p.add_argument("--world", default=None, help="world folder to create (default: data.root)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=default_workers(),
        help="processes rendering houses in parallel (default: up to 2)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing world (only a folder make-world wrote: one "
        "with world.json and nothing else)",
    )
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax import synthetic  # lazy: start-up

    cfg = config_lib.load_config(args.config, args.config_overrides)
    out = writable_dir("--world", args.world or cfg.data.root)
    synthetic.make_world(
        cfg, out, workers=args.workers, overwrite=args.overwrite, progress=not args.no_progress
    )
    return 0
