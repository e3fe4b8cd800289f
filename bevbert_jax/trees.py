"""Sizes of pytrees: the parameter count and the bytes a checkpoint or an export writes."""

from __future__ import annotations

import math
from typing import Any

import jax


def count_params(tree: Any) -> int:
    """Number of scalars in a parameter tree (arrays or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def tree_bytes(tree: Any) -> int:
    """The bytes of a pytree's arrays (what a checkpoint or an export of it writes)."""
    return int(sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(tree)))
