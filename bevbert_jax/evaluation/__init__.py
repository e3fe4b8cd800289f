"""bevbert_jax.evaluation."""
