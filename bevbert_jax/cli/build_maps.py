"""``bevbert-jax build-maps``: precompute every training sample's maps into sharded arrays.

::

    bevbert-jax build-maps --config configs/synthetic.py [--maps DIR] [--split train ...]
        [--shard-size 512] [--overwrite] [--no-progress] [--config.maps.kappa=2]

Each split goes to ``DIR/{split}`` (default ``DIR`` = ``data.maps_dir`` or ``{root}/maps``;
splits default to ``data.train_splits`` + ``data.val_splits``). Rerunning after an
interruption continues where it stopped (see :mod:`bevbert_jax.maps.build`).
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import (
    add_config,
    add_no_progress,
    positive_int,
    writable_dir,
)
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument(
        "--maps",
        default=None,
        help="maps folder (one subfolder per split; default: data.maps_dir or {data.root}/maps)",
    )
    p.add_argument(
        "--split",
        action="append",
        default=None,
        help="split to build (repeatable; default: data.train_splits + val_splits)",
    )
    p.add_argument("--shard-size", type=positive_int, default=None, help="records per shard (512)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace maps built with another config instead of refusing",
    )
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax import prepare  # lazy: start-up
    from bevbert_jax.maps import build  # lazy: start-up
    from bevbert_jax.world.layout import check_data_root, data_paths  # lazy: start-up

    cfg = config_lib.load_config(args.config, args.config_overrides)
    d = cfg.data
    if not (d.annotations and d.connectivity_dir and d.observations):  # some come from the root
        check_data_root(d.root)
    out = writable_dir("--maps", Path(args.maps) if args.maps else data_paths(cfg)["maps"])
    splits = args.split or list(cfg.data.train_splits) + list(cfg.data.val_splits)
    prepare.ensure_observations(cfg, progress=not args.no_progress, say=print)
    size = args.shard_size or build.DEFAULT_SHARD_SIZE
    for split in splits:
        m = build.build_maps(
            cfg,
            out / split,
            split=split,
            shard_size=size,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            log=print,
        )
        mb = m.get("total_bytes", 0) / 2**20
        print(
            f"{split}: {m['num_samples']} samples, {m['num_records']} records of "
            f"{m['num_paths']} paths in {m['num_shards']} shards, {mb:.1f} MiB -> "
            f"{out / split}"
        )
        d = m.get("data_sizes")
        if d:
            print(
                f"{split}: longest path {d['longest_path']} viewpoints (maps.max_steps="
                f"{cfg.maps.max_steps}), most nodes {d['most_nodes']} incl. stop (maps.max_nodes="
                f"{cfg.maps.max_nodes}), most candidates {d['most_cands']} (maps.max_cands="
                f"{cfg.maps.max_cands})"
            )
    return 0
