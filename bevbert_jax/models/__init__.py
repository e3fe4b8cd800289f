"""The BEVBert model in Flax linen (see :mod:`bevbert_jax.models.bevbert`).

``from_config(config)`` builds :class:`BEVBert`; its inputs are laid out by
:mod:`bevbert_jax.batch`. Submodules: ``layers`` (attention/FFN blocks), ``text``, ``pano``,
``topo_encoder``, ``metric_encoder``, ``heads``.
"""

from bevbert_jax.models.bevbert import (
    BEVBert,
    from_config,
    init_batch,
    init_params,
    param_shapes,
)

__all__ = ["BEVBert", "from_config", "init_batch", "init_params", "param_shapes"]
