"""The scorer on the real R2R / REVERIE val splits (skipped where ../shared/data is absent)."""

from __future__ import annotations

import math

import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.evaluation.evaluate import evaluate, load_references
from bevbert_jax.world import instructions, scenes

# val_unseen paths that are not shortest paths on today's graphs (3 instructions each)
NOT_SHORTEST = {"601", "5476", "7053", "2847", "3108", "1404", "6939", "3090"}


@pytest.fixture(scope="module")
def r2r():
    from conftest import shared_path

    conn = shared_path("matterport", "connectivity")
    cat = scenes.Scenes(conn)
    refs = {
        s: load_references(shared_path("R2R", f"R2R_{s}.json"), "r2r")
        for s in ("val_seen", "val_unseen")
    }
    return cat, refs


def _traj(vps):
    return [[v, 0.0, 0.0] for v in vps]


def _plain_ndtw(g, pred, ref):
    """nDTW by the textbook double loop (independent of the batched DP)."""
    d = [[math.inf] * (len(ref) + 1) for _ in range(len(pred) + 1)]
    d[0][0] = 0.0
    for i in range(1, len(pred) + 1):
        for j in range(1, len(ref) + 1):
            d[i][j] = g.distance(pred[i - 1], ref[j - 1]) + min(
                d[i - 1][j], d[i][j - 1], d[i - 1][j - 1]
            )
    return math.exp(-d[-1][-1] / (3.0 * len(ref)))


@pytest.mark.parametrize("split", ["val_seen", "val_unseen"])
def test_stop_at_start(r2r, split):
    cat, refs = r2r
    preds = [{"instr_id": r.instr_id, "trajectory": _traj(r.path[:1])} for r in refs[split]]
    agg, items = evaluate(preds, refs[split], cat)
    assert len(items) == {"val_seen": 1021, "val_unseen": 2349}[split]
    assert agg["sr"] == 0.0 and agg["tl"] == 0.0 and agg["spl"] == 0.0
    assert all(i["tl"] == 0.0 and i["sr"] == 0.0 for i in items)


@pytest.mark.parametrize("split", ["val_seen", "val_unseen"])
def test_following_the_expert_path(r2r, split):
    cat, refs = r2r
    preds = [{"instr_id": r.instr_id, "trajectory": _traj(r.path)} for r in refs[split]]
    agg, items = evaluate(preds, refs[split], cat)
    assert agg["sr"] == 1.0 and agg["osr"] == 1.0 and agg["ne"] == 0.0
    assert all(i["ndtw"] == 1.0 and i["cls"] == pytest.approx(1.0) for i in items)
    # SPL with L = shortest start-goal distance is below 1 exactly where the expert path is
    # not a shortest path: 8 val_unseen paths x 3 instructions; none in val_seen
    below = {i["instr_id"] for i in items if i["spl"] < 1 - 1e-9}
    want = {r.instr_id for r in refs[split] if r.path_id in NOT_SHORTEST}
    assert below == want
    assert len(below) == {"val_seen": 0, "val_unseen": 24}[split]
    expert, _ = evaluate(preds, refs[split], cat, spl="expert")
    assert expert["spl"] == 1.0


def test_shortest_path_agent_ndtw(r2r):
    cat, refs = r2r
    rs = refs["val_unseen"]
    preds = [
        {
            "instr_id": r.instr_id,
            "trajectory": _traj(cat[r.scan].shortest_path(r.path[0], r.path[-1])),
        }
        for r in rs
    ]
    agg, items = evaluate(preds, rs, cat)
    assert agg["sr"] == 1.0 and agg["ne"] == 0.0 and agg["spl"] == 1.0
    below = [(r, it) for r, it in zip(rs, items) if it["ndtw"] < 1.0]
    # verified: the 24 instructions of the 8 non-shortest expert paths, and only those
    assert len(below) == 24
    assert {r.path_id for r, _ in below} == NOT_SHORTEST
    for r, it in below:
        pred = cat[r.scan].shortest_path(r.path[0], r.path[-1])
        assert it["ndtw"] == pytest.approx(_plain_ndtw(cat[r.scan], pred, list(r.path)))
    assert 0.99 < agg["ndtw"] < 1.0


def test_val_seen_file_scored_as_val_unseen_names_the_split(r2r):
    cat, refs = r2r
    preds = [{"instr_id": r.instr_id, "trajectory": _traj(r.path)} for r in refs["val_seen"]]
    alts = {"R2R val_seen": [r.instr_id for r in refs["val_seen"]]}
    with pytest.raises(DataError) as e:
        evaluate(preds, refs["val_unseen"], cat, split="val_unseen", alternatives=alts)
    hint = str(e.value).splitlines()[1]
    assert hint == (
        "  hint: the ids match R2R val_seen (1021 of 1021), not R2R val_unseen (0 of 1021)"
    )


def test_reverie_val_seen(shared_data):
    cat = scenes.Scenes(shared_data("matterport", "connectivity"))
    refs = load_references(shared_data("REVERIE", "REVERIE_val_seen.json"), "reverie")
    bboxes = instructions.load_bboxes(shared_data("REVERIE", "BBoxes.json.gz"))
    expert = [
        {"instr_id": r.instr_id, "trajectory": _traj(r.path), "predObjId": r.obj_id} for r in refs
    ]
    agg, items = evaluate(expert, refs, cat, "reverie", bboxes=bboxes)
    assert len(refs) == 1384
    # the annotated goal viewpoint sees its target object except in 3 records (7 instructions),
    # whose target BBoxes.json lists only at an earlier viewpoint of the path (OSR 1 there)
    failed = {r.extra["id"] for r, it in zip(refs, items) if it["sr"] == 0.0}
    assert failed == {"1333_363", "4784_794", "4780_237"}
    assert agg["sr"] == pytest.approx(1377 / 1384) and agg["osr"] == 1.0 and agg["rgs"] == 1.0
    stay = [
        {"instr_id": r.instr_id, "trajectory": _traj(r.path[:1]), "predObjId": r.obj_id}
        for r in refs
    ]
    agg, _ = evaluate(stay, refs, cat, "reverie", bboxes=bboxes)
    # no start sees its target; DUET's RGS counts the right id anyway, at_stop does not
    assert agg["sr"] == 0.0 and agg["osr"] == 0.0 and agg["rgs"] == 1.0
    agg, _ = evaluate(stay, refs, cat, "reverie", bboxes=bboxes, rgs="at_stop")
    assert agg["rgs"] == 0.0 and agg["rgspl"] == 0.0
