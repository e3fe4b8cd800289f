"""bevbert_jax.world."""
