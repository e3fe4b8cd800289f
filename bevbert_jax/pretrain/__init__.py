"""bevbert_jax.pretrain."""
