"""bevbert_jax.models."""
