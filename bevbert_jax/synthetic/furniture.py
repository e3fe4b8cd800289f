"""Furniture for synthetic houses: what stands where, by room type.

Each room type has a furnisher that places mpcat40 objects at plausible places with a
:class:`_Placer`: against a free stretch of wall facing into the room (beds, sofas, counters,
wardrobes), beside or in front of another object (nightstands beside the bed, a coffee table in
front of the sofa, chairs around the dining table), on top of one (a lamp on the nightstand, a
monitor on the desk, a sink in the counter), in a corner (plants, floor lamps) or on a wall
(pictures, mirrors, windows on exterior walls only, a TV above its stand). Floor in front of
every door is kept free. Every door passage gets a door object (casing and an open leaf).
"""

from __future__ import annotations

import numpy as np

from bevbert_jax.synthetic.house import (
    DOOR_TOP,
    DOOR_ZONE,
    KINDS,
    WALL_T,
    Door,
    Obj,
    Room,
    wall_box,
)

# ---- furniture ---------------------------------------------------------------------------------

_SIDES = {"s": (0.0, 1.0), "n": (0.0, -1.0), "w": (1.0, 0.0), "e": (-1.0, 0.0)}  # inward normal


def _overlap(a, b, margin=0.0) -> bool:
    return (
        a[0] < b[2] + margin
        and b[0] < a[2] + margin
        and a[1] < b[3] + margin
        and b[1] < a[3] + margin
    )


class _Placer:
    """Places the objects of one room on free floor and free wall stretches."""

    def __init__(
        self, rng, house_rooms, room: Room, doors: list[Door], objects: list[Obj], ceiling: float
    ):
        self.rng, self.room, self.objects, self.ceiling = rng, room, objects, ceiling
        self.all_rooms = house_rooms
        self.inner = room.inner
        self.busy: list[tuple[float, float, float, float]] = []  # floor footprints
        self.wall_busy: list[tuple[str, float, float, float, float]] = []  # side, u0, u1, z0, z1
        self.doors = [d for d in doors if room.index in d.rooms]
        for d in self.doors:
            side = self._door_side(d)
            u = d.centre[0] if d.axis == "y" else d.centre[1]
            self.busy.append(self._rect_on_side(side, u, d.width + 0.5, DOOR_ZONE))
            self.wall_busy.append(
                (side, u - d.width / 2 - 0.15, u + d.width / 2 + 0.15, 0.0, ceiling)
            )

    def _door_side(self, d: Door) -> str:
        x0, y0, x1, y1 = self.room.rect
        c = d.centre[1] if d.axis == "y" else d.centre[0]
        if d.axis == "y":
            return "s" if abs(c - y0) < 1e-6 else "n"
        return "w" if abs(c - x0) < 1e-6 else "e"

    def _side_span(self, side):
        x0, y0, x1, y1 = self.inner
        return (x0, x1) if side in "sn" else (y0, y1)

    def _rect_on_side(self, side, u, w, d, off=0.0):
        """Footprint of width w along side, depth d from the wall (after an offset)."""
        x0, y0, x1, y1 = self.inner
        if side == "s":
            return (u - w / 2, y0 + off, u + w / 2, y0 + off + d)
        if side == "n":
            return (u - w / 2, y1 - off - d, u + w / 2, y1 - off)
        if side == "w":
            return (x0 + off, u - w / 2, x0 + off + d, u + w / 2)
        return (x1 - off - d, u - w / 2, x1 - off, u + w / 2)

    def exterior(self, side, u) -> bool:
        x0, y0, x1, y1 = self.room.rect
        nx, ny = _SIDES[side]
        p = {"s": (u, y0), "n": (u, y1), "w": (x0, u), "e": (x1, u)}[side]
        q = (p[0] - 0.3 * nx, p[1] - 0.3 * ny)
        return not any(
            r.rect[0] <= q[0] <= r.rect[2] and r.rect[1] <= q[1] <= r.rect[3]
            for r in self.all_rooms
        )

    def free(self, rect, margin=0.05) -> bool:
        x0, y0, x1, y1 = self.inner
        if rect[0] < x0 - 1e-9 or rect[1] < y0 - 1e-9 or rect[2] > x1 + 1e-9 or rect[3] > y1 + 1e-9:
            return False
        return not any(_overlap(rect, b, margin) for b in self.busy)

    def _size(self, kind):
        k = KINDS[kind]
        r = self.rng
        return (float(r.uniform(*k.w)), float(r.uniform(*k.d)), float(r.uniform(*k.h)))

    def _add(
        self, kind, rect, z0, z1, facing=(0.0, 0.0), support=-1, wall=False, block=True
    ) -> Obj:
        k = KINDS[kind]
        if kind == "column":  # floor to ceiling
            z1 = self.ceiling
        if k.cyl:
            cx, cy = (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2
            r = min(rect[2] - rect[0], rect[3] - rect[1]) / 2
            o = Obj(
                len(self.objects),
                kind,
                self.room.index,
                cyl=(cx, cy, r, z0, z1),
                facing=facing,
                support=support,
                wall=wall,
            )
        else:
            o = Obj(
                len(self.objects),
                kind,
                self.room.index,
                boxes=[(rect[0], rect[1], z0, rect[2], rect[3], z1)],
                facing=facing,
                support=support,
                wall=wall,
            )
        self.objects.append(o)
        if block and not wall and support < 0:
            self.busy.append(rect)
        return o

    def against_wall(self, kind, sides="snwe", tries=14, size=None) -> Obj | None:
        w, d, h = size or self._size(kind)
        for _ in range(tries):
            side = sides[int(self.rng.integers(len(sides)))]
            a, b = self._side_span(side)
            if b - a < w + 0.02:
                continue
            u = float(self.rng.uniform(a + w / 2, b - w / 2))
            rect = self._rect_on_side(side, u, w, d)
            if self.free(rect):
                return self._add(kind, rect, 0.0, h, facing=_SIDES[side])
        return None

    def beside(self, anchor: Obj, kind, gap=0.05) -> list[Obj]:
        """Objects of ``kind`` on both sides of ``anchor`` along its wall (nightstands)."""
        w, d, h = self._size(kind)
        fx, fy = anchor.facing
        x0, y0, x1, y1 = anchor.footprint
        out = []
        for s in (-1, 1):
            if fx == 0:  # against an s/n wall: neighbours along x
                u = (x0 - gap - w / 2) if s < 0 else (x1 + gap + w / 2)
                yb = y0 if fy > 0 else y1 - d
                rect = (u - w / 2, yb, u + w / 2, yb + d)
            else:
                u = (y0 - gap - w / 2) if s < 0 else (y1 + gap + w / 2)
                xb = x0 if fx > 0 else x1 - d
                rect = (xb, u - w / 2, xb + d, u + w / 2)
            if self.free(rect, margin=0.0):
                out.append(self._add(kind, rect, 0.0, h, facing=anchor.facing))
        return out

    def in_front(self, anchor: Obj, kind, gap, facing_back=False) -> Obj | None:
        w, d, h = self._size(kind)
        fx, fy = anchor.facing
        c = anchor.centre
        x0, y0, x1, y1 = anchor.footprint
        half = ((x1 - x0) if fx else (y1 - y0)) / 2
        cx, cy = c[0] + fx * (half + gap + d / 2), c[1] + fy * (half + gap + d / 2)
        rect = (
            (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
            if fx == 0
            else (cx - d / 2, cy - w / 2, cx + d / 2, cy + w / 2)
        )
        if not self.free(rect, margin=0.0):
            return None
        facing = (-fx, -fy) if facing_back else (0.0, 0.0)
        return self._add(kind, rect, 0.0, h, facing=facing)

    def on_top(self, anchor: Obj, kind, where="centre") -> Obj | None:
        """An object standing on ``anchor``'s top (``where="back"``: at its wall side)."""
        w, d, h = self._size(kind)
        x0, y0, x1, y1 = anchor.footprint
        z = anchor.zrange[1]
        fx, fy = anchor.facing
        ex, ey = (w, d) if fx == 0 else (d, w)
        ex, ey = min(ex, x1 - x0), min(ey, y1 - y0)
        cx = float(self.rng.uniform(x0 + ex / 2, x1 - ex / 2))
        cy = float(self.rng.uniform(y0 + ey / 2, y1 - ey / 2))
        if where == "back" and (fx or fy):
            if fx:
                cx = x0 + ex / 2 if fx > 0 else x1 - ex / 2
            else:
                cy = y0 + ey / 2 if fy > 0 else y1 - ey / 2
        rect = (cx - ex / 2, cy - ey / 2, cx + ex / 2, cy + ey / 2)
        return self._add(kind, rect, z, z + h, facing=anchor.facing, support=anchor.index)

    def centre_obj(self, kind, jitter=0.4) -> Obj | None:
        w, d, h = self._size(kind)
        x0, y0, x1, y1 = self.inner
        long_x = (x1 - x0) >= (y1 - y0)
        if not long_x:
            w, d = d, w
        for _ in range(10):
            cx = (x0 + x1) / 2 + float(self.rng.uniform(-jitter, jitter))
            cy = (y0 + y1) / 2 + float(self.rng.uniform(-jitter, jitter))
            rect = (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
            if self.free(rect, margin=0.6):
                return self._add(kind, rect, 0.0, h)
        return None

    def corner(self, kind) -> Obj | None:
        w, d, h = self._size(kind)
        x0, y0, x1, y1 = self.inner
        corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
        for k in self.rng.permutation(4):
            cx = corners[k][0] + (w / 2 + 0.05) * (1 if k % 2 == 0 else -1)
            cy = corners[k][1] + (w / 2 + 0.05) * (1 if k < 2 else -1)
            rect = (cx - w / 2, cy - w / 2, cx + w / 2, cy + w / 2)
            if self.free(rect):
                return self._add(kind, rect, 0.0, h)
        return None

    def around(self, table: Obj, n: int, kind: str = "chair") -> list[Obj]:
        """Chairs (or stools) facing a table along its long sides."""
        x0, y0, x1, y1 = table.footprint
        long_x = (x1 - x0) >= (y1 - y0)
        out = []
        per_side = max(1, n // 2)
        for s in (-1, 1):
            for k in range(per_side):
                w, d, h = self._size(kind)
                t = (k + 0.5) / per_side
                if long_x:
                    cx = x0 + t * (x1 - x0)
                    cy = (y0 - 0.1 - d / 2) if s < 0 else (y1 + 0.1 + d / 2)
                    facing = (0.0, float(-s))
                else:
                    cy = y0 + t * (y1 - y0)
                    cx = (x0 - 0.1 - d / 2) if s < 0 else (x1 + 0.1 + d / 2)
                    facing = (float(-s), 0.0)
                rect = (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
                if self.free(rect, margin=0.02):
                    out.append(self._add(kind, rect, 0.0, h, facing=facing))
        return out

    def on_wall(
        self, kind, z0, sides="snwe", exterior=False, u=None, side=None, tries=14
    ) -> Obj | None:
        """A thin object mounted on a wall between heights z0 and z0 + h."""
        w, d, h = self._size(kind)
        z1 = min(z0 + h, self.ceiling - 0.1)
        for _ in range(tries):
            sd = side or sides[int(self.rng.integers(len(sides)))]
            a, b = self._side_span(sd)
            if b - a < w + 0.2:
                continue
            uu = float(self.rng.uniform(a + w / 2 + 0.1, b - w / 2 - 0.1)) if u is None else u
            if exterior and not self.exterior(sd, uu):
                continue
            if any(
                s == sd and uu - w / 2 < u1 and u0 < uu + w / 2 and z0 < bz1 and bz0 < z1
                for s, u0, u1, bz0, bz1 in self.wall_busy
            ):
                if u is not None:
                    return None
                continue
            rect = self._rect_on_side(sd, uu, w, d)
            # tall furniture in front of the spot hides it: skip spots behind it
            blocked = any(
                _overlap(rect, o.footprint, 0.02) and o.zrange[1] > z0 and not o.wall
                for o in self.objects
                if o.room == self.room.index
            )
            if blocked:
                continue
            self.wall_busy.append((sd, uu - w / 2, uu + w / 2, z0, z1))
            return self._add(kind, rect, z0, z1, facing=_SIDES[sd], wall=True)
        return None

    def wall_side_of(self, o: Obj) -> str:
        return {v: k for k, v in _SIDES.items()}[tuple(o.facing)]


def furnish(
    rng: np.random.Generator, rooms: list[Room], doors: list[Door], ceiling: float
) -> list[Obj]:
    """Doors' leaves and casings, then each room's furniture by its type; returns objects."""
    objects: list[Obj] = []
    # doors first: every "door" passage gets a leaf and casing (one object id)
    for d in doors:
        if d.kind != "door":
            continue
        objects.append(_door_object(len(objects), d, rooms))
        d.obj = objects[-1].index
    hall = rooms[0]
    x0, y0, x1, y1 = hall.rect
    if rng.random() < 0.7:  # a closed front door at the near end of the hallway
        w = float(rng.uniform(0.9, 1.0))
        cy = (y0 + y1) / 2
        objects.append(
            Obj(
                len(objects),
                "front door",
                0,
                boxes=[
                    (x0 + WALL_T / 2, cy - w / 2, 0.0, x0 + WALL_T / 2 + 0.05, cy + w / 2, DOOR_TOP)
                ],
                facing=(1.0, 0.0),
                wall=True,
            )
        )
    for room in rooms:
        p = _Placer(rng, rooms, room, doors, objects, ceiling)
        _FURNISHERS.get(room.type, _furnish_generic)(p, rng)
        if room.type != "hallway":
            for _ in range(int(rng.integers(1, 3))):
                win = p.on_wall("window", 0.9, exterior=True)
                if win is not None and room.type in (
                    "bedroom",
                    "living room",
                    "family room",
                    "dining room",
                    "library",
                ):
                    _dress_window(p, rng, win)
        for _ in range(int(rng.integers(0, 3))):
            p.on_wall("picture", float(rng.uniform(1.3, 1.6)))
    return objects


def _door_object(index: int, d: Door, rooms: list[Room]) -> Obj:
    """Casing around the gap (proud of both wall faces) and an open leaf in the second room."""
    u = d.centre[0] if d.axis == "y" else d.centre[1]
    c = d.centre[1] if d.axis == "y" else d.centre[0]
    h, w, t = WALL_T / 2, d.width, 0.08
    top = DOOR_TOP + t
    boxes = [
        _thicken(wall_box(d.axis, c, u - w / 2 - t, u - w / 2, 0.0, top), d.axis, 0.02),
        _thicken(wall_box(d.axis, c, u + w / 2, u + w / 2 + t, 0.0, top), d.axis, 0.02),
        _thicken(wall_box(d.axis, c, u - w / 2 - t, u + w / 2 + t, DOOR_TOP, top), d.axis, 0.02),
    ]
    # the leaf: hinged at the low end of the gap, opened 90 degrees into room b
    rb = rooms[d.rooms[1]].rect
    inward = 1.0 if (rb[1] >= c - 1e-6 if d.axis == "y" else rb[0] >= c - 1e-6) else -1.0
    hinge = u - w / 2 + 0.02
    lo, hi = sorted((c + inward * h, c + inward * (h + w - 0.04)))
    if d.axis == "y":
        boxes.append((hinge, lo, 0.0, hinge + 0.04, hi, DOOR_TOP - 0.02))
        facing = (0.0, inward)
    else:
        boxes.append((lo, hinge, 0.0, hi, hinge + 0.04, DOOR_TOP - 0.02))
        facing = (inward, 0.0)
    return Obj(index, "door", d.rooms[1], boxes=boxes, facing=facing, wall=True)


def _thicken(b, axis, t):
    b = list(b)
    if axis == "y":
        b[1] -= t
        b[4] += t
    else:
        b[0] -= t
        b[3] += t
    return tuple(b)


def _dress_window(p: _Placer, rng, win: Obj) -> None:
    """Curtains beside a window or blinds over its upper half."""
    x0, y0, x1, y1 = win.footprint
    z0, z1 = win.zrange
    side = p.wall_side_of(win)
    u = (x0 + x1) / 2 if side in "sn" else (y0 + y1) / 2
    half = ((x1 - x0) if side in "sn" else (y1 - y0)) / 2
    if rng.random() < 0.6:
        for s in (-1, 1):
            w = float(rng.uniform(*KINDS["curtain"].w))
            p.on_wall("curtain", 0.15, u=u + s * (half + w / 2 + 0.02), side=side)
    else:
        rect = p._rect_on_side(side, u, 2 * half + 0.04, 0.07)
        p._add(
            "blinds",
            rect,
            z1 - float(rng.uniform(0.4, 0.6)),
            z1 + 0.02,
            facing=win.facing,
            wall=True,
        )


def _furnish_bedroom(p: _Placer, rng) -> None:
    bed = p.against_wall("bed")
    if bed is not None:
        for ns in p.beside(bed, "nightstand"):
            if rng.random() < 0.7:
                p.on_top(ns, "table lamp")
        for _ in range(int(rng.integers(1, 3))):
            p.on_top(bed, "pillow", where="back")
        if rng.random() < 0.4:
            p.on_top(bed, "clothes")
    p.against_wall("wardrobe" if rng.random() < 0.6 else "dresser")
    if rng.random() < 0.5:
        p.against_wall("dresser")
    if rng.random() < 0.5:
        p.on_wall("mirror", 1.0)
    if rng.random() < 0.4:
        p.corner("plant")
    if rng.random() < 0.3:
        p.against_wall("chair")


def _furnish_living(p: _Placer, rng) -> None:
    sofa = p.against_wall("sofa")
    if sofa is not None:
        for _ in range(int(rng.integers(1, 4))):
            p.on_top(sofa, "cushion", where="back")
        p.in_front(sofa, "coffee table", gap=0.45)
        opp = {"s": "n", "n": "s", "w": "e", "e": "w"}[p.wall_side_of(sofa)]
        stand = p.against_wall("tv stand", sides=opp)
        if stand is not None:
            c = stand.centre
            u = c[0] if opp in "sn" else c[1]
            p.on_wall("tv", stand.zrange[1] + 0.35, side=opp, u=u)
    for _ in range(int(rng.integers(1, 3))):
        p.against_wall("armchair")
    if rng.random() < 0.5:
        p.against_wall("fireplace")
    if rng.random() < 0.6:
        p.against_wall("bookshelf")
    if rng.random() < 0.7:
        p.corner("lamp")
    if rng.random() < 0.7:
        p.corner("plant")
    if p.room.area > 24 and rng.random() < 0.4:
        p.centre_obj("column", jitter=1.0)


def _furnish_kitchen(p: _Placer, rng) -> None:
    counter = p.against_wall("counter")
    if counter is not None:
        p.on_top(counter, "sink", where="back")
        side = p.wall_side_of(counter)
        c = counter.centre
        u = c[0] if side in "sn" else c[1]
        if rng.random() < 0.7:
            p.on_wall("cabinet", 1.45, side=side, u=u)
    p.against_wall("fridge")
    p.against_wall("stove")
    if p.room.area > 14:
        isl = p.centre_obj("kitchen island", jitter=0.3)
        if isl is not None:
            p.around(isl, int(rng.integers(2, 4)), kind="stool")
            c = isl.centre
            p._add(
                "chandelier",
                (c[0] - 0.3, c[1] - 0.3, c[0] + 0.3, c[1] + 0.3),
                p.ceiling - 0.45,
                p.ceiling - 0.05,
                block=False,
            )
    elif rng.random() < 0.6:
        t = p.centre_obj("table", jitter=0.3)
        if t is not None:
            p.around(t, 2)
    if rng.random() < 0.5:
        p.corner("plant")


def _furnish_dining(p: _Placer, rng) -> None:
    t = p.centre_obj("dining table", jitter=0.3)
    if t is not None:
        p.around(t, int(rng.integers(2, 4)) * 2)
        c = t.centre
        p._add(
            "chandelier",
            (c[0] - 0.3, c[1] - 0.3, c[0] + 0.3, c[1] + 0.3),
            p.ceiling - 0.45,
            p.ceiling - 0.05,
            block=False,
        )
    if rng.random() < 0.7:
        p.against_wall("cabinet")
    if rng.random() < 0.6:
        p.corner("plant")


def _furnish_bathroom(p: _Placer, rng) -> None:
    p.against_wall("toilet")
    sink = p.against_wall("sink")
    if sink is not None:
        side = p.wall_side_of(sink)
        c = sink.centre
        p.on_wall("mirror", 1.1, side=side, u=c[0] if side in "sn" else c[1])
    if rng.random() < 0.55:
        p.against_wall("bathtub")
    else:
        p.corner("shower")
    p.on_wall("towel", 0.9)
    if rng.random() < 0.4:
        p.against_wall("cabinet")


def _furnish_office(p: _Placer, rng) -> None:
    desk = p.against_wall("desk")
    if desk is not None:
        p.on_top(desk, "monitor", where="back")
        p.in_front(desk, "chair", gap=0.0, facing_back=True)
        if rng.random() < 0.5:
            p.on_top(desk, "table lamp")
    p.against_wall("bookshelf")
    if rng.random() < 0.5:
        p.on_wall("whiteboard", 1.0)
    if rng.random() < 0.5:
        p.against_wall("cabinet")
    if rng.random() < 0.5:
        p.corner("plant")


def _furnish_laundry(p: _Placer, rng) -> None:
    wm = p.against_wall("washing machine")
    if wm is not None:
        p.beside(wm, "dryer")
    p.against_wall("sink")
    p.against_wall("shelf")
    if rng.random() < 0.7:
        p.corner("basket")
    p.on_wall("towel", 0.9)


def _furnish_family(p: _Placer, rng) -> None:
    sofa = p.against_wall("sofa")
    if sofa is not None:
        p.on_top(sofa, "cushion", where="back")
        p.in_front(sofa, "coffee table", gap=0.45)
    p.against_wall("tv stand")
    p.against_wall("armchair")
    if rng.random() < 0.5:
        p.against_wall("bookshelf")
    if rng.random() < 0.5:
        p.corner("lamp")
    if rng.random() < 0.4:
        p.corner("box")


def _furnish_gym(p: _Placer, rng) -> None:
    p.against_wall("treadmill")
    p.against_wall("exercise bike")
    p.against_wall("bench")
    p.on_wall("mirror", 0.6)
    p.on_wall("towel", 0.9)
    if rng.random() < 0.5:
        p.corner("plant")


def _furnish_library(p: _Placer, rng) -> None:
    for _ in range(int(rng.integers(2, 4))):
        p.against_wall("bookshelf")
    p.against_wall("armchair")
    if rng.random() < 0.7:
        t = p.centre_obj("table", jitter=0.3)
        if t is not None:
            p.around(t, 2)
    p.corner("lamp")


def _furnish_hallway(p: _Placer, rng) -> None:
    x0, y0, x1, y1 = p.inner
    if rng.random() < 0.6:
        p.against_wall("table", sides="e" if rng.random() < 0.5 else "w")
    if rng.random() < 0.6:
        p.corner("plant")
    if rng.random() < 0.4:
        p.against_wall("bench", sides="sn")
    if rng.random() < 0.4:
        p.on_wall("mirror", 1.0)
    for _ in range(int(rng.integers(1, 3))):
        p.on_wall("picture", float(rng.uniform(1.3, 1.6)), sides="sn")


def _furnish_generic(p: _Placer, rng) -> None:
    p.against_wall("cabinet")
    p.corner("plant")


_FURNISHERS = {
    "bedroom": _furnish_bedroom,
    "living room": _furnish_living,
    "kitchen": _furnish_kitchen,
    "dining room": _furnish_dining,
    "bathroom": _furnish_bathroom,
    "office": _furnish_office,
    "laundry room": _furnish_laundry,
    "family room": _furnish_family,
    "gym": _furnish_gym,
    "library": _furnish_library,
    "hallway": _furnish_hallway,
}
