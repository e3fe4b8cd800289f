"""The ``bevbert-jax`` subcommands, one module each, named after the command (``show-map`` ->
``show_map.py``). Each exposes ``add_arguments(parser)`` and ``run(args) -> int`` and imports its
heavy dependencies (jax, the stages, matplotlib) inside ``run``, marked ``# lazy: start-up``, so
that ``bevbert-jax --help`` stays cheap; :mod:`bevbert_jax.main` maps command names to these
modules. The flag convention every command follows, and its helpers: :mod:`bevbert_jax.cli.common`
(and docs/cli.md).
"""
