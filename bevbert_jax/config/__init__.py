"""The config machinery, one package: :mod:`~bevbert_jax.config.defaults` (every key and its
default, one block per consumer), :mod:`~bevbert_jax.config.overlays` (what the experiment files
in ``configs/`` compose: overlays and the ``file.py:word=value`` variant grammar),
:mod:`~bevbert_jax.config.load` (loading, overrides, JSON), :mod:`~bevbert_jax.config.checks`
(every check of a config) and :mod:`~bevbert_jax.config.names` (tasks, map variants and the other
enumerated values). The experiment files themselves are ``bevbert_jax/configs/``.
"""
