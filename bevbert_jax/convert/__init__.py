"""bevbert_jax.convert."""
