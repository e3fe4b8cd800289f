"""``bevbert-jax config``: print (and optionally write) the resolved config as JSON."""

from __future__ import annotations

import json

from bevbert_jax.cli.common import add_config, writable_dir
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument("--workdir", default=None, help="also write config.json into this folder")


def run(args) -> int:
    cfg = config_lib.load_config(args.config, args.config_overrides)
    if args.workdir:
        writable_dir("--workdir", args.workdir)
    print(json.dumps(config_lib.to_json_dict(cfg), indent=2, sort_keys=True))
    if args.workdir:
        path = config_lib.write_config(cfg, args.workdir)
        print(f"wrote {path}")
    return 0
