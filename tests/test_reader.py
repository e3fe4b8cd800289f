"""navigate.reader, the scripted reader of the synthetic world's instructions: its parse of
hand-written instructions, its turn rule at hand-picked angles, and on the test world its SR
beside the blind bound, blind to the episode's goal (benchmarks/scripted_reader.py too)."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from bevbert_jax.config import load as config_lib
from bevbert_jax.navigate import agent, baselines, reader
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.world.tokenizers import tokenizer_from_config

ROOT = Path(__file__).resolve().parents[1]
MORE_PATHS = ["world.paths_per_house=12", "world.val_paths_per_house=12"]  # same houses


def _parses(reading) -> list[tuple[str, dict]]:
    return [(c.parses[0][0], dict(c.parses[0][1])) for c in reading.clauses]


def test_a_whole_instruction_gives_turn_rooms_and_stop():
    r = reader.parse(
        "Turn left. Walk out of the bedroom, walk down the hallway, go into the kitchen. "
        "Stop next to the fridge."
    )
    assert r.complete and r.unknown == 0
    assert r.turn == "left"
    assert r.rooms == ["bedroom", "hallway", "kitchen"]
    assert r.goal_room == "kitchen"
    assert r.stop == ("stop_near", {"obj": "fridge"})
    assert [k for k, _ in _parses(r)] == ["left", "exit", "traverse_hall", "enter", "stop_near"]


def test_doors_counted_objects_and_a_room_named_by_the_stop():
    r = reader.parse(
        "Turn around and face the other way. Then leave the office through the leftmost door, "
        "pass two doors on your right and take the second door on your left into the living "
        "room. Walk between the sofa and the tv, then stop in the middle of the living room."
    )
    assert r.turn == "around" and r.unknown == 0
    got = _parses(r)
    assert got[1] == ("exit", {"room": "office", "extreme": "leftmost"})
    assert got[2] == ("pass_doors", {"count": 2, "side": "right"})
    assert got[3] == ("take_door", {"ordinal": 2, "side": "left", "room": "living room"})
    assert got[4] == ("between", {"a": "sofa", "b": "tv"})
    assert r.rooms == ["office", "living room"]
    assert r.goal_room == "living room" and r.stop == ("stop_middle", {"room": "living room"})


def test_no_turn_and_the_last_room_when_the_stop_names_none():
    r = reader.parse("Exit the gym and go into the laundry room on your right. Wait there.")
    assert r.turn is None  # it opens with another clause
    assert _parses(r)[1] == ("enter_side", {"room": "laundry room", "side": "right"})
    assert r.stop == ("stop_plain", {}) and r.goal_room == "laundry room"


def test_a_cut_text_ends_in_a_prefix_whose_cut_fields_stay_open():
    r = reader.parse("turn right and leave the bedroom. then wait when the bath")
    assert not r.complete and r.rooms == ["bedroom"] and r.goal_room is None
    last = r.clauses[-1]
    assert last.partial and last.keys == {"stop_near_side"}
    assert all(f == () for _, f in last.parses)  # "bath..." may be "bathtub": no object
    assert r.stop is None  # not whole
    # a whole last word is kept, but may begin a longer name ("tv stand")
    r = reader.parse("exit the office, stop near the tv")
    alts = {(k, f) for k, f in r.clauses[-1].parses}
    assert ("stop_near", (("obj", "tv"),)) in alts and ("stop_near", ()) in alts
    assert ("stop_near", (("obj", "bed"),)) not in alts


def test_words_outside_the_grammar_are_skipped_and_counted():
    r = reader.parse("Please turn left, leave the kitchen quickly. Stop there.")
    assert r.unknown == 2 and r.turn == "left" and r.rooms == ["kitchen"] and r.complete


@pytest.mark.parametrize(
    "angle, said",
    [
        (90.0, {"right": 1.0}),  # over 50 degrees: always said
        (-120.0, {"left": 1.0}),
        (170.0, {"around": 1.0}),
        (-170.0, {"around": 1.0}),
        (35.0, {"slight_right": 0.6, "ahead": 0.16, None: 0.24}),  # 20..50: often said
        (10.0, {"ahead": 0.4, None: 0.6}),  # under 20: maybe "walk forward"
    ],
)
def test_the_opening_turn_rule(angle, said):
    for turn in ("around", "left", "right", "slight_left", "slight_right", "ahead", None):
        assert reader.turn_odds(turn, angle) == pytest.approx(said.get(turn, 0.0)), turn


# ---- on the test world ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(config, env, episodes of every split) of the test world with more paths per house."""
    from bevbert_jax import synthetic

    root = tmp_path_factory.mktemp("reader") / "world"
    over = [*MORE_PATHS, f"data.root={root}"]
    cfg = config_lib.load_config("synthetic:world=test", over)
    synthetic.make_world(cfg, root, progress=False, log=None)
    cfg = config_lib.load_config("synthetic:world=test", over, stage="finetune")
    env = NavEnv.from_config(cfg)
    eps = [ep for s in ("train", "val_seen", "val_unseen") for ep in agent.load_split(cfg, s)[1]]
    return cfg, env, eps


def test_the_reader_beats_the_blind_bound(world):
    cfg, env, eps = world
    lo, hi = int(cfg.world.path_min_edges), int(cfg.world.path_max_edges)
    rd = reader.from_config(cfg, env)
    tok = tokenizer_from_config(cfg)
    hit = {"full": [], "cut": [], "blind": []}
    for ep in eps:
        g = env.graph(ep.scan)
        goal = g.node(ep.goal)
        for name, text in (("full", ep.instruction), ("cut", reader.model_text(ep, tok))):
            d = rd.decide(ep.scan, ep.start, ep.heading, text)
            hit[name].append(g.distances[d.stop, goal] < 3.0)
            # the world's own path never contradicts its text more than another goal does
            assert d.costs[list(d.goals).index(goal)] == d.costs.min(), ep.instr_id
        v, _ = baselines.best_blind_stop(g, g.node(ep.start), lo, hi)
        hit["blind"].append(g.distances[v, goal] < 3.0)
    sr = {k: float(np.mean(v)) for k, v in hit.items()}
    assert len(eps) >= 60
    assert sr["full"] >= 0.9 and sr["cut"] >= 0.85, sr
    assert sr["full"] >= sr["blind"] + 0.4 and sr["cut"] >= sr["blind"] + 0.4, sr
    cut = [ep for ep in eps if not reader.parse(reader.model_text(ep, tok)).complete]
    assert len(cut) >= 5  # some texts are cut (the rest read as the whole text)


def test_the_reader_never_reads_the_goal(world):
    cfg, env, eps = world
    rd = reader.from_config(cfg, env)
    for ep in eps[::3]:
        g = env.graph(ep.scan)
        walk = rd.trajectory(env, ep)
        assert walk[0] == (ep.start, ep.heading, 0.0)
        other = g.ids[(g.node(ep.goal) + 1) % g.num_nodes]
        for path in ((ep.start,), tuple(g.shortest_path(ep.start, other))):
            assert rd.trajectory(env, dataclasses.replace(ep, path=path)) == walk
        # and it is a walk on the graph from the start: the scorer takes it
        assert all(g.has_edge(a[0], b[0]) for a, b in zip(walk[:-1], walk[1:]))


def test_a_text_without_a_turn_keeps_the_goals_ahead(world):
    cfg, env, eps = world
    rd = reader.from_config(cfg, env)
    for ep in eps[:12]:
        g = env.graph(ep.scan)
        d = rd.decide(ep.scan, ep.start, ep.heading, "")  # nothing said, not even a turn
        # the grammar says every turn of over 50 degrees: the goals whose first step is
        # within 50 degrees (+-1 for the rounded heading) of the start heading survive
        ahead = []
        for e in d.goals:
            a, b = g.shortest_path_indices(g.node(ep.start), int(e))[:2]
            dx, dy = g.positions[b, :2] - g.positions[a, :2]
            rel = math.degrees((math.atan2(dx, dy) - ep.heading + math.pi) % (2 * math.pi))
            if abs(rel - 180.0) <= 51.0:
                ahead.append(int(e))
        if ahead:
            assert sorted(d.survivors.tolist()) == ahead, ep.instr_id
        else:
            assert len(d.survivors) == len(d.goals)  # all contradict it alike


def test_benchmark_table_and_errors(world, monkeypatch, capsys):
    cfg, _, _ = world
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    sys.modules.pop("scripted_reader", None)
    import scripted_reader

    spec = f"{ROOT / 'configs/synthetic.py'}:world=test"
    args = ["--data-root", str(cfg.data.root), "--config", spec, "--splits", "val_unseen"]
    assert scripted_reader.main(args) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| val_unseen |"))
    episodes, paths = (int(c) for c in row.split("|")[2:4])
    assert episodes >= paths == 12  # 1 house, 12 paths
    full, cut, blind = (float(c.split("±")[0]) for c in row.split("|")[4:7])
    assert full > blind + 30 and cut > blind + 30
    assert (
        scripted_reader.main(["--data-root", str(cfg.data.root) + "-none", "--config", spec]) == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("scripted_reader: ") and "\n" not in err
