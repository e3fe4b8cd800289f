"""A scripted reader of the synthetic world's R2R instructions: a text-using baseline.

The synthetic world writes its instructions from a template grammar
(:mod:`bevbert_jax.synthetic.language`) grounded in the floor plan, and draws its paths
uniformly among the shortest paths of ``world.path_min_edges..path_max_edges`` edges. An agent
that knows the graph and that prior but not the text can at best stop where most of a start's
possible goals lie (:func:`bevbert_jax.navigate.baselines.best_blind_stop`). This reader adds
the text, and nothing of the episode but its scan, start viewpoint and start heading:

1. :func:`parse` splits the instruction into the grammar's clauses (every instantiation of the
   templates of ``language.T`` with the house-independent words: room names, object kinds,
   sides, ordinals, counts) by a least-cost segmentation; words outside the grammar are
   skipped at a cost, and a text cut short (the model's 48 word pieces) ends in a clause
   matched as a prefix, whose cut-off fields are left open.
2. For every goal the prior allows from the start (:func:`~bevbert_jax.navigate.baselines.
   prior_goals`), the shortest path to it is described as the grammar would see it: the rooms
   it passes in order (``Describer._room_runs``), the opening turn from the start heading, the
   door it leaves the first room by, the doors it takes and passes in each room it crosses
   (counted per side, "the second door on your left"), the landmarks it passes (side, behind,
   in front, between, counted) and what the goal's stop clause could say (the nearest object
   that is the only one of its kind in the goal room, sides, between, the nearest of several,
   the end / middle / edge of the room).
3. Each parsed clause is placed on the path's rooms in order (a clause about a later room
   never precedes one about an earlier room) at the least number of contradictions; a few
   whole-text rules add theirs (a turn of over 50 degrees is always said, a path that leaves
   its first room always says so, at most two landmarks on a path of one or two rooms, one
   on longer ones, every room between the first and the last is named).
4. The goals with the fewest contradictions survive, each weighted by how likely the grammar
   is to write the text's free choices for it (:func:`path_odds`: the stop clause among the
   options its goal offers, the opening turn, landmarks left unnamed), and the reader stops
   at the node within 3 m (graph distance, the success radius) of the most survivors' weight,
   as the blind bound does with all the prior's goals alike.

It reads the world's floor plans (rooms, doors, objects, viewpoints) and, where present,
REVERIE's ``BBoxes.json`` (which objects each viewpoint sees: the grammar names only visible
ones); the goal and path of an episode never enter (:meth:`Reader.trajectory` reads its scan,
start, heading and text only). ``benchmarks/scripted_reader.py`` scores it against the blind
bound, on the whole text and on the text cut to ``model.max_text_len`` word pieces.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from bevbert_jax import geometry
from bevbert_jax.evaluation.metrics import ERROR_MARGIN
from bevbert_jax.navigate.baselines import prior_goals
from bevbert_jax.navigate.env import Episode, Trajectory
from bevbert_jax.synthetic import language
from bevbert_jax.synthetic.generate import load_floorplan
from bevbert_jax.synthetic.house import KIND_NAMES, KINDS, ROOM_TYPE_NAMES
from bevbert_jax.world.scenes import NavGraph

TURNS = ("around", "left", "right", "slight_left", "slight_right", "ahead")
LANDMARK_KEYS = ("pass", "pass_plain", "pass_many", "behind", "front", "between")
STOP_KEYS = (
    "stop_near",
    "stop_near_side",
    "stop_front",
    "stop_between",
    "stop_end",
    "stop_middle",
    "stop_edge",
    "stop_nearest",
    "stop_plain",
)
MOVE_KEYS = ("exit", "traverse_hall", "traverse_room", "cross", "enter", "enter_side")
DOOR_KEYS = ("take_door", "take_front", "pass_doors")
FILLERS = frozenset({",", ".", "then", "and", "after", "that"})  # the joiners' words
UNKNOWN_COST = 100.0  # a word outside the grammar (a clause costs 1: fewer, longer clauses win)
MAX_WORDS = 16  # the longest clause of the grammar has 13 words
TURN_TOL = 1.0  # degrees: the episode's heading is rounded to 4 decimals


# ---- the grammar's clauses ---------------------------------------------------------------------
def words_of(text: str) -> list[str]:
    """Lower-case words of ``text``, commas and full stops as words of their own."""
    return re.sub(r"([.,;:!?])", r" \1 ", text.lower()).split()


Fields = tuple[tuple[str, object], ...]  # sorted (name, value) pairs of a parse


@dataclass(frozen=True)
class Clause:
    """One clause of an instruction: its word span and what it may mean.

    ``parses`` holds the alternatives ``(template key, fields)``: one for a whole clause of the
    grammar, several for the prefix a cut text ends in (fields it cut off are left out).
    """

    start: int
    stop: int
    parses: tuple[tuple[str, Fields], ...]
    partial: bool = False

    @property
    def keys(self) -> set[str]:
        return {k for k, _ in self.parses}

    def only(self, keys: Sequence[str]) -> bool:
        """Whether every alternative is one of ``keys``."""
        return all(k in keys for k, _ in self.parses)


def _slot_values() -> dict[str, list[tuple[str, str, object]]]:
    """Placeholder -> (text, field name, field value): the words a template slot takes."""
    sides = [(w, "side", s) for s, ws in language.SIDE_WORDS.items() for w in ws]
    counts = [(w, "count", k + 1) for k, w in enumerate(language.COUNTS)]
    counts += [(str(k + 1), "count", k + 1) for k in range(len(language.COUNTS))]
    return {
        "room": [(r, "room", r) for r in ROOM_TYPE_NAMES],
        "obj": [(k, "obj", k) for k in KIND_NAMES],
        "objs": [(language.plural(k), "obj", k) for k in KIND_NAMES],
        "a": [(k, "a", k) for k in KIND_NAMES],
        "b": [(k, "b", k) for k in KIND_NAMES],
        "side": sides,
        "where": [("in front of you", "where", "front")] + [(w, "where", s) for w, _, s in sides],
        "dir": [("left", "side", "left"), ("right", "side", "right")],
        "ordinal": [(w, "ordinal", k + 1) for k, w in enumerate(language.ORDINALS)],
        "count": counts,
        "doors": [("door", "", None), ("doors", "", None)],
        "extreme": [("leftmost", "extreme", "leftmost"), ("rightmost", "extreme", "rightmost")],
    }


def _instances(template: str, slots) -> list[tuple[tuple[str, ...], list]]:
    """Every filling of ``template``: (words, [(field, value, first word, end word)])."""
    parts = re.split(r"(\{[a-z_]+\})", template)
    options = []
    for p in parts:
        if p.startswith("{"):
            options.append(slots[p[1:-1]])
        elif p:
            options.append([(p, "", None)])
    out = []
    for combo in itertools.product(*options):
        words: list[str] = []
        spans = []
        for text, name, value in combo:
            w = words_of(text)
            if name:
                spans.append((name, value, len(words), len(words) + len(w)))
            words += w
        out.append((tuple(words), spans))
    return out


# R2R clause templates as the describer joins them: "exit the X" may carry how it leaves,
# "take the second door on your left" where it leads
_COMPOUND = {
    "exit": [""] + list(language.T["exit_door"]) + list(language.T["exit_extreme"]),
    "take_door": ["", " into the {room}"],
}
_KEYS = TURNS + MOVE_KEYS + DOOR_KEYS + LANDMARK_KEYS + STOP_KEYS


@lru_cache(maxsize=1)
def grammar() -> dict[tuple[str, ...], list[tuple[str, list]]]:
    """Words of every R2R clause the grammar can write -> [(template key, field spans)]."""
    slots = _slot_values()
    table: dict[tuple[str, ...], list[tuple[str, list]]] = {}
    for key in _KEYS:
        tails = _COMPOUND.get(key, [""])
        for head in language.T[key]:
            for tail in tails:
                for words, spans in _instances(head + tail, slots):
                    table.setdefault(words, []).append((key, spans))
    return table


@lru_cache(maxsize=1)
def _by_first_word() -> dict[str, list[tuple[tuple[str, ...], str, list]]]:
    """The grammar grouped by first word, for matching the prefix a cut text ends in."""
    out: dict[str, list] = {}
    for words, parses in grammar().items():
        for key, spans in parses:
            out.setdefault(words[0], []).append((words, key, spans))
    return out


def _fields(spans, upto: int | None = None) -> Fields:
    """The fields of a parse whose words all lie before word ``upto`` (all: None)."""
    return tuple(sorted((n, v) for n, v, _, e in spans if n and (upto is None or e <= upto)))


def _prefix_parses(tail: Sequence[str]) -> tuple[tuple[str, Fields], ...]:
    """What a clause cut after ``tail`` may be: every clause whose words begin with ``tail``
    (its last word possibly cut inside), keeping the fields it holds whole."""
    n = len(tail)
    out = set()
    for words, key, spans in _by_first_word().get(tail[0], []) if n else []:
        if len(words) < n or tuple(words[: n - 1]) != tuple(tail[:-1]):
            continue
        if not words[n - 1].startswith(tail[-1]):
            continue
        # a field ending in a last word cut inside it is left open ("bath" of "bathtub");
        # one ending in a whole last word is kept ("tv" of "tv stand": that is another clause)
        out.add((key, _fields(spans, n if words[n - 1] == tail[-1] else n - 1)))
    return tuple(sorted(out, key=repr))


@dataclass(frozen=True)
class Reading:
    """An instruction parsed into the grammar's clauses (:func:`parse`).

    Attributes:
      words: the instruction's words (:func:`words_of`).
      clauses: the clauses in text order.
      complete: the text ends in a stop clause and a full stop (else it was cut short).
      unknown: the number of words outside the grammar (skipped).
    """

    words: tuple[str, ...]
    clauses: tuple[Clause, ...]
    complete: bool
    unknown: int

    @property
    def turn(self) -> str | None:
        """The opening turn's template key ("left", "slight_right", "around", "ahead"), or
        None where the instruction opens with another clause."""
        if self.clauses and self.clauses[0].only(TURNS) and len(self.clauses[0].keys) == 1:
            return self.clauses[0].parses[0][0]
        return None

    def _whole(self) -> list[tuple[str, dict]]:
        """(key, fields) of the clauses read whole and one way (not a cut text's last)."""
        return [
            (c.parses[0][0], dict(c.parses[0][1]))
            for c in self.clauses
            if len(c.parses) == 1 and not c.partial
        ]

    @property
    def rooms(self) -> list[str]:
        """Room names in the order the whole clauses name them (repeats merged)."""
        out: list[str] = []
        for _, f in self._whole():
            if "room" in f and (not out or out[-1] != f["room"]):
                out.append(str(f["room"]))
        return out

    @property
    def stop(self) -> tuple[str, dict] | None:
        """The stop clause (template key, fields) where the text holds it whole."""
        got = [(k, f) for k, f in self._whole() if k in STOP_KEYS]
        return got[-1] if got else None

    @property
    def goal_room(self) -> str | None:
        """The room the stop clause names, else the last room named (of a whole text)."""
        s = self.stop
        if s is not None and "room" in s[1]:
            return str(s[1]["room"])
        return self.rooms[-1] if self.rooms and self.complete else None


def parse(text: str, cut: bool | None = None) -> Reading:
    """The least-cost split of ``text`` into the grammar's clauses.

    Args:
      text: the instruction.
      cut: whether the text may end inside a clause (a cut text); None: decided from the text
        (it is whole when it ends in a stop clause and a full stop).
    """
    words = words_of(text)
    if cut is None:
        whole = _segment(words, cut=False)
        if whole.complete:
            return whole
        return _segment(words, cut=True)
    return _segment(words, cut=bool(cut))


def _segment(words: list[str], cut: bool) -> Reading:
    table = grammar()
    n = len(words)
    cost = [np.inf] * (n + 1)
    back: list[tuple | None] = [None] * (n + 1)
    cost[0] = 0.0

    def relax(j: int, c: float, how: tuple) -> None:
        if c < cost[j]:
            cost[j], back[j] = c, how

    for i in range(n):
        if not np.isfinite(cost[i]):
            continue
        if words[i] in FILLERS:  # joiners between clauses cost nothing
            relax(i + 1, cost[i], ("skip", i))
        else:
            relax(i + 1, cost[i] + UNKNOWN_COST, ("unknown", i))
        for j in range(i + 1, min(n, i + MAX_WORDS) + 1):
            if cut and j == n:  # the last words of a cut text: a prefix, below
                continue
            parses = table.get(tuple(words[i:j]))
            if parses:
                alts = tuple(sorted({(k, _fields(s)) for k, s in parses}, key=repr))
                relax(j, cost[i] + 1.0, ("clause", i, alts, False))
        if cut and n - i <= MAX_WORDS:
            alts = _prefix_parses(words[i:n])
            if alts:
                relax(n, cost[i] + 1.0, ("clause", i, alts, True))
    clauses: list[Clause] = []
    unknown = 0
    j = n
    while j > 0:
        how = back[j]
        assert how is not None  # every word can be skipped
        if how[0] == "clause":
            clauses.append(Clause(how[1], j, how[2], how[3]))
            j = how[1]
        else:
            unknown += how[0] == "unknown"
            j = how[1]
    clauses.reverse()
    complete = (
        not cut
        and bool(words)
        and words[-1] == "."
        and bool(clauses)
        and clauses[-1].only(STOP_KEYS)
    )
    return Reading(tuple(words), tuple(clauses), complete, unknown)


# ---- what a path lets the grammar say --------------------------------------------------------
def _side(forward, v) -> str:
    """'left' or 'right' of vector ``v`` seen along ``forward`` (headings clockwise from +y)."""
    return "right" if forward[0] * v[1] - forward[1] * v[0] < 0 else "left"


def _box_dist(p, box) -> float:
    """Distance from point ``p`` to the axis-aligned box ``(x0, y0, x1, y1)``."""
    dx = max(box[0] - p[0], p[0] - box[2], 0.0)
    dy = max(box[1] - p[1], p[1] - box[3], 0.0)
    return float(np.hypot(dx, dy))


@dataclass
class PathFacts:
    """What the grammar can say about the shortest path from a start to one goal.

    Attributes:
      goal: the goal's node index (in the env's graph).
      names: the room types the path passes, in order (one per room run).
      lengths: metres walked in each of those rooms.
      h0: heading of the first step (radians).
      exit: leaving the first room: ``where`` (front / left / right) and ``extreme``
        (leftmost / rightmost / None) of the door taken; None for a one-room path.
      doors: for each crossed room ``i`` (not the first nor the last), how it is left:
        ``ahead`` (the door faces the walking direction), else its ``side``, ``ordinal``
        among the doors on that side and ``other`` (doors passed on the other side); None
        where the room is short or has no door to the next.
      marks: per room, the landmark clauses that fit: sets of (template key, fields).
      stop: the stop clauses that fit the goal: a set of (template key, fields).
    """

    goal: int
    names: list[str]
    lengths: list[float]
    h0: float
    exit: dict | None
    doors: dict[int, dict | None] = field(default_factory=dict)
    marks: list[set] = field(default_factory=list)
    stop: set = field(default_factory=set)


class _House:
    """One scan's floor plan and describer, indexed by the env graph's node order."""

    def __init__(self, world_dir: Path, scan: str, graph: NavGraph, visible: dict | None):
        self.house = load_floorplan(world_dir, scan)
        h = self.house
        if visible is None:  # no boxes: every object counts as seen
            seen = [set(range(len(h.objects))) for _ in h.vp_ids]
        else:
            seen = [{int(o) for o in visible.get(f"{scan}_{vp}", {})} for vp in h.vp_ids]
        self.describer = language.Describer(h, seen)
        where = {vp: k for k, vp in enumerate(h.vp_ids)}
        self.to_house = np.array([where[vp] for vp in graph.ids], np.int64)
        self.graph = graph

    def facts(self, path: list[int]) -> PathFacts:
        """The :class:`PathFacts` of a path of graph node indices."""
        d = self.describer
        h = self.house
        hp = [int(self.to_house[k]) for k in path]
        pts = d.pos[hp]
        steps = np.diff(pts, axis=0)
        node_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(steps, axis=1))])
        hs = geometry.heading_of(steps)
        runs = d._room_runs(pts)
        names = [h.rooms[r["room"]].type for r in runs]
        out = PathFacts(
            goal=int(path[-1]),
            names=names,
            lengths=[float(r["s1"] - r["s0"]) for r in runs],
            h0=float(hs[0]),
            exit=self._exit(runs, float(hs[0])) if len(runs) >= 2 else None,
        )
        seen = d._seen(hp)
        for i, run in enumerate(runs):
            ref, fwd = self._walk_dir(run, hp, pts, steps, node_s)
            if 0 < i < len(runs) - 1:
                out.doors[i] = self._door_out(run, runs[i + 1], ref, fwd)
            out.marks.append(self._marks(run, pts, seen, last=i == len(runs) - 1))
        if runs:
            near = d._near_path(runs[-1], pts, seen)
            passed = {x[0] for x in near if _box_dist(pts[-1], d.fp[x[0]]) > 1.6}
            out.stop = self._stops(hp, runs, float(hs[-1]), passed)
        return out

    def _walk_dir(self, run, hp, pts, steps, node_s):
        """Where the path is first seen in a room's run and which way it walks there: from its
        first to its last viewpoint in the room, else along the step that enters it."""
        return language.walk_in_run(self.house.vp_room, hp, run, pts, steps, node_s)

    def _exit(self, runs, h0: float) -> dict:
        """Which door leaves the first room, as seen from the start facing the first step."""
        d = self.describer
        door = d._door_between(runs[0]["room"], runs[1]["room"], runs[1]["p0"])
        if door is None:
            return dict(where=None, extreme=None)
        p0 = runs[0]["p0"]

        def rel(x) -> float:  # the door's bearing from the walking direction, right positive
            return float(geometry.wrap_angle(geometry.heading_of(np.array(x.centre) - p0) - h0))

        r = rel(door)
        where = "front" if abs(np.degrees(r)) < 30 else ("right" if r > 0 else "left")
        doors = d.room_doors[runs[0]["room"]]
        extreme = None
        if len(doors) >= 2:
            rels = [rel(x) for x in doors]
            extreme = "leftmost" if r == min(rels) else "rightmost" if r == max(rels) else None
        return dict(where=where, extreme=extreme)

    def _door_out(self, run, nxt, ref, fwd) -> dict | None:
        """How a crossed room is left: the door ahead, or its side and count among the doors
        on that side (and the doors passed on the other)."""
        if run["s1"] - run["s0"] < 1.2:  # a short crossing names no door
            return None
        d = self.describer
        door = d._door_between(run["room"], nxt["room"], nxt["p0"])
        if door is None:
            return None
        normal = np.array([0.0, 1.0]) if door.axis == "y" else np.array([1.0, 0.0])
        if abs(float(np.dot(normal, fwd))) > 0.7:
            return dict(ahead=True)
        c = np.array(door.centre)
        side = _side(fwd, c - ref)
        far = float(np.dot(c - ref, fwd))
        same = other = 0
        for x in d.room_doors[run["room"]]:
            xc = np.array(x.centre)
            xn = np.array([0.0, 1.0]) if x.axis == "y" else np.array([1.0, 0.0])
            along = float(np.dot(xc - ref, fwd))
            if abs(float(np.dot(xn, fwd))) > 0.7 or along < 0.3 or along > far + 0.3:
                continue  # doors ahead, behind or beyond are not counted
            if _side(fwd, xc - ref) == side:
                same += along <= far + 1e-6
            else:
                other += 1
        return dict(ahead=False, side=side, ordinal=same, other=other)

    def _marks(self, run, pts, seen, last: bool) -> set:
        """The landmark clauses (key, fields) the grammar could write for one room's run."""
        d = self.describer
        near = d._near_path(run, pts, seen)
        if last:  # objects at the goal are left to the stop clause
            near = [x for x in near if _box_dist(pts[-1], d.fp[x[0]]) > 1.6]
        out: set = set()
        counted: dict[tuple[str, str], int] = {}
        lefts, rights = [], []
        for oid, _, q, fwd in near:
            kind = d.kind[oid]
            side = _side(fwd, d.centre[oid] - q)
            counted[kind, side] = counted.get((kind, side), 0) + 1
            if not d._unique_in_room(oid):
                continue
            (lefts if side == "left" else rights).append(kind)
            o = d.h.objects[oid]
            f = float(np.dot(q - d.centre[oid], np.array(o.facing)))
            faces = KINDS[kind].front and any(o.facing)
            if faces and f > 0.2:
                out.add(("front", (("obj", kind),)))
            if faces and f < -0.2 and not o.wall:  # always "behind", never "past"
                out.add(("behind", (("obj", kind),)))
                continue
            out.add(("pass", (("obj", kind), ("side", side))))
            out.add(("pass_plain", (("obj", kind),)))
        for (kind, side), n in counted.items():
            if 2 <= n <= len(language.COUNTS):
                out.add(("pass_many", (("count", n), ("obj", kind), ("side", side))))
                out.add(("pass_many", (("count", n), ("obj", kind))))
        for a in lefts:
            for b in rights:
                out.add(("between", (("a", a), ("b", b))))
        return out

    def _stops(self, hp, runs, h_last: float, passed: set) -> set:
        """The stop clauses (key, fields) the grammar could write at the path's end
        (``passed``: the landmarks the path passes in the goal's room before it)."""
        d = self.describer
        g = d.pos[hp[-1]]
        room = self.house.rooms[runs[-1]["room"]]
        name = room.type
        cand = [
            int(o)
            for o in np.flatnonzero(d.landmark & (d.obj_room == room.index))
            if int(o) in d.visible[hp[-1]]
        ]
        dist = {o: _box_dist(g, d.fp[o]) for o in cand}
        near = [o for o in cand if dist[o] < 1.4]
        unique = sorted((o for o in near if d._unique_in_room(o)), key=lambda o: dist[o])
        fwd = geometry.direction(h_last)[:2]
        out: set = set()
        if unique:
            o = unique[0]  # the grammar names the nearest one
            kind = d.kind[o]
            out.add(("stop_near", (("obj", kind),)))
            rel = d.centre[o] - g
            if abs(float(np.dot(rel, fwd))) < 0.8 * np.linalg.norm(rel):
                out.add(("stop_near_side", (("obj", kind), ("side", _side(fwd, rel)))))
            ob = d.h.objects[o]
            v = g - d.centre[o]
            if KINDS[kind].front and any(ob.facing):
                if float(np.dot(v, np.array(ob.facing))) > 0.6 * np.linalg.norm(v):
                    out.add(("stop_front", (("obj", kind),)))
        for a, b in itertools.combinations(unique, 2):
            va, vb = d.centre[a] - g, d.centre[b] - g
            if np.dot(va, vb) < -0.5 * np.linalg.norm(va) * np.linalg.norm(vb):
                ka, kb = sorted((d.kind[a], d.kind[b]))
                out.add(("stop_between", (("a", ka), ("b", kb))))
        # the nearest of several of a kind, nearest to where the room begins; the grammar
        # leaves out the landmarks it named on the way, which may be those passed in this room
        e = runs[-1]["p0"]
        maybe = set()
        for pool, got in ((cand, out), ([o for o in cand if o not in passed], maybe)):
            for o in (o for o in near if o in pool):
                same = [j for j in pool if d.kind[j] == d.kind[o]]
                if len(same) >= 2:
                    first = min(same, key=lambda j: np.linalg.norm(d.centre[j] - e))
                    if first == o and dist[o] < 1.2:
                        got.add(("stop_nearest", (("obj", d.kind[o]),)))
                    break
        place = language.stop_place(room, g)
        if place:
            out.add((place, (("room", name),)))
        doors = d.room_doors[room.index]
        if len(runs) > 1 and any(np.linalg.norm(np.array(x.centre) - g) < 1.2 for x in doors):
            out.add(("stop_edge", (("room", name),)))
        if not out:
            out.add(("stop_plain", ()))
            out.add(("stop_plain", (("room", name),)))
        return out | maybe


# ---- scoring a path against a reading ---------------------------------------------------------
def _agrees(fields: Fields, opt: Fields) -> bool:
    """Whether a parse's fields name what an option says (open fields agree, none extra)."""
    o = dict(opt)
    return all(n in o and o[n] == v for n, v in fields)


def _fits(fields: Fields, options: set, key: str) -> bool:
    """Whether some option of template ``key`` agrees with the fields."""
    return any(k == key and _agrees(fields, opt) for k, opt in options)


def turn_odds(turn: str | None, rel_deg: float) -> float:
    """The chance the grammar opens with ``turn`` for a first step ``rel_deg`` off the start
    heading (the best over the rounding tolerance)."""
    best = 0.0
    for a in (rel_deg - TURN_TOL, rel_deg, rel_deg + TURN_TOL):
        lr = "right" if a > 0 else "left"
        if abs(a) > 150:
            p = {"around": 1.0}
        elif abs(a) > 50:
            p = {lr: 1.0}
        elif abs(a) > 20:  # slight 60 %, else ahead 40 % of the rest
            p = {"slight_" + lr: 0.6, "ahead": 0.16, None: 0.24}
        else:
            p = {"ahead": 0.4, None: 0.6}
        best = max(best, p.get(turn, 0.0))
    return best


def _clause_cost(key: str, f: dict, facts: PathFacts, j: int) -> float:
    """Contradictions of one parse placed on room ``j`` of the path: 0 or 1."""
    names, R = facts.names, len(facts.names)
    room = f.get("room")
    if key in TURNS:  # a turn after the opening clause: the grammar writes none
        return 0.0
    if key == "exit":
        if j != 0 or R < 2 or room not in (None, names[0]) or facts.exit is None:
            return 1.0
        bad = "where" in f and f["where"] != facts.exit["where"]
        bad |= "extreme" in f and f["extreme"] != facts.exit["extreme"]
        return float(bad)
    if key in ("traverse_hall", "traverse_room"):
        if room not in (None, names[j]):
            return 1.0
        if 0 < j < R - 1:
            return float(facts.lengths[j] < 1.2)
        if j == R - 1:
            return float(R > 1 and facts.lengths[j] <= 2.5)
        return 1.0
    if key == "cross":
        return float(not (0 < j < R - 1 and facts.lengths[j] < 1.2 and room in (None, names[j])))
    if key == "enter":
        return float(not (j >= 1 and room in (None, names[j])))
    if key in ("enter_side", "take_door", "pass_doors", "take_front"):
        # a door clause is placed on the room it leads into: it leaves room j - 1
        door = facts.doors.get(j - 1) if j >= 2 else None
        if door is None:
            return 1.0
        if key == "take_front":
            return float(not door["ahead"] or room not in (None, names[j - 1]))
        if door["ahead"] or ("side" in f and f["side"] != door["side"] and key != "pass_doors"):
            return 1.0
        if key == "enter_side":
            # an ordinal from 2 on is always said; the first door sometimes
            return float(room not in (None, names[j]) or 2 <= door["ordinal"] <= 8)
        if key == "take_door":
            bad = "ordinal" in f and f["ordinal"] != door["ordinal"]
            return float(bad or room not in (None, names[j]))
        other = "left" if door["side"] == "right" else "right"
        bad = "count" in f and f["count"] != door["other"]
        return float(bad or ("side" in f and f["side"] != other) or door["other"] < 1)
    if key in LANDMARK_KEYS:
        return float(not _fits(tuple(f.items()), facts.marks[j], key))
    if key in STOP_KEYS:
        if j != R - 1:
            return 1.0
        ff = dict(f)
        if key == "stop_between" and "a" in ff and "b" in ff:
            ff["a"], ff["b"] = sorted((ff["a"], ff["b"]))
        return float(not _fits(tuple(ff.items()), facts.stop, key))
    return 0.0


def path_cost(reading: Reading, facts: PathFacts, heading: float) -> float:
    """The number of contradictions between a reading and a path (see the module doc)."""
    R = len(facts.names)
    if R == 0:
        return np.inf
    cost = 0.0
    clauses = list(reading.clauses)
    rel = float(np.degrees(geometry.wrap_angle(facts.h0 - heading)))
    turn = reading.turn
    if turn is not None:
        clauses = clauses[1:]
    cost += turn_odds(turn, rel) == 0  # a turn the angle rules out
    if R >= 2 and not any("exit" in c.keys for c in clauses):
        cost += 1  # a path leaving its first room always says so
    marks = sum(c.only(LANDMARK_KEYS) for c in clauses)
    cost += max(0, marks - (2 if R <= 2 else 1))  # the grammar names at most that many

    def skipped(a: int, b: int) -> int:  # rooms strictly between a and b, crossed unnamed
        return sum(1 for i in range(a + 1, b) if 0 < i < R - 1)

    dp = np.full(R, np.inf)
    dp[0] = 0.0
    for c in clauses:
        place = np.array(
            [min(_clause_cost(k, dict(f), facts, j) for k, f in c.parses) for j in range(R)]
        )
        new = np.full(R, np.inf)
        for k in range(R):
            new[k] = min(dp[j] + skipped(j, k) for j in range(k + 1)) + place[k]
        dp = new
    if reading.complete:
        return cost + min(dp[j] + skipped(j, R - 1) for j in range(R))
    return cost + float(dp.min())


def _stop_odds(clause: Clause, options: set) -> float:
    """The chance the grammar's stop clause is one the clause may be: it draws one of the
    stop options that apply uniformly (a pair of "between" uniformly among the pairs)."""
    keys = sorted({k for k, _ in options})
    p = 0.0
    for k in keys:
        entries = [o for kk, o in options if kk == k]
        hit = sum(any(kk == k and _agrees(f, o) for kk, f in clause.parses) for o in entries)
        p += hit / len(entries) / len(keys)
    return p


LANDMARK_SKIP = 0.45  # the chance the grammar names no landmark in a room that has some


def path_odds(reading: Reading, facts: PathFacts, heading: float) -> float:
    """How likely the grammar writes the reading's free choices for this path, up to a factor
    every path shares: the opening turn (a slight turn is said 60 % of the time, "walk
    forward" 40 % of the rest), the stop clause (one of the options that apply, uniformly)
    and, of a whole text, the rooms with landmarks it leaves unnamed (45 % each)."""
    rel = float(np.degrees(geometry.wrap_angle(facts.h0 - heading)))
    p = turn_odds(reading.turn, rel)
    if reading.clauses and reading.clauses[-1].only(STOP_KEYS):
        p *= _stop_odds(reading.clauses[-1], facts.stop)
    if reading.complete:
        cap = 2 if len(facts.names) <= 2 else 1
        named = sum(c.only(LANDMARK_KEYS) for c in reading.clauses)
        rooms = sum(bool(m) for m in facts.marks)
        p *= LANDMARK_SKIP ** (rooms - named if named < cap else 0)
    return p


# ---- the reader -------------------------------------------------------------------------------
@dataclass
class Decision:
    """Where the reader stops and why: the prior's goals, their costs, the survivors."""

    stop: int  # node index
    goals: np.ndarray  # the prior's goals (node indices)
    costs: np.ndarray  # contradictions of each
    survivors: np.ndarray  # the goals of least cost
    share: float  # the survivors' weight within the radius of the stop (of 1)


class Reader:
    """Stops where an instruction's words point, among the goals the world's prior allows.

    Args:
      world_dir: the synthetic world (its ``floorplans/`` and, if there, ``REVERIE/BBoxes.json``).
      graph: ``scan -> NavGraph`` (e.g. ``NavEnv.graph``): the graph the episodes are walked on.
      min_edges, max_edges: the prior's path lengths (``world.path_min_edges..path_max_edges``).
      radius: the success radius (metres, graph distance, strictly less).
      weighted: weigh the survivors by :func:`path_odds` (else all alike).
    """

    def __init__(
        self,
        world_dir,
        graph: Callable[[str], NavGraph],
        min_edges: int,
        max_edges: int,
        radius: float = ERROR_MARGIN,
        weighted: bool = True,
    ):
        self.weighted = bool(weighted)
        self.world_dir = Path(world_dir)
        self.graph = graph
        self.min_edges, self.max_edges = int(min_edges), int(max_edges)
        self.radius = float(radius)
        boxes = self.world_dir / "REVERIE" / "BBoxes.json"
        self.visible = json.loads(boxes.read_text()) if boxes.is_file() else None
        self._houses: dict[str, _House] = {}
        self._facts: dict[tuple[str, int], list[PathFacts]] = {}

    def house(self, scan: str) -> _House:
        if scan not in self._houses:
            self._houses[scan] = _House(self.world_dir, scan, self.graph(scan), self.visible)
        return self._houses[scan]

    def candidates(self, scan: str, start: int) -> list[PathFacts]:
        """The :class:`PathFacts` of every goal the prior allows from node ``start``."""
        key = (scan, int(start))
        if key not in self._facts:
            h = self.house(scan)
            g = h.graph
            goals = prior_goals(g, int(start), self.min_edges, self.max_edges)
            self._facts[key] = [h.facts(g.shortest_path_indices(int(start), int(e))) for e in goals]
        return self._facts[key]

    def decide(self, scan: str, start: str, heading: float, text: str) -> Decision:
        """Where to stop for ``text`` from viewpoint ``start`` facing ``heading``."""
        g = self.house(scan).graph
        s = g.node(start)
        reading = parse(text)
        facts = self.candidates(scan, s)
        if not facts:
            return Decision(s, np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), 0.0)
        goals = np.array([f.goal for f in facts], np.int64)
        costs = np.array([path_cost(reading, f, heading) for f in facts])
        best = costs <= costs.min() + 1e-9
        keep = goals[best]
        odds = np.array([path_odds(reading, f, heading) for f, b in zip(facts, best) if b])
        if self.weighted and odds.sum() > 0:
            w = odds / odds.sum()
        else:
            w = np.full(len(keep), 1.0 / len(keep))
        cover = (g.distances[:, keep] < self.radius).astype(np.float64) @ w
        v = int(np.argmax(cover))  # the lowest index among ties, as best_blind_stop
        return Decision(v, goals, costs, keep, float(cover[v]))

    def stop(self, scan: str, start: str, heading: float, text: str) -> str:
        """The viewpoint id to stop at (see :meth:`decide`)."""
        g = self.house(scan).graph
        return g.ids[self.decide(scan, start, heading, text).stop]

    def trajectory(self, env, ep: Episode, text: str | None = None) -> Trajectory:
        """The benchmark trajectory of an episode: the shortest path from its start to where
        the reader stops for ``text`` (default: the episode's instruction), walked in ``env``
        as the baselines walk (:meth:`NavEnv.walk`). Only the episode's scan, start, heading
        and text are read."""
        text = ep.instruction if text is None else text
        start = ep.path[0]
        goal = self.stop(ep.scan, start, ep.heading, text)
        vps = env.graph(ep.scan).shortest_path(start, goal)
        return [(start, float(ep.heading), 0.0)] + env.walk(ep.scan, vps, ep.heading)


def model_text(ep: Episode, tokenizer) -> str:
    """The text the model reads of an episode: its token ids (cut to ``model.max_text_len``,
    the closing token kept) decoded back to words."""
    return tokenizer.decode([int(i) for i in ep.txt_ids[ep.txt_mask]])


def from_config(cfg, env, min_edges: int | None = None, max_edges: int | None = None) -> Reader:
    """A :class:`Reader` of the world at ``cfg.data.root`` over ``env``'s graphs (the prior:
    the given path lengths, else the config's ``world`` group)."""
    lo = cfg.world.path_min_edges if min_edges is None else min_edges
    hi = cfg.world.path_max_edges if max_edges is None else max_edges
    return Reader(Path(str(cfg.data.root)), env.graph, int(lo), int(hi))
