"""``bevbert-jax export``: a workdir's latest checkpoint -> params-only export folder.

::

    bevbert-jax export --workdir W --export E [--bf16] [--step N] [--overwrite]

Writes ``E/params`` (orbax, parameters only), ``E/config.json`` (the config the checkpoint was
saved with) and ``E/manifest.json`` (step, versions, parameter count, dtype); see
:mod:`bevbert_jax.checkpoint`. Fine-tuning and evaluation take ``--config.ckpt.init=E``.
"""

from __future__ import annotations

import json

from bevbert_jax.cli.common import add_no_progress
from bevbert_jax.errors import ConfigError


def add_arguments(p) -> None:
    p.add_argument("--workdir", required=True, help="training workdir (holds checkpoints/)")
    p.add_argument("--export", required=True, help="export folder to write")
    p.add_argument("--bf16", action="store_true", help="cast floating parameters to bfloat16")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier export at --export (only a folder export wrote)",
    )
    add_no_progress(p)  # accepted as every long command does; export draws no bar


def run(args) -> int:
    if args.config_overrides:
        raise ConfigError(
            "export takes no --config overrides: the export carries the config "
            "its checkpoint was saved with"
        )
    from bevbert_jax import export as export_lib  # lazy: start-up

    out = export_lib.export(
        args.workdir,
        args.export,
        dtype="bfloat16" if args.bf16 else None,
        step=args.step,
        overwrite=args.overwrite,
    )
    manifest = json.loads((out / export_lib.MANIFEST_FILE).read_text())
    print(
        f"exported step {manifest['step']} of {args.workdir}: {manifest['param_count']} params "
        f"({manifest['dtype']}) to {out}"
    )
    return 0
