"""Packaged experiment configs (also reachable as the repository's ``configs/`` folder)."""
