"""What every layer shares and that is no op: the compute-dtype alias and BERT's initialiser."""

from __future__ import annotations

from typing import Any

import flax.linen as nn

Dtype = Any


def dense_init(stddev: float = 0.02):
    """BERT's initialiser: truncated-free normal with the given std (biases zero)."""
    return nn.initializers.normal(stddev)
