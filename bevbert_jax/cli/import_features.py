"""``bevbert-jax import-features``: the authors' feature files into our observation store.

::

    bevbert-jax import-features --config configs/r2r_pretrain.py --config.data.root=D
        [--observations DIR] [--shard-size 1024] [--no-progress]

Reads the four files of the authors' layout under ``D`` (views, grid patches, depth,
semantics; :func:`bevbert_jax.world.layout.feature_files`) and writes memory-mapped,
checksummed shards to ``DIR`` (default ``D/observations``, where every stage looks). An
interrupted run continues where it stopped; build-maps, pretrain and finetune run it themselves
when the store is absent.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_config, add_no_progress, positive_int, writable_dir
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument(
        "--observations",
        default=None,
        help="the store folder to write (default: data.observations or {data.root}/observations)",
    )
    p.add_argument("--shard-size", type=positive_int, default=1024, help="viewpoints per shard")
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax import prepare  # lazy: start-up
    from bevbert_jax.world import layout  # lazy: start-up

    cfg = config_lib.load_config(args.config, args.config_overrides)
    out = Path(args.observations) if args.observations else layout.observations(cfg).candidates[0]
    writable_dir("--observations", out)
    prepare.import_features(
        cfg, out, shard_size=args.shard_size, progress=not args.no_progress, say=print
    )
    return 0
