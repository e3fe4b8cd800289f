"""bevbert-jax: BEVBert (hybrid topo-metric maps for vision-and-language navigation) in JAX."""

__version__ = "0.1.0"
