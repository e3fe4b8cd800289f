"""Synthetic instructions: vocabulary, grounding in hand-built houses, token detection."""

import numpy as np
import pytest

from bevbert_jax import synthetic
from bevbert_jax.config import load as config_lib
from bevbert_jax.synthetic import house as L
from bevbert_jax.synthetic import language as S
from bevbert_jax.synthetic import layout
from bevbert_jax.world.instructions import BertTokenizer


@pytest.fixture(scope="module")
def tok():
    return BertTokenizer()


def test_every_grammar_word_tokenizes_without_unk(tok):
    words = sorted(S.grammar_words())
    assert len(words) > 150
    bad = [w for w in words if "[UNK]" in tok.tokenize(w)]
    assert not bad, f"words that tokenize to [UNK]: {bad}"


def test_generated_instructions_have_no_unk(tok):
    cfg = config_lib.load_config("synthetic", ["model.grid_feat_dim=8", "model.view_feat_dim=8"])
    res = synthetic.process_house(cfg.world, 2, ("train", "val_seen"))
    texts = [t for items in res["r2r"].values() for it in items for t in it[-1]]
    texts += [t for items in res["reverie"].values() for it in items for t in it[-1]]
    assert len(texts) > 100
    for ids in tok.encode_batch(texts):
        assert tok.unk_id not in ids
    lengths = [len(t.split()) for t in texts[:100]]
    assert 8 <= np.mean(lengths) <= 60


def hallway_house():
    """A hallway along +x (y 0..2) with one room south and four rooms off it."""
    rooms = [
        L.Room(0, "hallway", (0.0, 0.0, 10.0, 2.0)),
        L.Room(1, "bedroom", (0.0, -4.0, 3.0, 0.0)),
        L.Room(2, "office", (0.0, 2.0, 3.5, 6.0)),
        L.Room(3, "kitchen", (3.5, 2.0, 6.5, 6.0)),
        L.Room(4, "bathroom", (6.5, 2.0, 10.0, 6.0)),
        L.Room(5, "gym", (3.0, -4.0, 6.5, 0.0)),
    ]
    doors = [
        L.Door(0, (0, 1), "y", (1.5, 0.0), 0.9, "door"),
        L.Door(1, (0, 2), "y", (2.0, 2.0), 0.9, "door"),
        L.Door(2, (0, 3), "y", (5.0, 2.0), 0.9, "door"),
        L.Door(3, (0, 4), "y", (8.0, 2.0), 0.9, "door"),
        L.Door(4, (0, 5), "y", (4.5, 0.0), 0.9, "door"),
    ]
    pos = np.array([(1.5, -0.7), (1.5, 0.7), (3.3, 1.0), (5.0, 1.3), (5.0, 2.7)])
    house = L.House(
        scan="hand",
        ceiling=2.6,
        camera_height=1.5,
        rooms=rooms,
        doors=doors,
        walls=layout.build_walls(rooms, doors, 2.6),
        objects=[],
        vp_ids=[f"v{k}" for k in range(5)],
        vp_pos=np.concatenate([pos, np.full((5, 1), 1.5)], 1),
        vp_room=np.array([1, 0, 0, 0, 3]),
        edges=np.array([[0, 1], [1, 2], [2, 3], [3, 4]]),
    )
    return house


def test_second_door_on_the_left():
    d = S.Describer(hallway_house(), [set() for _ in range(5)])
    texts = [d.describe([0, 1, 2, 3, 4], 0.0, np.random.default_rng(s)) for s in range(30)]
    for t in texts:
        low = t.lower()
        assert "second door" in low, t
        after = low.split("second door", 1)[1]
        assert after.lstrip().startswith(("on your left", "to your left", "on the left")), t
        assert "bedroom" in low and "kitchen" in low and "office" not in low, t
    # the gym's door on the other side is passed, and counted, on the right
    passed = [t.lower() for t in texts if "door on" in t.lower() or "door to" in t.lower()]
    assert any(("one door" in t or "1 door" in t) and "right" in t for t in passed)


def test_turn_around_when_facing_away():
    d = S.Describer(hallway_house(), [set() for _ in range(5)])
    for s in range(10):
        t = d.describe([0, 1, 2, 3, 4], np.pi, np.random.default_rng(s))
        assert "around" in t.lower().split(".")[0], t


def test_reverie_target_on_top_of_its_support():
    rooms = [L.Room(0, "bedroom", (0.0, 0.0, 4.0, 4.0))]
    stand = L.Obj(0, "nightstand", 0, boxes=[(0.05, 0.05, 0.0, 0.55, 0.45, 0.6)])
    lamp = L.Obj(1, "table lamp", 0, cyl=(0.3, 0.25, 0.12, 0.6, 1.05), support=0)
    house = L.House(
        scan="hand",
        ceiling=2.6,
        camera_height=1.5,
        rooms=rooms,
        doors=[],
        walls=layout.build_walls(rooms, [], 2.6),
        objects=[stand, lamp],
        vp_ids=["v0"],
        vp_pos=np.array([[1.5, 1.5, 1.5]]),
        vp_room=np.array([0]),
    )
    d = S.Describer(house, [{0, 1}])
    assert d.target_candidates() == {0: [0], 1: [0]}
    texts = [d.describe_goal(1, 0, np.random.default_rng(s)) for s in range(30)]
    assert all("bedroom" in t and "table lamp" in t for t in texts)
    assert any("on top of the nightstand" in t or "on the nightstand" in t for t in texts)
    assert any(S.has_spatial(t) for t in texts)


@pytest.mark.parametrize(
    "text,spatial,numerical",
    [
        ("Take the second door on your left.", True, True),
        ("Walk behind the sofa and stop.", True, False),
        ("Pass 2 doors and wait.", False, True),
        ("Go to the kitchen.", False, False),
        ("Stop at the end of the hallway.", True, False),
        ("Someone left the kitchen.", False, False),  # "one" inside "someone" does not count
        ("Go through one door.", False, True),  # a whole word "one" does
    ],
)
def test_token_detection(text, spatial, numerical):
    assert S.has_spatial(text) == spatial
    assert S.has_numerical(text) == numerical
