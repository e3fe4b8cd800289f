"""The 40 mpcat40 semantic classes and the MSI label convention.

Semantic maps store the mpcat40 index per grid cell (uint8): 1..40 are the 40 classes (wall,
floor, chair, ... misc), 0 is void and 41 unlabeled. MSI predicts 40 labels: class index ``k``
(1..40) is label ``k - 1``; void and unlabeled give no label
(:func:`bevbert_jax.maps.metric.semantic_labels` builds them).
"""

from __future__ import annotations

import csv
import functools
from importlib import resources

NUM_CLASSES = 40
VOID = 0
UNLABELED = 41


@functools.lru_cache(maxsize=1)
def mpcat40() -> tuple[str, ...]:
    """Names of mpcat40 indices 0..41 (from the packaged mpcat40.tsv)."""
    text = resources.files("bevbert_jax").joinpath("assets/mpcat40.tsv").read_text()
    rows = list(csv.DictReader(text.splitlines(), delimiter="\t"))
    names = [""] * len(rows)
    for r in rows:
        names[int(r["mpcat40index"])] = r["mpcat40"]
    return tuple(names)


def class_index(name: str) -> int:
    """mpcat40 index of a class name (e.g. 'chair' -> 3)."""
    try:
        return mpcat40().index(name)
    except ValueError:
        raise KeyError(f"unknown mpcat40 class {name!r}; known: {', '.join(mpcat40())}") from None
