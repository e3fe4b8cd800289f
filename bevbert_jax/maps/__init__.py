"""bevbert_jax.maps."""
