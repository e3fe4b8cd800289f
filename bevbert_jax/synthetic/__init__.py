"""The built-in synthetic world: procedurally generated houses in the real datasets' formats.

Modules: :mod:`.house` (the house as data), :mod:`.layout` and :mod:`.furniture` (floor plans),
:mod:`.graph` (viewpoints and the navigation graph), :mod:`.render` (ray-cast depth, semantics
and seeded features), :mod:`.language` (grounded instructions), :mod:`.generate`
(``make_world``: the whole world on disk) and :mod:`.plot` (floor-plan pictures).
"""

from bevbert_jax.synthetic.generate import (
    FORMAT,
    SPLITS,
    build_house,
    check_world,
    load_floorplan,
    make_world,
    nav_graph,
    observation_fields,
    process_house,
    scan_id,
)

__all__ = [
    "FORMAT",
    "SPLITS",
    "build_house",
    "check_world",
    "load_floorplan",
    "make_world",
    "nav_graph",
    "observation_fields",
    "process_house",
    "scan_id",
]
