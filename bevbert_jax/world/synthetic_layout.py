"""Procedural floor plans for the synthetic world: rooms, doors, walls and furniture.

A house is a hallway with typed rooms on both sides (and sometimes one across its far end),
joined by doors or wide openings, rotated by a multiple of 90 degrees. Rooms are axis-aligned
rectangles; walls are 10 cm thick boxes on the room boundaries with gaps at the doors and
lintels above them. Furniture comes from the mpcat40 classes, placed by room type at plausible
places (a bed against a wall with nightstands beside it, chairs around the dining table, a
mirror above the bathroom sink...). Everything is a box or a vertical cylinder with a height
range, which is all the renderer (:mod:`bevbert_jax.world.synthetic_render`) needs.

Furniture is placed by :mod:`bevbert_jax.world.synthetic_furniture`, viewpoints and the
navigation graph by :mod:`bevbert_jax.world.synthetic_graph`.
All randomness comes from the ``numpy.random.Generator`` passed in, so a house is a pure
function of its seed and the config.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bevbert_jax.world import classes

WALL_T = 0.1  # wall thickness (m)
DOOR_TOP = 2.05  # top of a door gap (m)
DOOR_ZONE = 1.1  # free floor kept in front of every door (m)

# Matterport region types used here: (name in instructions, Matterport region code).
ROOM_TYPES: dict[str, str] = {
    "hallway": "h", "living room": "l", "kitchen": "k", "bedroom": "b", "bathroom": "a",
    "dining room": "d", "office": "o", "laundry room": "j", "family room": "f", "gym": "w",
    "library": "i",
}
ROOM_TYPE_NAMES = tuple(ROOM_TYPES)


@dataclass(frozen=True)
class Kind:
    """A furniture kind: its words, mpcat40 class and size ranges (metres)."""

    words: str  # as written in instructions ("coffee table")
    cls: str  # mpcat40 class name
    w: tuple[float, float]  # size along the wall it stands against (or x for free objects)
    d: tuple[float, float]  # depth away from the wall
    h: tuple[float, float]  # height of the top (above its base)
    cyl: bool = False  # a vertical cylinder of diameter w
    front: bool = False  # has a meaningful front ("in front of", "behind")


KINDS: dict[str, Kind] = {k.words: k for k in [
    Kind("bed", "bed", (1.4, 1.8), (1.95, 2.1), (0.5, 0.6), front=True),
    Kind("nightstand", "chest_of_drawers", (0.45, 0.55), (0.4, 0.45), (0.55, 0.65)),
    Kind("dresser", "chest_of_drawers", (1.0, 1.4), (0.45, 0.55), (0.8, 1.0), front=True),
    Kind("wardrobe", "cabinet", (1.0, 1.6), (0.55, 0.65), (1.9, 2.1), front=True),
    Kind("cabinet", "cabinet", (0.6, 1.2), (0.4, 0.5), (0.8, 1.0), front=True),
    Kind("sofa", "sofa", (1.8, 2.4), (0.85, 0.95), (0.8, 0.9), front=True),
    Kind("armchair", "chair", (0.8, 0.9), (0.8, 0.9), (0.8, 0.95), front=True),
    Kind("coffee table", "table", (0.9, 1.2), (0.5, 0.7), (0.4, 0.48)),
    Kind("dining table", "table", (1.4, 1.9), (0.85, 1.0), (0.73, 0.77)),
    Kind("desk", "table", (1.2, 1.6), (0.6, 0.75), (0.72, 0.76), front=True),
    Kind("table", "table", (0.7, 1.0), (0.5, 0.7), (0.7, 0.8)),
    Kind("chair", "chair", (0.42, 0.48), (0.42, 0.48), (0.85, 0.95), front=True),
    Kind("tv", "tv_monitor", (1.0, 1.4), (0.06, 0.06), (0.6, 0.8)),
    Kind("monitor", "tv_monitor", (0.5, 0.6), (0.12, 0.12), (0.35, 0.4)),
    Kind("tv stand", "furniture", (1.2, 1.6), (0.4, 0.45), (0.5, 0.6)),
    Kind("fireplace", "fireplace", (1.2, 1.6), (0.45, 0.55), (1.0, 1.2), front=True),
    Kind("bookshelf", "shelving", (0.8, 1.2), (0.3, 0.38), (1.8, 2.0), front=True),
    Kind("shelf", "shelving", (0.8, 1.0), (0.3, 0.35), (1.2, 1.5), front=True),
    Kind("counter", "counter", (2.0, 3.2), (0.6, 0.62), (0.88, 0.92), front=True),
    Kind("kitchen island", "counter", (1.4, 1.9), (0.8, 1.0), (0.88, 0.92)),
    Kind("sink", "sink", (0.55, 0.65), (0.45, 0.5), (0.82, 0.88), front=True),
    Kind("stove", "appliances", (0.6, 0.62), (0.6, 0.62), (0.88, 0.92), front=True),
    Kind("fridge", "appliances", (0.75, 0.85), (0.65, 0.72), (1.75, 1.9), front=True),
    Kind("washing machine", "appliances", (0.6, 0.62), (0.6, 0.62), (0.85, 0.9), front=True),
    Kind("dryer", "appliances", (0.6, 0.62), (0.6, 0.62), (0.85, 0.9), front=True),
    Kind("stool", "stool", (0.36, 0.42), (0.36, 0.42), (0.62, 0.7), cyl=True),
    Kind("toilet", "toilet", (0.38, 0.42), (0.62, 0.7), (0.72, 0.8), front=True),
    Kind("bathtub", "bathtub", (1.5, 1.7), (0.72, 0.8), (0.52, 0.58)),
    Kind("shower", "shower", (0.85, 0.95), (0.85, 0.95), (2.0, 2.1)),
    Kind("towel", "towel", (0.4, 0.6), (0.05, 0.05), (0.5, 0.6)),
    Kind("mirror", "mirror", (0.6, 1.0), (0.03, 0.03), (0.7, 0.9)),
    Kind("picture", "picture", (0.5, 1.0), (0.03, 0.03), (0.4, 0.7)),
    Kind("window", "window", (0.9, 1.6), (0.05, 0.05), (1.1, 1.2)),
    Kind("curtain", "curtain", (0.3, 0.4), (0.08, 0.08), (2.1, 2.2)),
    Kind("blinds", "blinds", (0.9, 1.6), (0.06, 0.06), (0.5, 0.6)),
    Kind("whiteboard", "board_panel", (1.2, 1.8), (0.03, 0.03), (0.8, 0.9)),
    Kind("plant", "plant", (0.35, 0.55), (0.35, 0.55), (0.8, 1.4), cyl=True),
    Kind("lamp", "lighting", (0.3, 0.4), (0.3, 0.4), (1.5, 1.7), cyl=True),
    Kind("table lamp", "lighting", (0.22, 0.28), (0.22, 0.28), (0.4, 0.5), cyl=True),
    Kind("chandelier", "lighting", (0.5, 0.7), (0.5, 0.7), (0.35, 0.45), cyl=True),
    Kind("cushion", "cushion", (0.4, 0.5), (0.15, 0.2), (0.35, 0.4)),
    Kind("pillow", "cushion", (0.5, 0.6), (0.3, 0.35), (0.12, 0.15)),
    Kind("clothes", "clothes", (0.4, 0.6), (0.3, 0.5), (0.08, 0.12)),
    Kind("box", "objects", (0.35, 0.55), (0.3, 0.45), (0.3, 0.45)),
    Kind("basket", "objects", (0.4, 0.5), (0.4, 0.5), (0.4, 0.5), cyl=True),
    Kind("treadmill", "gym_equipment", (0.75, 0.85), (1.7, 1.9), (1.2, 1.4), front=True),
    Kind("exercise bike", "gym_equipment", (0.5, 0.6), (1.0, 1.2), (1.1, 1.3), front=True),
    Kind("bench", "seating", (1.1, 1.4), (0.38, 0.45), (0.43, 0.48)),
    Kind("column", "column", (0.3, 0.4), (0.3, 0.4), (0.0, 0.0), cyl=True),
    Kind("door", "door", (0.9, 1.0), (0.04, 0.04), (DOOR_TOP, DOOR_TOP)),
    Kind("front door", "door", (0.9, 1.0), (0.05, 0.05), (DOOR_TOP, DOOR_TOP)),
]}
KIND_NAMES = tuple(KINDS)
STRUCTURE = ("wall", "floor", "ceiling")  # kinds without an object id


@dataclass
class Room:
    index: int
    type: str
    rect: tuple[float, float, float, float]  # x0, y0, x1, y1 on the wall centre lines

    @property
    def inner(self) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = self.rect
        h = WALL_T / 2
        return (x0 + h, y0 + h, x1 - h, y1 - h)

    @property
    def centre(self) -> np.ndarray:
        x0, y0, x1, y1 = self.rect
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)


@dataclass
class Door:
    """A passage between two rooms on a wall line.

    ``axis`` is the coordinate the wall line fixes: ``"y"`` for a wall along x at ``y = c``.
    """

    index: int
    rooms: tuple[int, int]
    axis: str
    centre: tuple[float, float]
    width: float
    kind: str  # "door" (a door leaf and casing) or "opening" (a wide archway)
    obj: int = -1  # object id of its leaf/casing, -1 for openings


@dataclass
class Obj:
    """A piece of furniture (or a door) made of boxes or one cylinder."""

    index: int
    kind: str
    room: int
    boxes: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    cyl: tuple[float, float, float, float, float] | None = None  # cx, cy, r, z0, z1
    facing: tuple[float, float] = (0.0, 0.0)  # unit front direction, (0, 0) if none
    support: int = -1  # the object it stands on
    wall: bool = False  # mounted on a wall (does not block the floor)

    @property
    def cls(self) -> int:
        return classes.class_index(KINDS[self.kind].cls)

    @property
    def footprint(self) -> tuple[float, float, float, float]:
        if self.cyl is not None:
            cx, cy, r = self.cyl[:3]
            return (cx - r, cy - r, cx + r, cy + r)
        b = np.array(self.boxes)
        return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 3].max()),
                float(b[:, 4].max()))

    @property
    def zrange(self) -> tuple[float, float]:
        if self.cyl is not None:
            return self.cyl[3], self.cyl[4]
        b = np.array(self.boxes)
        return float(b[:, 2].min()), float(b[:, 5].max())

    @property
    def centre(self) -> np.ndarray:
        x0, y0, x1, y1 = self.footprint
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


@dataclass
class House:
    """One synthetic house: geometry, furniture, viewpoints and navigation graph."""

    scan: str
    ceiling: float
    camera_height: float
    rooms: list[Room]
    doors: list[Door]
    walls: np.ndarray  # [W, 6] boxes x0 y0 z0 x1 y1 z1 (walls and lintels)
    objects: list[Obj]
    vp_ids: list[str] = field(default_factory=list)
    vp_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [N, 3]
    vp_room: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N]
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # [E, 2]

    def room_at(self, xy) -> np.ndarray:
        """Index of the room containing each point [..., 2] (-1 outside every room)."""
        p = np.asarray(xy, dtype=np.float64)
        r = np.array([rm.rect for rm in self.rooms])  # [R, 4]
        inside = ((p[..., None, 0] >= r[:, 0]) & (p[..., None, 0] <= r[:, 2])
                  & (p[..., None, 1] >= r[:, 1]) & (p[..., None, 1] <= r[:, 3]))
        return np.where(inside.any(-1), inside.argmax(-1), -1)

    def to_dict(self) -> dict:
        """The floor plan as JSON-able python values."""
        return dict(
            scan=self.scan, ceiling=self.ceiling, camera_height=self.camera_height,
            rooms=[dict(index=r.index, type=r.type, code=ROOM_TYPES[r.type],
                        rect=[round(v, 4) for v in r.rect]) for r in self.rooms],
            doors=[dict(index=d.index, rooms=list(d.rooms), axis=d.axis,
                        centre=[round(v, 4) for v in d.centre], width=round(d.width, 4),
                        kind=d.kind, obj=d.obj) for d in self.doors],
            walls=[[round(float(v), 4) for v in b] for b in self.walls],
            objects=[dict(id=o.index, kind=o.kind, name=o.kind.replace(" ", "#"),
                          mpcat40=KINDS[o.kind].cls, mpcat40_index=o.cls, room=o.room,
                          boxes=[[round(v, 4) for v in b] for b in o.boxes],
                          cyl=None if o.cyl is None else [round(v, 4) for v in o.cyl],
                          facing=list(o.facing), support=o.support, wall=o.wall)
                     for o in self.objects],
            viewpoints=[dict(id=v, position=[round(float(c), 4) for c in p], room=int(r))
                        for v, p, r in zip(self.vp_ids, self.vp_pos, self.vp_room)],
            edges=[[int(a), int(b)] for a, b in self.edges])

    @classmethod
    def from_dict(cls, d: dict) -> House:
        """Inverse of :meth:`to_dict`."""
        rooms = [Room(r["index"], r["type"], tuple(r["rect"])) for r in d["rooms"]]
        doors = [Door(x["index"], tuple(x["rooms"]), x["axis"], tuple(x["centre"]), x["width"],
                      x["kind"], x["obj"]) for x in d["doors"]]
        objs = [Obj(o["id"], o["kind"], o["room"], [tuple(b) for b in o["boxes"]],
                    None if o["cyl"] is None else tuple(o["cyl"]), tuple(o["facing"]),
                    o["support"], o["wall"]) for o in d["objects"]]
        vps = d.get("viewpoints", [])
        return cls(scan=d["scan"], ceiling=d["ceiling"], camera_height=d["camera_height"],
                   rooms=rooms, doors=doors, walls=np.array(d["walls"], np.float64).reshape(-1, 6),
                   objects=objs, vp_ids=[v["id"] for v in vps],
                   vp_pos=np.array([v["position"] for v in vps], np.float64).reshape(-1, 3),
                   vp_room=np.array([v["room"] for v in vps], np.int64),
                   edges=np.array(d.get("edges", []), np.int64).reshape(-1, 2))


# ---- rooms and doors ---------------------------------------------------------------------------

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
                lo_, hi_ = ((max(ra[1], rb[1]), 0.0) if side == "s"
                            else (hall, min(ra[3], rb[3])))
                add_door(a, b, "x", ra[2], lo_, hi_, "door", float(rng.uniform(0.9, 1.0)))
    if end:
        last_s = rooms[n_s]
        last_n = rooms[n_s + n_n] if n_n else None
        y0 = float(rng.uniform(0.4, 1.0)) * last_s.rect[1]
        y1 = hall + (float(rng.uniform(0.4, 1.0)) * (last_n.rect[3] - hall) if last_n else 0.0)
        depth = float(rng.uniform(max(lo, 3.5), max(hi, 3.5) + 1.0))
        er = Room(len(rooms), "", (length, y0, length + depth, y1))
        rooms.append(er)
        doors.append(Door(len(doors), (0, er.index), "x", (length, hall / 2), hall - 0.3,
                          "opening"))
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
    extras = ["bedroom", "dining room", "office", "bathroom", "laundry room", "family room",
              "gym", "library", "bedroom"]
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
        for axis, c, a, b in (("y", y0, x0, x1), ("y", y1, x0, x1), ("x", x0, y0, y1),
                              ("x", x1, y0, y1)):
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


def wall_box(axis: str, c: float, a: float, b: float, z0: float, z1: float) -> tuple:
    """Box of a wall on the line ``axis = c`` from ``a`` to ``b`` along it, z0..z1 high."""
    h = WALL_T / 2
    if axis == "y":
        return (a, c - h, z0, b, c + h, z1)
    return (c - h, a, z0, c + h, b, z1)


# ---- the whole floor plan ----------------------------------------------------------------------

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
    from bevbert_jax.world.synthetic_furniture import furnish  # furniture needs these classes

    objects = furnish(rng, rooms, doors, ceiling)
    house = House(scan=scan, ceiling=ceiling, camera_height=float(rng.uniform(1.45, 1.6)),
                  rooms=rooms, doors=doors, walls=walls, objects=objects)
    offset = rng.uniform(-20.0, 20.0, 2)
    _rotate(house, int(rng.integers(4)), offset)
    return house
