"""bevbert_jax.navigate."""
