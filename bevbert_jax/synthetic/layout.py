"""Procedural floor plans for the synthetic world: rooms, doors, walls, then furniture.

Rooms are laid out along a hallway, typed, walled and rotated by a multiple of 90 degrees;
furniture comes from the mpcat40 classes, placed by room type at plausible places
(:mod:`~bevbert_jax.synthetic.furniture`); viewpoints and the navigation graph are made by
:mod:`~bevbert_jax.synthetic.graph`. All randomness comes from the
``numpy.random.Generator`` passed in, so a house is a pure function of its seed and the config.
"""

from __future__ import annotations

import numpy as np

from bevbert_jax.synthetic.furniture import furnish
from bevbert_jax.synthetic.house import (
    DOOR_TOP,
    WALL_T,
    Door,
    House,
    Room,
    wall_box,
)


def _partition(rng, n: int, lo: float, hi: float, total: float | None) -> np.ndarray:
    w = rng.uniform(lo, hi, n)
    if total is not None:
        w = w * (total / w.sum())
    return w


def _rooms_and_doors(rng, wc) -> tuple[list[Room], list[Door]]:
    """Hallway along +x from 0 to L, rooms south (y < 0) and north (y > hall width)."""
    n = int(rng.integers(wc.rooms_min, wc.rooms_max + 1))
    end = n >= 4 and rng.random() < 0.5
    n_side = n - int(end)
    n_s = (n_side + 1) // 2
    n_n = n_side - n_s
    lo, hi = wc.room_min_size, wc.room_max_size
    ws = _partition(rng, n_s, lo, hi, None)
    if ws.sum() > wc.house_max_length:  # the validator guarantees n_s * lo fits
        ws = lo + (ws - lo) * (wc.house_max_length - n_s * lo) / max(ws.sum() - n_s * lo, 1e-9)
    length = float(ws.sum())
    wn = _partition(rng, n_n, lo, hi, length) if n_n else np.zeros(0)
    hall = float(rng.uniform(1.5, 2.2))
    rooms = [Room(0, "hallway", (0.0, 0.0, length, hall))]
    side_of: list[tuple[str, int]] = []
    x = 0.0
    for i, w in enumerate(ws):
        depth = float(rng.uniform(max(lo, 3.0), max(hi, 3.0)))
        rooms.append(Room(len(rooms), "", (x, -depth, x + float(w), 0.0)))
        side_of.append(("s", i))
        x += float(w)
    x = 0.0
    for i, w in enumerate(wn):
        depth = float(rng.uniform(max(lo, 3.0), max(hi, 3.0)))
        rooms.append(Room(len(rooms), "", (x, hall, x + float(w), hall + depth)))
        side_of.append(("n", i))
        x += float(w)
    doors: list[Door] = []

    def add_door(a, b, axis, c, lo_, hi_, kind, width):
        width = min(width, hi_ - lo_ - 0.7)
        if width < 0.8:
            return
        a_, b_ = lo_ + 0.35 + width / 2, hi_ - 0.35 - width / 2
        u = float(rng.uniform(a_, max(a_, b_)))
        centre = (u, c) if axis == "y" else (c, u)
        doors.append(Door(len(doors), (a, b), axis, centre, width, kind))

    open_types = rng.random(len(rooms)) < 0.35
    for r in rooms[1:]:
        x0, y0, x1, y1 = r.rect
        wall_y = y1 if y1 <= 0 else y0
        kind = "opening" if open_types[r.index] else "door"
        width = float(rng.uniform(1.4, 2.2)) if kind == "opening" else float(rng.uniform(0.9, 1.05))
        add_door(0, r.index, "y", wall_y, x0, x1, kind, width)
    # a few doors between neighbours on the same side (en-suite bathroom, kitchen-dining)
    for side in ("s", "n"):
        idx = [k + 1 for k, (s, _) in enumerate(side_of) if s == side]
        for a, b in zip(idx[:-1], idx[1:]):
            if rng.random() < 0.25:
                ra, rb = rooms[a].rect, rooms[b].rect
                lo_, hi_ = (max(ra[1], rb[1]), 0.0) if side == "s" else (hall, min(ra[3], rb[3]))
                add_door(a, b, "x", ra[2], lo_, hi_, "door", float(rng.uniform(0.9, 1.0)))
    if end:
        last_s = rooms[n_s]
        last_n = rooms[n_s + n_n] if n_n else None
        y0 = float(rng.uniform(0.4, 1.0)) * last_s.rect[1]
        y1 = hall + (float(rng.uniform(0.4, 1.0)) * (last_n.rect[3] - hall) if last_n else 0.0)
        depth = float(rng.uniform(max(lo, 3.5), max(hi, 3.5) + 1.0))
        er = Room(len(rooms), "", (length, y0, length + depth, y1))
        rooms.append(er)
        doors.append(
            Door(len(doors), (0, er.index), "x", (length, hall / 2), hall - 0.3, "opening")
        )
    return rooms, doors


def _assign_types(rng, rooms: list[Room], has_end: bool) -> None:
    others = rooms[1:]
    order = sorted(others, key=lambda r: -r.area)
    if has_end:
        living = rooms[-1]
        order = [r for r in order if r is not living]
    else:
        living = order.pop(0)
    living.type = "living room"
    if not order:
        return
    order[0].type = "kitchen"
    rest = order[1:]
    if rest:
        rest[-1].type = "bathroom"
        rest = rest[:-1]
    extras = [
        "bedroom",
        "dining room",
        "office",
        "bathroom",
        "laundry room",
        "family room",
        "gym",
        "library",
        "bedroom",
    ]
    for k, r in enumerate(rest):
        if k == 0:
            r.type = "bedroom"
        else:
            r.type = extras[int(rng.integers(len(extras)))]


# ---- walls -------------------------------------------------------------------------------------


def _union(intervals: list[tuple[float, float]]) -> list[list[float]]:
    out: list[list[float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1] + 1e-6:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def _subtract(segs: list[list[float]], gaps: list[tuple[float, float]]) -> list[list[float]]:
    for g0, g1 in gaps:
        nxt = []
        for a, b in segs:
            if g1 <= a or g0 >= b:
                nxt.append([a, b])
                continue
            if g0 > a:
                nxt.append([a, g0])
            if g1 < b:
                nxt.append([g1, b])
        segs = nxt
    return [s for s in segs if s[1] - s[0] > 1e-3]


def build_walls(rooms: list[Room], doors: list[Door], ceiling: float) -> np.ndarray:
    """Wall boxes on every room boundary with door gaps cut out and lintels above them."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for r in rooms:
        x0, y0, x1, y1 = r.rect
        for axis, c, a, b in (
            ("y", y0, x0, x1),
            ("y", y1, x0, x1),
            ("x", x0, y0, y1),
            ("x", x1, y0, y1),
        ):
            lines.setdefault((axis, round(c, 6)), []).append((a, b))
    h = WALL_T / 2
    boxes = []
    for (axis, c), iv in lines.items():
        segs = [[a - h, b + h] for a, b in _union(iv)]
        gaps = []
        for d in doors:
            dc = d.centre[1] if d.axis == "y" else d.centre[0]
            if d.axis == axis and abs(dc - c) < 1e-6:
                u = d.centre[0] if axis == "y" else d.centre[1]
                gaps.append((u - d.width / 2, u + d.width / 2))
                top = DOOR_TOP if d.kind == "door" else min(2.3, ceiling - 0.1)
                lin = (u - d.width / 2, u + d.width / 2)
                boxes.append(wall_box(axis, c, lin[0], lin[1], top, ceiling))
        for a, b in _subtract(segs, gaps):
            boxes.append(wall_box(axis, c, a, b, 0.0, ceiling))
    return np.array(boxes, np.float64).reshape(-1, 6)


def _rotate(house: House, k: int, offset: np.ndarray) -> None:
    """Rotates everything by k * 90 degrees about the origin, then shifts by ``offset``."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]

    def pt(x, y):
        return (c * x - s * y + offset[0], s * x + c * y + offset[1])

    def rect(r):
        (ax, ay), (bx, by) = pt(r[0], r[1]), pt(r[2], r[3])
        return (min(ax, bx), min(ay, by), max(ax, bx), max(ay, by))

    def box(b):
        r = rect((b[0], b[1], b[3], b[4]))
        return (r[0], r[1], b[2], r[2], r[3], b[5])

    for r in house.rooms:
        r.rect = rect(r.rect)
    swap = k % 2 == 1
    for d in house.doors:
        d.centre = pt(*d.centre)
        if swap:
            d.axis = "x" if d.axis == "y" else "y"
    house.walls = np.array([box(b) for b in house.walls], np.float64).reshape(-1, 6)
    for o in house.objects:
        o.boxes = [box(b) for b in o.boxes]
        if o.cyl is not None:
            x, y = pt(o.cyl[0], o.cyl[1])
            o.cyl = (x, y, *o.cyl[2:])
        fx, fy = o.facing
        o.facing = (float(c * fx - s * fy), float(s * fx + c * fy))


def generate_floorplan(rng: np.random.Generator, wc, scan: str) -> House:
    """Rooms, doors, walls and furniture of one house (no viewpoints yet).

    Args:
      rng: the house's random generator.
      wc: the ``world`` config group (rooms_min, rooms_max, room_min_size, room_max_size,
        house_max_length).
      scan: the house's scan id.
    """
    ceiling = float(rng.uniform(2.5, 3.0))
    rooms, doors = _rooms_and_doors(rng, wc)
    has_end = any(d.rooms == (0, len(rooms) - 1) and d.axis == "x" for d in doors)
    _assign_types(rng, rooms, has_end)
    walls = build_walls(rooms, doors, ceiling)
    objects = furnish(rng, rooms, doors, ceiling)
    house = House(
        scan=scan,
        ceiling=ceiling,
        camera_height=float(rng.uniform(1.45, 1.6)),
        rooms=rooms,
        doors=doors,
        walls=walls,
        objects=objects,
    )
    offset = rng.uniform(-20.0, 20.0, 2)
    _rotate(house, int(rng.integers(4)), offset)
    return house
