"""Scoring: VLN metrics (metrics), submission files (submission), the scorer (evaluate) and the
``bevbert-jax evaluate`` command (cli)."""
