"""Instructions for synthetic expert paths: a template grammar grounded in the floor plan.

R2R-style instructions describe a path from its geometry: the turn at the start (from the start
heading and the first step), the rooms it leaves, crosses and enters (sampled along the path),
the door it takes -- counted among the doors on the same side of the walking direction ("take
the second door on your left"), or the leftmost / rightmost of a room's doors -- the doors it
passes, landmarks it passes (side from the walking direction; "behind" / "in front of" from the
object's front; "between" for objects on both sides) and where it stops (next to, in front of or
between objects, the end of the hallway, the middle of a room, the nearest of several objects).
Only objects visible from a viewpoint on the path are named. REVERIE-style instructions name the
goal room and a target object with a relation that singles it out ("on top of the nightstand",
"next to the fridge", "the second chair from the left").

The spatial and numerical tokens are the paper's (appendix "Spatial and Numerical Tokens");
:func:`has_spatial` / :func:`has_numerical` detect them the same way.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from bevbert_jax import geometry
from bevbert_jax.synthetic.house import KINDS, ROOM_TYPE_NAMES, House

SPATIAL_TOKENS = (
    "on the left",
    "on your left",
    "to the left",
    "to your left",
    "left of",
    "left side of",
    "leftmost",
    "on the right",
    "on your right",
    "to the right",
    "to your right",
    "right of",
    "right side of",
    "rightmost",
    "near",
    "nearest",
    "behind",
    "between",
    "next to",
    "end of",
    "edge of",
    "front of",
    "middle of",
    "top of",
    "bottom of",
)
NUMERICAL_TOKENS = (
    "first",
    "second",
    "third",
    "fourth",
    "fifth",
    "sixth",
    "seventh",
    "eighth",
    "one",
    "two",
    "three",
    "four",
    "five",
    "six",
    "seven",
    "eight",
    "1",
    "2",
    "3",
    "4",
    "5",
    "6",
    "7",
    "8",
)
ORDINALS = NUMERICAL_TOKENS[:8]
COUNTS = NUMERICAL_TOKENS[8:16]
_SPATIAL_RE = re.compile(r"\b(" + "|".join(re.escape(t) for t in SPATIAL_TOKENS) + r")\b")
_NUMERICAL_RE = re.compile(r"\b(" + "|".join(re.escape(t) for t in NUMERICAL_TOKENS) + r")\b")


def has_spatial(text: str) -> bool:
    """Whether ``text`` holds one of the paper's spatial tokens."""
    return _SPATIAL_RE.search(text.lower()) is not None


def has_numerical(text: str) -> bool:
    """Whether ``text`` holds one of the paper's numerical tokens."""
    return _NUMERICAL_RE.search(text.lower()) is not None


# objects worth naming as landmarks (things on a wall or on other things mostly are not)
LANDMARKS = frozenset(
    {
        "bed",
        "nightstand",
        "dresser",
        "wardrobe",
        "cabinet",
        "sofa",
        "armchair",
        "coffee table",
        "dining table",
        "desk",
        "table",
        "chair",
        "tv",
        "tv stand",
        "fireplace",
        "bookshelf",
        "shelf",
        "counter",
        "kitchen island",
        "sink",
        "stove",
        "fridge",
        "washing machine",
        "dryer",
        "stool",
        "toilet",
        "bathtub",
        "shower",
        "mirror",
        "picture",
        "window",
        "whiteboard",
        "plant",
        "lamp",
        "treadmill",
        "exercise bike",
        "bench",
        "column",
        "basket",
        "box",
        "front door",
    }
)
PLURALS = {
    "bench": "benches",
    "bookshelf": "bookshelves",
    "box": "boxes",
    "shelf": "shelves",
    "dining table": "dining tables",
    "coffee table": "coffee tables",
}
VERBS = {
    "lamp": ("turn on", "switch off"),
    "table lamp": ("turn on", "switch off"),
    "chandelier": ("turn on", "look at"),
    "window": ("open", "close", "clean"),
    "fridge": ("open", "clean"),
    "bed": ("make", "touch"),
    "pillow": ("bring me", "fluff"),
    "cushion": ("bring me", "fluff"),
    "towel": ("bring me", "fold"),
    "plant": ("water", "touch"),
    "picture": ("straighten", "look at"),
    "sink": ("clean", "wipe"),
    "toilet": ("clean",),
    "tv": ("turn off", "turn on"),
    "monitor": ("turn off", "wipe"),
    "chair": ("push in", "move"),
    "stool": ("move", "touch"),
    "mirror": ("wipe", "clean"),
    "clothes": ("fold", "bring me"),
    "basket": ("empty", "bring me"),
    "box": ("open", "bring me"),
    "curtain": ("open", "close"),
    "blinds": ("open", "close"),
    "door": ("close", "open"),
    "stove": ("clean", "turn off"),
    "washing machine": ("open", "empty"),
    "dryer": ("open", "empty"),
    "bathtub": ("clean",),
    "shower": ("clean", "turn off"),
    "whiteboard": ("wipe", "clean"),
}
GENERIC_VERBS = ("touch", "find", "clean", "wipe down", "look at")

T = {  # phrase templates; every word in them must be in the BERT vocabulary (tested)
    "around": ("turn around", "turn all the way around", "turn around and face the other way"),
    "left": ("turn left", "turn to your left", "make a left turn"),
    "right": ("turn right", "turn to your right", "make a right turn"),
    "slight_left": ("turn slightly left", "bear to the left", "veer a little to the left"),
    "slight_right": ("turn slightly right", "bear to the right", "veer a little to the right"),
    "ahead": ("walk forward", "go straight ahead", "walk straight"),
    "exit": (
        "exit the {room}",
        "walk out of the {room}",
        "leave the {room}",
        "go out of the {room}",
    ),
    "exit_door": (" through the door {where}", " using the door {where}", " by the door {where}"),
    "exit_extreme": (" through the {extreme} door", " using the {extreme} door"),
    "traverse_hall": ("walk down the {room}", "go along the {room}", "continue down the {room}"),
    "traverse_room": (
        "walk across the {room}",
        "go through the {room}",
        "continue through the {room}",
    ),
    "cross": ("cross the {room}", "walk straight across the {room}"),
    "pass_doors": ("pass {count} {doors} {side}", "walk past {count} {doors} {side}"),
    "take_door": (
        "take the {ordinal} door {side}",
        "go through the {ordinal} door {side}",
        "turn into the {ordinal} door {side}",
        "enter the {ordinal} door {side}",
    ),
    "take_front": (
        "go through the door in front of you",
        "walk through the doorway ahead",
        "continue through the door at the end of the {room}",
    ),
    "enter": (
        "enter the {room}",
        "go into the {room}",
        "walk into the {room}",
        "step into the {room}",
    ),
    "enter_side": (
        "enter the {room} {side}",
        "turn {dir} into the {room}",
        "go into the {room} {side}",
    ),
    "pass": (
        "walk past the {obj} {side}",
        "go past the {obj} {side}",
        "pass the {obj} {side}",
        "keep the {obj} {side}",
    ),
    "pass_plain": ("walk past the {obj}", "go past the {obj}", "pass by the {obj}"),
    "pass_many": ("walk past the {count} {objs} {side}", "pass the {count} {objs}"),
    "behind": ("walk behind the {obj}", "go behind the {obj}", "pass behind the {obj}"),
    "front": ("walk in front of the {obj}", "pass in front of the {obj}"),
    "between": (
        "walk between the {a} and the {b}",
        "go between the {a} and the {b}",
        "pass between the {a} and the {b}",
    ),
    "turn_at": (
        "turn {dir} at the {obj}",
        "make a {dir} at the {obj}",
        "turn {dir} when you reach the {obj}",
        "turn {dir} near the {obj}",
    ),
    "turn": ("turn {dir}", "make a {dir} turn", "go {dir}"),
    "stop_near": (
        "stop next to the {obj}",
        "wait next to the {obj}",
        "stop near the {obj}",
        "wait by the {obj}",
        "stop beside the {obj}",
    ),
    "stop_near_side": (
        "stop with the {obj} {side}",
        "wait when the {obj} is {side}",
        "stop near the {obj} {side}",
    ),
    "stop_front": (
        "stop in front of the {obj}",
        "wait in front of the {obj}",
        "stand in front of the {obj}",
    ),
    "stop_between": ("stop between the {a} and the {b}", "wait between the {a} and the {b}"),
    "stop_end": ("stop at the end of the {room}", "wait at the end of the {room}"),
    "stop_middle": ("stop in the middle of the {room}", "wait in the middle of the {room}"),
    "stop_edge": ("stop at the edge of the {room}", "wait just inside the {room}"),
    "stop_nearest": ("stop at the nearest {obj}", "wait by the nearest {obj}"),
    "stop_plain": ("stop there", "wait there", "stop in the {room}", "wait in the {room}"),
    "joiners": (", then ", " and ", ". ", ", ", ". then ", ". after that, ", ", ", ". "),
    "reverie": (
        "go to the {room} and {verb} the {obj}{rel}",
        "{verb} the {obj}{rel} in the {room}",
        "in the {room}, {verb} the {obj}{rel}",
        "find the {obj}{rel} in the {room} and {verb} it",
        "please go to the {room} and {verb} the {obj}{rel}",
    ),
    "rel_top": (" on top of the {ref}", " on the {ref}"),
    "rel_next": (" next to the {ref}", " near the {ref}", " beside the {ref}"),
    "rel_between": (" between the {a} and the {b}",),
    "rel_side": (
        " to the {dir} of the {ref}",
        " on the {dir} side of the {ref}",
        " {dir} of the {ref}",
    ),
    "rel_front": (" in front of the {ref}",),
    "rel_behind": (" behind the {ref}",),
    "rel_ordinal": (" that is {ordinal} from the {dir}",),
    "rel_extreme": (" that is {extreme}",),
}
SIDE_WORDS = {
    "left": ("on your left", "to your left", "on the left"),
    "right": ("on your right", "to your right", "on the right"),
}


def grammar_words() -> set[str]:
    """Every word the grammar can produce (templates and the lexicon), for the vocab test."""
    words: set[str] = set()
    texts: list[str] = [t for group in T.values() for t in group]
    texts += [w for v in SIDE_WORDS.values() for w in v]
    texts += list(ROOM_TYPE_NAMES) + list(KINDS) + [plural(k) for k in KINDS]
    texts += [v for vs in VERBS.values() for v in vs] + list(GENERIC_VERBS)
    texts += (
        list(ORDINALS)
        + list(COUNTS)
        + [
            "door",
            "doors",
            "doorway",
            "doorways",
            "left",
            "right",
            "leftmost",
            "rightmost",
            "in",
            "front",
            "of",
            "you",
        ]
    )
    for t in texts:
        words.update(re.findall(r"[a-z]+", re.sub(r"\{[a-z_]+\}", " ", t.lower())))
    return words


def plural(kind: str) -> str:
    """Plural of a furniture word."""
    return PLURALS.get(kind, kind + "s")


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


def _side(v_dir, v_obj) -> str:
    """'left' or 'right' of a walking direction (2-D; heading clockwise from +y)."""
    cross = v_dir[0] * v_obj[1] - v_dir[1] * v_obj[0]
    return "right" if cross < 0 else "left"


def _rect_dist(p, rects) -> np.ndarray:
    """Distance from a point [2] to rects [K, 4]."""
    dx = np.maximum(np.maximum(rects[:, 0] - p[0], p[0] - rects[:, 2]), 0.0)
    dy = np.maximum(np.maximum(rects[:, 1] - p[1], p[1] - rects[:, 3]), 0.0)
    return np.hypot(dx, dy)


class Describer:
    """Writes instructions for paths in one house.

    Args:
      house: the floor plan with viewpoints.
      visible: for each viewpoint, the ids of the objects it sees (from the renderer).
    """

    def __init__(self, house: House, visible: Sequence[set[int]]):
        self.h = house
        self.visible = visible
        self.pos = house.vp_pos[:, :2]
        objs = house.objects
        self.fp = np.array([o.footprint for o in objs], np.float64).reshape(-1, 4)
        self.centre = np.array([o.centre for o in objs], np.float64).reshape(-1, 2)
        self.obj_room = np.array([o.room for o in objs], np.int64)
        self.kind = [o.kind for o in objs]
        self.landmark = np.array([o.kind in LANDMARKS for o in objs], bool)
        self.room_doors = {
            r.index: [d for d in house.doors if r.index in d.rooms] for r in house.rooms
        }

    # ---- helpers ------------------------------------------------------------------------
    def room_name(self, r: int) -> str:
        return self.h.rooms[r].type

    def _unique_in_room(self, oid: int) -> bool:
        k, r = self.kind[oid], self.obj_room[oid]
        return (
            sum(1 for j in range(len(self.kind)) if self.kind[j] == k and self.obj_room[j] == r)
            == 1
        )

    def _seen(self, nodes: Sequence[int]) -> set[int]:
        out: set[int] = set()
        for n in nodes:
            out |= self.visible[n]
        return out

    def _room_runs(self, pts: np.ndarray) -> list[dict]:
        """Rooms the polyline passes, in order: room, entry/exit arc length and points."""
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.linspace(0.0, arc[-1], max(2, int(arc[-1] / 0.08) + 1))
        xy = np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], -1)
        rooms = self.h.room_at(xy)
        runs: list[dict] = []
        for k, r in enumerate(rooms):
            if r < 0:
                continue
            if not runs or runs[-1]["room"] != r:
                runs.append(dict(room=int(r), s0=s[k], s1=s[k], p0=xy[k], p1=xy[k]))
            runs[-1]["s1"], runs[-1]["p1"] = s[k], xy[k]
        merged: list[dict] = []
        for run in runs:  # drop slivers (the wall line itself)
            if merged and run["s1"] - run["s0"] < 0.15:
                continue
            if merged and merged[-1]["room"] == run["room"]:
                merged[-1]["s1"], merged[-1]["p1"] = run["s1"], run["p1"]
            else:
                merged.append(run)
        return merged

    def _door_between(self, a: int, b: int, near: np.ndarray):
        cands = [d for d in self.h.doors if set(d.rooms) == {a, b}]
        if not cands:
            return None
        return min(cands, key=lambda d: float(np.linalg.norm(np.array(d.centre) - near)))

    # ---- R2R -----------------------------------------------------------------------------
    def describe(self, path: Sequence[int], heading: float, rng: np.random.Generator) -> str:
        """An R2R-style instruction for a path of viewpoint indices and a start heading."""
        pts = self.pos[list(path)]
        steps = np.diff(pts, axis=0)
        node_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(steps, axis=1))])
        hs = geometry.heading_of(steps)
        clauses: list[str] = []
        rel0 = float(geometry.wrap_angle(hs[0] - heading))
        a = abs(np.degrees(rel0))
        lr = "right" if rel0 > 0 else "left"
        if a > 150:
            clauses.append(_pick(rng, T["around"]))
        elif a > 50:
            clauses.append(_pick(rng, T[lr]))
        elif a > 20 and rng.random() < 0.6:
            clauses.append(_pick(rng, T["slight_" + lr]))
        elif rng.random() < 0.4:
            clauses.append(_pick(rng, T["ahead"]))
        runs = self._room_runs(pts)
        seen = self._seen(path)
        goal_room = runs[-1]["room"]
        used: set[int] = set()
        entered = False  # the last clause already took the agent into the next room
        n_landmarks = 0
        for i, run in enumerate(runs):
            room = run["room"]
            name = self.room_name(room)
            last = i == len(runs) - 1
            nxt = runs[i + 1] if not last else None
            door = self._door_between(room, nxt["room"], nxt["p0"]) if nxt else None
            ref, d_run = walk_in_run(self.h.vp_room, path, run, pts, steps, node_s)
            max_landmarks = 2 if len(runs) <= 2 else 1
            landmark = (
                self._pass_landmark(run, pts, seen, used, goal=last, rng=rng)
                if n_landmarks < max_landmarks
                else None
            )
            n_landmarks += landmark is not None
            if i == 0 and not last:  # "walk past the bed and leave the bedroom ..."
                clauses.extend([landmark, self._exit_start(run, door, hs[0], rng)])
                entered = False
            elif 0 < i and not last:  # "walk down the hallway, past the plant, take ..."
                head, tail = self._traverse(run, door, d_run, ref, nxt["room"], rng)
                if not entered and not head:
                    head = [_pick(rng, T["enter"]).format(room=name)]
                clauses.extend([*head, landmark, *tail])
                entered = True
            else:
                if i > 0 and not entered and rng.random() < 0.6:
                    clauses.append(_pick(rng, T["enter"]).format(room=name))
                elif (
                    run["s1"] - run["s0"] > 2.5
                    and rng.random() < 0.6
                    and (not entered or self.h.rooms[room].type == "hallway")
                ):
                    clauses.append(
                        _pick(rng, T[_traverse_key(self.h.rooms[room])]).format(room=name)
                    )
                clauses.append(landmark)
            if last:
                clauses.append(
                    self._stop(
                        path, run, hs[-1], seen, used, goal_room, rng, [r["room"] for r in runs]
                    )
                )
        return _join(clauses, rng)

    def _door_words(self, door, origin, direction, rng) -> tuple[str, float]:
        rel = float(
            geometry.wrap_angle(
                geometry.heading_of(np.array(door.centre) - origin) - geometry.heading_of(direction)
            )
        )
        if abs(np.degrees(rel)) < 30:
            return "in front of you", rel
        return _pick_side(rng, "right" if rel > 0 else "left"), rel

    def _exit_start(self, run, door, h_first, rng) -> str:
        name = self.room_name(run["room"])
        text = _pick(rng, T["exit"]).format(room=name)
        if door is None:
            return text
        direction = geometry.direction(h_first)[:2]
        doors = self.room_doors[run["room"]]
        if len(doors) >= 2 and rng.random() < 0.6:
            rels = {d.index: self._door_words(d, run["p0"], direction, rng)[1] for d in doors}
            if rels[door.index] == min(rels.values()):
                return text + _pick(rng, T["exit_extreme"]).format(extreme="leftmost")
            if rels[door.index] == max(rels.values()):
                return text + _pick(rng, T["exit_extreme"]).format(extreme="rightmost")
        if rng.random() < 0.45:
            where, _ = self._door_words(door, run["p0"], direction, rng)
            text += _pick(rng, T["exit_door"]).format(where=where)
        return text

    def _traverse(self, run, door, d_run, ref, next_room, rng) -> tuple[list[str], list[str]]:
        """Crossing a room: (naming it, then the doors passed and the one taken, counted)."""
        name = self.room_name(run["room"])
        nname = self.room_name(next_room)
        head: list[str] = []
        out: list[str] = []
        length = float(run["s1"] - run["s0"])
        if length < 1.2:
            if rng.random() < 0.5:
                head.append(_pick(rng, T["cross"]).format(room=name))
            return head, [_pick(rng, T["enter"]).format(room=nname)]
        if rng.random() < 0.6 or door is None:
            head.append(_pick(rng, T[_traverse_key(self.h.rooms[run["room"]])]).format(room=name))
        if door is None:
            return head, [_pick(rng, T["enter"]).format(room=nname)]
        e = ref
        dc = np.array(door.centre)
        normal = np.array([0.0, 1.0]) if door.axis == "y" else np.array([1.0, 0.0])
        if abs(float(np.dot(normal, d_run))) > 0.7:  # the door is ahead, not to a side
            if rng.random() < 0.5:
                out.append(_pick(rng, T["take_front"]).format(room=name))
            out.append(_pick(rng, T["enter"]).format(room=nname))
            return head, out
        side = _side(d_run, dc - e)
        along_exit = float(np.dot(dc - e, d_run))
        same, other = [], []
        for d in self.room_doors[run["room"]]:
            c = np.array(d.centre)
            n = np.array([0.0, 1.0]) if d.axis == "y" else np.array([1.0, 0.0])
            along = float(np.dot(c - e, d_run))
            if abs(float(np.dot(n, d_run))) > 0.7 or along < 0.3 or along > along_exit + 0.3:
                continue
            (same if _side(d_run, c - e) == side else other).append(along)
        ordinal = sum(1 for a in same if a <= along_exit + 1e-6)
        if other and rng.random() < 0.4 and len(other) <= len(COUNTS):
            other_side = "left" if side == "right" else "right"
            n = len(other)
            out.append(
                _pick(rng, T["pass_doors"]).format(
                    count=COUNTS[n - 1] if rng.random() < 0.8 else str(n),
                    doors="door" if n == 1 else "doors",
                    side=_pick_side(rng, other_side),
                )
            )
        if 1 <= ordinal <= len(ORDINALS) and (ordinal > 1 or rng.random() < 0.6):
            out.append(
                _pick(rng, T["take_door"]).format(
                    ordinal=ORDINALS[ordinal - 1], side=_pick_side(rng, side)
                )
                + (f" into the {nname}" if rng.random() < 0.6 else "")
            )
        else:
            out.append(
                _pick(rng, T["enter_side"]).format(room=nname, side=_pick_side(rng, side), dir=side)
            )
        return head, out

    def _near_path(self, run, pts, seen, radius=1.3):
        """Landmarks of the run's room near the polyline: (id, dist, closest point, dir)."""
        ids = [
            int(o)
            for o in np.flatnonzero(self.landmark & (self.obj_room == run["room"]))
            if int(o) in seen
        ]
        if not ids:
            return []
        a, b = pts[:-1], pts[1:]  # [S, 2]
        ab = b - a
        c = self.centre[ids]  # [K, 2]
        t = np.clip(
            np.einsum("ksd,sd->ks", c[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-9),
            0.0,
            1.0,
        )  # [K, S]
        q = a[None] + t[..., None] * ab[None]  # [K, S, 2]
        fp = self.fp[ids][:, None]  # [K, 1, 4]
        dx = np.maximum(np.maximum(fp[..., 0] - q[..., 0], q[..., 0] - fp[..., 2]), 0.0)
        dy = np.maximum(np.maximum(fp[..., 1] - q[..., 1], q[..., 1] - fp[..., 3]), 0.0)
        d = np.hypot(dx, dy)  # [K, S]
        best = d.argmin(1)
        out = []
        for k, oid in enumerate(ids):
            s = best[k]
            if d[k, s] < radius:
                out.append(
                    (oid, float(d[k, s]), q[k, s], ab[s] / max(float(np.linalg.norm(ab[s])), 1e-9))
                )
        return out

    def _pass_landmark(self, run, pts, seen, used, goal, rng) -> str | None:
        """At most one landmark clause for a run (passing, behind, between, counted)."""
        if rng.random() < 0.45:
            return None
        near = [x for x in self._near_path(run, pts, seen) if x[0] not in used]
        if goal:  # leave the objects at the goal to the stop clause
            g = pts[-1]
            near = [x for x in near if float(_rect_dist(g, self.fp[x[0] : x[0] + 1])[0]) > 1.6]
        if not near:
            return None
        # several of one kind on one side: count them
        by_kind: dict[tuple[str, str], list[int]] = {}
        for oid, _, q, d in near:
            by_kind.setdefault((self.kind[oid], _side(d, self.centre[oid] - q)), []).append(oid)
        many = [(k, v) for k, v in by_kind.items() if 2 <= len(v) <= len(COUNTS)]
        if many and rng.random() < 0.6:
            (kind, side), ids = many[int(rng.integers(len(many)))]
            used.update(ids)
            return _pick(rng, T["pass_many"]).format(
                count=COUNTS[len(ids) - 1], objs=plural(kind), side=_pick_side(rng, side)
            )
        unique = [x for x in near if self._unique_in_room(x[0])]
        if not unique:
            return None
        lefts = [x for x in unique if _side(x[3], self.centre[x[0]] - x[2]) == "left"]
        rights = [x for x in unique if _side(x[3], self.centre[x[0]] - x[2]) == "right"]
        if lefts and rights and rng.random() < 0.4:
            a_, b_ = lefts[int(rng.integers(len(lefts)))], rights[int(rng.integers(len(rights)))]
            used.update((a_[0], b_[0]))
            return _pick(rng, T["between"]).format(a=self.kind[a_[0]], b=self.kind[b_[0]])
        oid, _, q, d = unique[int(rng.integers(len(unique)))]
        used.add(oid)
        o = self.h.objects[oid]
        if KINDS[o.kind].front and any(o.facing):
            f = float(np.dot(q - self.centre[oid], np.array(o.facing)))
            if f < -0.2 and not o.wall:
                return _pick(rng, T["behind"]).format(obj=o.kind)
            if f > 0.2 and rng.random() < 0.4:
                return _pick(rng, T["front"]).format(obj=o.kind)
        if rng.random() < 0.8:
            side = _side(d, self.centre[oid] - q)
            return _pick(rng, T["pass"]).format(obj=o.kind, side=_pick_side(rng, side))
        return _pick(rng, T["pass_plain"]).format(obj=o.kind)

    def _stop(self, path, run, h_last, seen, used, goal_room, rng, run_rooms) -> str:
        g = self.pos[path[-1]]
        name = self.room_name(goal_room)
        room = self.h.rooms[goal_room]
        options: list[str] = []
        cand = [
            int(o)
            for o in np.flatnonzero(self.landmark & (self.obj_room == goal_room))
            if int(o) in self.visible[path[-1]] and int(o) not in used
        ]
        dist = {o: float(_rect_dist(g, self.fp[o : o + 1])[0]) for o in cand}
        near = [o for o in cand if dist[o] < 1.4]
        fwd = geometry.direction(h_last)[:2]
        unique_near = [o for o in near if self._unique_in_room(o)]
        if unique_near:
            o = min(unique_near, key=dist.get)
            options.append(_pick(rng, T["stop_near"]).format(obj=self.kind[o]))
            rel = self.centre[o] - g
            if abs(float(np.dot(rel, fwd))) < 0.8 * np.linalg.norm(rel):
                options.append(
                    _pick(rng, T["stop_near_side"]).format(
                        obj=self.kind[o], side=_pick_side(rng, _side(fwd, rel))
                    )
                )
            ob = self.h.objects[o]
            if KINDS[ob.kind].front and any(ob.facing):
                v = g - self.centre[o]
                if float(np.dot(v, np.array(ob.facing))) > 0.6 * np.linalg.norm(v):
                    options.append(_pick(rng, T["stop_front"]).format(obj=ob.kind))
        pairs = [
            (a, b)
            for a in unique_near
            for b in unique_near
            if a < b
            and np.dot(self.centre[a] - g, self.centre[b] - g)
            < -0.5 * np.linalg.norm(self.centre[a] - g) * np.linalg.norm(self.centre[b] - g)
        ]
        if pairs:
            a, b = pairs[int(rng.integers(len(pairs)))]
            options.append(_pick(rng, T["stop_between"]).format(a=self.kind[a], b=self.kind[b]))
        # the nearest of several objects of one kind (nearest to where the agent entered)
        for o in near:
            same = [j for j in cand if self.kind[j] == self.kind[o]]
            if len(same) >= 2:
                entry = run["p0"]
                d_e = {j: float(np.linalg.norm(self.centre[j] - entry)) for j in same}
                if min(d_e, key=d_e.get) == o and dist[o] < 1.2:
                    options.append(_pick(rng, T["stop_nearest"]).format(obj=self.kind[o]))
                break
        place = stop_place(room, g)
        if place:
            options.append(_pick(rng, T[place]).format(room=name))
        if any(np.linalg.norm(np.array(d.centre) - g) < 1.2 for d in self.room_doors[goal_room]):
            if len(run_rooms) > 1:
                options.append(_pick(rng, T["stop_edge"]).format(room=name))
        if not options:
            options.append(_pick(rng, T["stop_plain"]).format(room=name))
        return options[int(rng.integers(len(options)))]

    # ---- REVERIE -------------------------------------------------------------------------
    def target_candidates(self, max_dist: float = 3.0) -> dict[int, list[int]]:
        """Objects that make REVERIE targets -> viewpoints seeing them within ``max_dist`` m."""
        out: dict[int, list[int]] = {}
        for oid, o in enumerate(self.h.objects):
            if o.kind in ("curtain", "blinds", "front door"):
                continue
            vps = [
                k
                for k in range(len(self.pos))
                if oid in self.visible[k]
                and float(_rect_dist(self.pos[k], self.fp[oid : oid + 1])[0]) <= max_dist
            ]
            if vps:
                out[oid] = vps
        return out

    def describe_goal(self, oid: int, goal_vp: int, rng: np.random.Generator) -> str:
        """A REVERIE-style instruction for target object ``oid`` seen from ``goal_vp``."""
        o = self.h.objects[oid]
        name = self.room_name(o.room)
        verb = _pick(rng, VERBS.get(o.kind, GENERIC_VERBS) + GENERIC_VERBS[:2])
        rel = self._relation(oid, goal_vp, rng)
        templates = T["reverie"]
        if " " in verb or verb == "find":  # "find the lamp ... and turn on it" reads badly
            templates = tuple(t for t in templates if " and {verb} it" not in t)
        return _pick(rng, templates).format(room=name, verb=verb, obj=o.kind, rel=rel)

    def _relation(self, oid: int, vp: int, rng) -> str:
        o = self.h.objects[oid]
        g = self.pos[vp]
        same = [
            j
            for j in range(len(self.kind))
            if self.kind[j] == o.kind and self.obj_room[j] == o.room
        ]
        options: list[str] = []
        if o.support >= 0:
            options.append(_pick(rng, T["rel_top"]).format(ref=self.kind[o.support]))
        refs = [
            j
            for j in np.flatnonzero(self.landmark & (self.obj_room == o.room))
            if j != oid
            and self.kind[j] != o.kind
            and j != o.support
            and self.h.objects[j].support != oid
        ]
        gap = {
            int(j): float(
                _rect_dist(self.centre[j], self.fp[oid : oid + 1])[0]
                + _rect_dist(self.centre[oid], self.fp[j : j + 1])[0]
            )
            / 2
            for j in refs
        }
        close = sorted((j for j in gap if gap[j] < 1.2 and self._unique_in_room(j)), key=gap.get)
        if close:
            ref = close[0]
            options.append(_pick(rng, T["rel_next"]).format(ref=self.kind[ref]))
            view = self.centre[oid] - g
            rel_h = float(
                geometry.wrap_angle(
                    geometry.heading_of(self.centre[ref] - g) - geometry.heading_of(view)
                )
            )
            if abs(np.degrees(rel_h)) > 12 and len(same) >= 1:
                # the target is left of the reference when the reference is to its right
                side = "left" if rel_h > 0 else "right"
                options.append(_pick(rng, T["rel_side"]).format(dir=side, ref=self.kind[ref]))
            r = self.h.objects[ref]
            if KINDS[r.kind].front and any(r.facing):
                v = self.centre[oid] - self.centre[ref]
                f = float(np.dot(v, np.array(r.facing)))
                if f > 0.5 * np.linalg.norm(v):
                    options.append(_pick(rng, T["rel_front"]).format(ref=r.kind))
                elif f < -0.5 * np.linalg.norm(v) and not r.wall:
                    options.append(_pick(rng, T["rel_behind"]).format(ref=r.kind))
        for a in close:
            for b in close:
                va, vb = self.centre[a] - self.centre[oid], self.centre[b] - self.centre[oid]
                if (
                    a < b
                    and self.kind[a] != self.kind[b]
                    and np.dot(va, vb) < -0.5 * (np.linalg.norm(va) * np.linalg.norm(vb))
                ):
                    options.append(
                        _pick(rng, T["rel_between"]).format(a=self.kind[a], b=self.kind[b])
                    )
        if 2 <= len(same) <= len(ORDINALS):
            view_h = geometry.heading_of(np.mean(self.centre[same], 0) - g)
            rel = [
                float(geometry.wrap_angle(geometry.heading_of(self.centre[j] - g) - view_h))
                for j in same
            ]
            order = [same[k] for k in np.argsort(rel)]  # left (negative) to right
            k = order.index(oid)
            if all(j in self.visible[vp] for j in same) and np.min(
                np.abs(np.diff(np.sort(rel)))
            ) > np.radians(8):
                if k == 0 or k == len(same) - 1:
                    options.append(
                        _pick(rng, T["rel_extreme"]).format(
                            extreme="leftmost" if k == 0 else "rightmost"
                        )
                    )
                if rng.random() < 0.5 or not options:
                    from_left = rng.random() < 0.5
                    n = k + 1 if from_left else len(same) - k
                    options.append(
                        _pick(rng, T["rel_ordinal"]).format(
                            ordinal=ORDINALS[n - 1], dir="left" if from_left else "right"
                        )
                    )
        if not options:
            return ""
        return options[int(rng.integers(len(options)))]


def walk_in_run(vp_room, path, run, pts, steps, node_s) -> tuple[np.ndarray, np.ndarray]:
    """(where the path is first seen in a room's run, the unit direction it walks there): from
    its first to its last viewpoint on the path in the room, else along the step that crosses
    it. The describer words a room's turns and sides by it; the scripted reader reads them so."""
    inside = [
        k
        for k in range(len(path))
        if vp_room[path[k]] == run["room"] and run["s0"] - 1e-6 <= node_s[k] <= run["s1"] + 1e-6
    ]
    ref = pts[inside[0]] if inside else run["p0"]
    d_run = pts[inside[-1]] - pts[inside[0]] if len(inside) >= 2 else np.zeros(2)
    if np.linalg.norm(d_run) < 0.5:
        k = min(int(np.searchsorted(node_s[1:], run["s0"])), len(steps) - 1)
        d_run = steps[k]
    return ref, d_run / max(np.linalg.norm(d_run), 1e-9)


def stop_place(room, g) -> str | None:
    """``stop_end`` where ``g`` is within 1.6 m of a hallway's end, ``stop_middle`` where it is
    in the middle fifth of another room each way, else None: the stop clauses a room's shape
    allows (the describer words them, the scripted reader reads them)."""
    x0, y0, x1, y1 = room.rect
    c = room.centre
    if room.type == "hallway":
        along_x = (x1 - x0) >= (y1 - y0)
        end = min(g[0] - x0, x1 - g[0]) if along_x else min(g[1] - y0, y1 - g[1])
        return "stop_end" if end < 1.6 else None
    if abs(g[0] - c[0]) < 0.2 * (x1 - x0) and abs(g[1] - c[1]) < 0.2 * (y1 - y0):
        return "stop_middle"
    return None


def _traverse_key(room) -> str:
    return "traverse_hall" if room.type == "hallway" else "traverse_room"


def _pick_side(rng, side: str) -> str:
    return _pick(rng, SIDE_WORDS[side])


def _join(clauses: list[str], rng) -> str:
    clauses = [c.strip() for c in clauses if c and c.strip()]
    text = ""
    for k, c in enumerate(clauses):
        if k == 0:
            text = c
        else:
            text += _pick(rng, T["joiners"]) + c
    text = re.sub(r"\s+", " ", text).strip()
    sentences = re.split(r"(?<=\.) ", text)
    text = " ".join(s[:1].upper() + s[1:] for s in sentences)
    return text + "."
