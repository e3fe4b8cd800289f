"""The ``bevbert-jax`` subcommands, one module each, named after the command (``show-map`` ->
``show_map.py``). Each exposes ``add_arguments(parser)`` and ``run(args) -> int`` and imports its
heavy dependencies inside ``run``; :mod:`bevbert_jax.main` maps command names to these modules.
"""
