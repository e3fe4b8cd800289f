"""Evaluation metrics on tiny hand-made graphs, every number worked out by hand in comments.

Graphs (positions in metres, every edge weighted by its Euclidean length):

- line:     a(0,0) - b(2,0) - c(4,0) - d(6,0) - e(8,0)
- square:   p(0,0), q(3,0), r(3,3), s(0,3); edges p-q, q-r, r-s, s-p and the diagonal p-r
            (3*sqrt2 = 4.2426); the expert path p-q-r (6 m) is NOT a shortest path.
- dead end: a(0,0) - b(2,0) - c(4,0), and b - d(2,2) (d a dead end).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.evaluation import metrics as M
from bevbert_jax.evaluation import submission as S
from bevbert_jax.evaluation.evaluate import evaluate
from bevbert_jax.world.scenes import NavGraph

E = math.exp
R2 = math.sqrt(2.0)


def make_graph(scan, nodes, edges):
    ids = list(nodes)
    pos = np.array([[*nodes[v], 0.0] for v in ids], dtype=np.float64)
    e = np.array(
        sorted(
            (min(ids.index(a), ids.index(b)), max(ids.index(a), ids.index(b))) for a, b in edges
        ),
        dtype=np.int64,
    ).reshape(-1, 2)
    w = np.linalg.norm(pos[e[:, 0]] - pos[e[:, 1]], axis=-1)
    return NavGraph(
        scan=scan, ids=ids, positions=pos, heights=np.full(len(ids), 1.5), edges=e, weights=w
    )


LINE = make_graph(
    "line",
    dict(a=(0, 0), b=(2, 0), c=(4, 0), d=(6, 0), e=(8, 0)),
    [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")],
)
SQUARE = make_graph(
    "square",
    dict(p=(0, 0), q=(3, 0), r=(3, 3), s=(0, 3)),
    [("p", "q"), ("q", "r"), ("r", "s"), ("s", "p"), ("p", "r")],
)
DEAD = make_graph(
    "dead", dict(a=(0, 0), b=(2, 0), c=(4, 0), d=(2, 2)), [("a", "b"), ("b", "c"), ("b", "d")]
)
GRAPHS = {"line": LINE, "square": SQUARE, "dead": DEAD}


def ref(iid, scan, path, obj=None):
    return dict(instr_id=iid, scan=scan, path=list(path), obj_id=obj)


def pred(iid, path, obj=None):
    out = {"instr_id": iid, "trajectory": [[v, 0.0, 0.0] for v in path]}
    if obj is not None:
        out["predObjId"] = obj
    return out


def score_one(scan, p, r, spl="shortest"):
    agg, items = evaluate([pred("x", p)], [ref("x", scan, r)], GRAPHS, spl=spl)
    return items[0]


def cls_value(pc, pl_ref, pl_pred):
    epl = pc * pl_ref
    return pc * epl / (epl + abs(epl - pl_pred))


# ---- the straight line, reference a-b-c-d (|R| = 4, goal d at x=6, L = 6) --------------------


def test_line_stops_one_node_short():
    # P = a-b-c: TL 4, NE d(c,d) = 2 < 3 -> SR 1, OSR 1, SPL = 6 / max(4, 6) = 1.
    # cost |x_p - x_r|: rows a,b,c = [0 2 4 6], [2 0 2 4], [4 2 0 2];
    # DTW: D[1] = 0 2 6 12; D[2] = 2 0 2 6; D[3] = 6 2 0 2 -> DTW 2, nDTW = exp(-2 / 12).
    # CLS: nearest predicted node to a,b,c,d = 0,0,0,2 -> PC = (3 + e^(-2/3)) / 4; PL(R) = 6.
    it = score_one("line", "abc", "abcd")
    pc = (3 + E(-2 / 3)) / 4
    assert it["tl"] == pytest.approx(4.0)
    assert it["ne"] == pytest.approx(2.0)
    assert (it["sr"], it["osr"]) == (1.0, 1.0)
    assert it["spl"] == pytest.approx(1.0)
    assert it["dtw"] == pytest.approx(2.0)
    assert it["ndtw"] == pytest.approx(E(-1 / 6))
    assert it["sdtw"] == pytest.approx(E(-1 / 6))
    assert it["cls"] == pytest.approx(cls_value(pc, 6.0, 4.0))
    assert it["cls"] == pytest.approx(0.707, abs=1e-3)  # 0.87835 * 5.2701 / 6.5403


def test_line_overshoots():
    # P = a-b-c-d-e: TL 8, NE 2 -> SR 1, SPL = 6 / 8; last row e = [8 6 4 2]: DTW 2.
    # CLS: every reference node visited -> PC 1, LS = 6 / (6 + |6 - 8|) = 0.75.
    it = score_one("line", "abcde", "abcd")
    assert it["tl"] == pytest.approx(8.0)
    assert it["sr"] == 1.0
    assert it["spl"] == pytest.approx(0.75)
    assert it["ndtw"] == pytest.approx(E(-2 / 12))
    assert it["cls"] == pytest.approx(0.75)


def test_line_stop_at_start():
    # P = a: TL 0, NE 6 -> SR 0 and OSR 0 (never within 3 m), SPL 0, SDTW 0.
    # DTW: one row [0 2 4 6] accumulated: 0+2+4+6 = 12 -> nDTW = exp(-12/12) = e^-1.
    # CLS: PC = (1 + e^(-2/3) + e^(-4/3) + e^(-2)) / 4; PL(P) = 0 -> LS = EPL / 2 EPL = 1/2.
    it = score_one("line", "a", "abcd")
    pc = (1 + E(-2 / 3) + E(-4 / 3) + E(-2)) / 4
    assert (it["tl"], it["ne"], it["sr"], it["osr"], it["spl"]) == (0.0, 6.0, 0.0, 0.0, 0.0)
    assert it["ndtw"] == pytest.approx(E(-1))
    assert it["sdtw"] == 0.0
    assert it["cls"] == pytest.approx(pc / 2)


def test_line_exact_expert():
    it = score_one("line", "abcd", "abcd")
    assert it["tl"] == pytest.approx(6.0) and it["ne"] == 0.0
    for k in ("sr", "osr", "spl", "ndtw", "sdtw", "cls"):
        assert it[k] == pytest.approx(1.0), k


# ---- the square with a diagonal, reference p-q-r (|R| = 3, PL(R) = 6, d(p,r) = 3 sqrt2) ----


def test_square_diagonal_shortcut():
    # P = p-r: TL 3 sqrt2, NE 0 -> SR 1; SPL shortest = 3sqrt2 / 3sqrt2 = 1; expert: L = 6 >= TL
    # -> 1. cost rows p = [0 3 3sqrt2], r = [3sqrt2 3 0]: D[1] = 0 3 7.24, D[2] = 4.24 3 3
    # -> DTW 3, nDTW = exp(-3/9). CLS: q is 3 m from both p and r -> PC = (2 + e^-1) / 3.
    it = score_one("square", "pr", "pqr")
    assert it["tl"] == pytest.approx(3 * R2)
    assert it["sr"] == 1.0 and it["spl"] == pytest.approx(1.0)
    assert score_one("square", "pr", "pqr", spl="expert")["spl"] == pytest.approx(1.0)
    assert it["dtw"] == pytest.approx(3.0)
    assert it["ndtw"] == pytest.approx(E(-1 / 3))
    assert it["cls"] == pytest.approx(cls_value((2 + E(-1)) / 3, 6.0, 3 * R2))
    # PC = 0.78929, EPL = 4.73576, |EPL - 4.24264| = 0.49312, LS = 0.90569 -> CLS 0.71486
    assert it["cls"] == pytest.approx(0.7149, abs=1e-4)


def test_square_following_a_non_shortest_expert():
    # P = p-q-r (the expert path itself): TL 6; SPL shortest = 3sqrt2 / 6 = 1/sqrt2, SPL expert
    # = 6/6 = 1; nDTW 1 (DTW along the diagonal is 0); CLS 1.
    it = score_one("square", "pqr", "pqr")
    assert it["spl"] == pytest.approx(1 / R2)
    assert score_one("square", "pqr", "pqr", spl="expert")["spl"] == pytest.approx(1.0)
    assert it["ndtw"] == 1.0 and it["cls"] == pytest.approx(1.0)


def test_square_three_metres_is_not_success():
    # P = p-s: NE = d(s,r) = 3.0 exactly -> SR 0 (strict <); OSR: min(3sqrt2, 3) = 3 -> 0.
    # d(s,q) = 6. cost rows p = [0 3 3sqrt2], s = [3 6 3]: D[1] = 0 3 7.24; D[2] = 3 6 6 -> DTW 6,
    # nDTW = exp(-6/9). CLS: q and r are 3 m from the path -> PC = (1 + 2e^-1) / 3, PL(P) = 3.
    it = score_one("square", "ps", "pqr")
    assert it["ne"] == 3.0
    assert (it["sr"], it["osr"], it["spl"], it["sdtw"]) == (0.0, 0.0, 0.0, 0.0)
    assert it["ndtw"] == pytest.approx(E(-2 / 3))
    assert it["cls"] == pytest.approx(cls_value((1 + 2 * E(-1)) / 3, 6.0, 3.0))
    assert it["cls"] == pytest.approx(0.5094, abs=1e-4)


def test_square_passes_the_goal_oracle_success():
    # P = p-q-r-s: visits r (OE 0 -> OSR 1) but stops 3 m away (SR 0); TL 9. The extra row s
    # adds d(s,r) = 3 to D[3][3] = 0 -> DTW 3, nDTW = exp(-1/3). CLS: PC 1, LS = 6/(6+3) = 2/3.
    it = score_one("square", "pqrs", "pqr")
    assert (it["sr"], it["osr"], it["oe"]) == (0.0, 1.0, 0.0)
    assert it["tl"] == pytest.approx(9.0)
    assert it["ndtw"] == pytest.approx(E(-1 / 3))
    assert it["cls"] == pytest.approx(2 / 3)


# ---- the dead end, reference a-b-c (|R| = 3, L = 4) ------------------------------------------


def test_dead_end_detour():
    # P = a-b-d-b-c: TL 8, NE 0 -> SR 1, SPL = 4/8. d(d,a) = d(d,c) = 4, d(d,b) = 2.
    # cost rows a [0 2 4], b [2 0 2], d [4 2 4], b [2 0 2], c [4 2 0];
    # D[1] = 0 2 6; D[2] = 2 0 2; D[3] = 6 2 4; D[4] = 8 2 4; D[5] = 12 4 2 -> DTW 2, exp(-2/9).
    # CLS: PC 1, LS = 4 / (4 + |4 - 8|) = 1/2.
    it = score_one("dead", "abdbc", "abc")
    assert it["tl"] == pytest.approx(8.0) and it["ne"] == 0.0
    assert it["spl"] == pytest.approx(0.5)
    assert it["dtw"] == pytest.approx(2.0)
    assert it["ndtw"] == pytest.approx(E(-2 / 9))
    assert it["cls"] == pytest.approx(0.5)


def test_dead_end_stuck():
    # P = a-b-d: NE = d(d,c) = 4 -> SR 0; nearest visited node to c is b (2 m) -> OSR 1; TL 4.
    # D[3] = [6, 2 + min(2,0,6) = 2, 4 + min(0,2,2) = 4] -> DTW 4, nDTW = exp(-4/9).
    # CLS: PC = (2 + e^(-2/3)) / 3; EPL = 4 PC < PL(P) = 4 -> LS = EPL / 4 = PC -> CLS = PC^2.
    it = score_one("dead", "abd", "abc")
    pc = (2 + E(-2 / 3)) / 3
    assert (it["ne"], it["sr"], it["osr"]) == (4.0, 0.0, 1.0)
    assert it["ndtw"] == pytest.approx(E(-4 / 9))
    assert it["cls"] == pytest.approx(pc * pc)


def test_turns_in_place_are_collapsed():
    # repeated entries (turns, a final stop entry) do not change any score
    a = score_one("dead", "abdbc", "abc")
    b = score_one("dead", "aabbddbbcc", "abc")
    assert a == b


# ---- REVERIE on the square: object 7 is visible from r and s; reference p-q-r ----------------


def test_reverie_metrics():
    refs = [ref(f"1_7_{k}", "square", "pqr", 7) for k in range(4)]
    preds = [
        pred("1_7_0", "ps", 7),  # stops at s (sees 7): SR 1; TL 3 <= L -> SPL 1, RGSPL 1
        pred("1_7_1", "pqrs", 8),  # SR 1, TL 9: SPL 3sqrt2/9; wrong object -> RGS 0
        pred("1_7_2", "prq", 7),  # stops at q: SR 0, OSR 1 (r); RGS 1 (object right
        # regardless of the stop): RGSPL = 3sqrt2/(3sqrt2+3)
        pred("1_7_3", "p", 7),
    ]  # never moves: SR 0, OSR 0; RGS 1, RGSPL = L/max(0,L) = 1
    goals = {"square_7": ["r", "s"]}
    agg, items = evaluate(preds, refs, GRAPHS, "reverie", goals=goals)
    sr = [i["sr"] for i in items]
    assert sr == [1.0, 1.0, 0.0, 0.0]
    assert [i["osr"] for i in items] == [1.0, 1.0, 1.0, 0.0]
    assert [i["rgs"] for i in items] == [1.0, 0.0, 1.0, 1.0]
    assert items[0]["ne"] == 3.0  # to the reference goal r
    assert [i["spl"] for i in items] == pytest.approx([1.0, 3 * R2 / 9, 0.0, 0.0])
    assert [i["rgspl"] for i in items] == pytest.approx([1.0, 0.0, 2 - R2, 1.0])
    # TL 3, 9, 3sqrt2 + 3, 0; NE to r: 3, 3, 3, 3sqrt2
    assert agg == pytest.approx(
        dict(
            tl=(15 + 3 * R2) / 4,
            ne=(9 + 3 * R2) / 4,
            sr=0.5,
            osr=0.75,
            spl=(1 + 3 * R2 / 9) / 4,
            rgs=0.75,
            rgspl=(1 + 2 - R2 + 1) / 4,
        )
    )
    assert set(agg) == {"tl", "ne", "sr", "osr", "spl", "rgs", "rgspl"}
    # expert-length SPL: L = 6 -> item 1: 6/9; item 2: RGSPL 6 / (3sqrt2 + 3) = 2 (sqrt2 - 1)
    _, items = evaluate(preds, refs, GRAPHS, "reverie", goals=goals, spl="expert")
    assert [i["spl"] for i in items] == pytest.approx([1.0, 6 / 9, 0.0, 0.0])
    assert items[2]["rgspl"] == pytest.approx(2 * (R2 - 1))
    # rgs="at_stop": the object must also be visible from the stop -> only item 0 (s, id 7)
    agg, items = evaluate(preds, refs, GRAPHS, "reverie", goals=goals, rgs="at_stop")
    assert [i["rgs"] for i in items] == [1.0, 0.0, 0.0, 0.0]
    assert agg["rgspl"] == pytest.approx(1 / 4)


def test_reverie_goals_from_bboxes_need_visible_pos():
    # an object listed with an empty visible_pos does not count as visible from there
    bboxes = {
        "square_s": {"7": {"name": "lamp", "visible_pos": [3], "bbox2d": [[0, 0, 1, 1]]}},
        "square_q": {"7": {"name": "lamp", "visible_pos": [], "bbox2d": []}},
    }
    refs = [ref("1_7_0", "square", "pqr", 7), ref("1_7_1", "square", "pqr", 7)]
    preds = [pred("1_7_0", "ps", 7), pred("1_7_1", "pq", 7)]
    _, items = evaluate(preds, refs, GRAPHS, "reverie", bboxes=bboxes)
    assert [i["sr"] for i in items] == [1.0, 0.0]


# ---- aggregates and the lenient mode ---------------------------------------------------------


def test_aggregate_names_and_means():
    refs = [ref("1_0", "line", "abcd"), ref("2_0", "dead", "abc")]
    preds = [pred("1_0", "abcd"), pred("2_0", "abd")]
    agg, _ = evaluate(preds, refs, GRAPHS)
    assert set(agg) == {"tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls"}
    # TL (6 + 4)/2, NE (0 + 4)/2, SR (1 + 0)/2, OSR (1 + 1)/2, nDTW (1 + e^(-4/9))/2
    assert agg["tl"] == pytest.approx(5.0) and agg["ne"] == pytest.approx(2.0)
    assert agg["sr"] == 0.5 and agg["osr"] == 1.0
    assert agg["ndtw"] == pytest.approx((1 + E(-4 / 9)) / 2)


def test_lenient_counts_bad_entries_as_failures():
    refs = [ref("1_0", "line", "abcd"), ref("2_0", "line", "abcd"), ref("3_0", "line", "abcd")]
    preds = [pred("1_0", "abcd"), pred("2_0", "bcd")]  # 2_0 wrong start, 3_0 missing
    with pytest.raises(DataError):
        evaluate(preds, refs, GRAPHS)
    report = []
    agg, items = evaluate(preds, refs, GRAPHS, lenient=True, report=report)
    assert agg["sr"] == pytest.approx(1 / 3) and agg["ndtw"] == pytest.approx(1 / 3)
    assert agg["tl"] == pytest.approx(6.0) and agg["ne"] == 0.0  # over the valid item only
    assert [i["valid"] for i in items] == [True, False, False]
    assert items[1]["problems"] == ["wrong_start"] and items[2]["problems"] == ["missing"]
    assert items[1]["ne"] is None and items[1]["sr"] == 0.0
    assert sorted((i, k) for i, k, _ in report) == [("2_0", "wrong_start"), ("3_0", "missing")]


def test_every_problem_listed_in_one_error():
    refs = [ref(f"{k}_0", "dead", "abc") for k in range(9)]
    preds = [
        pred("0_0", "abc"),
        pred("1_0", "abc"),
        pred("1_0", "abc"),  # duplicated
        pred("2_0", "abzc"),  # unknown viewpoint z
        pred("3_0", "bc"),  # wrong start
        pred("4_0", "ac"),  # jump a -> c (not adjacent)
        pred("5_0", ""),  # empty trajectory
        pred("99_0", "abc"),  # unknown id
        {"instr_id": "6_0", "trajectory": [[1, 2, 3]]},  # malformed
        pred("7_0", "abc"),
    ]  # 8_0 missing
    with pytest.raises(DataError) as e:
        evaluate(preds, refs, GRAPHS, source="preds.json")
    msg = str(e.value)
    lines = {line.split(" [")[0].strip(): line for line in msg.splitlines()[1:]}
    assert "8_0" in lines["missing instr_id (no prediction for a reference item)"]
    assert "99_0" in lines["unknown instr_id (not in the references)"]
    assert "1_0" in lines["duplicated instr_id"]
    assert "2_0 (z not in scan dead)" in lines["unknown viewpoint"]
    assert "3_0" in lines["trajectory does not start at the start viewpoint"]
    assert "4_0 (step 0: a -> c)" in lines["jump between non-adjacent viewpoints"]
    assert "5_0" in lines["empty trajectory"]
    assert "6_0" in lines["malformed entry"]
    assert msg.startswith("preds.json: 8 instr_id(s) cannot be scored")
    report = []
    agg, items = evaluate(preds, refs, GRAPHS, lenient=True, report=report)
    assert [i["valid"] for i in items] == [True] + [False] * 6 + [True, False]
    assert agg["sr"] == pytest.approx(2 / 9)


def test_reverie_missing_pred_obj_and_dataset_hints():
    refs = [ref("1_7_0", "square", "pqr", 7), ref("1_7_1", "square", "pqr", 7)]
    with pytest.raises(DataError, match=r"no predObjId.*\[1\]: 1_7_1"):
        evaluate(
            [pred("1_7_0", "ps", 7), pred("1_7_1", "ps")],
            refs,
            GRAPHS,
            "reverie",
            goals={"square_7": ["s"]},
        )
    # an R2R file scored as REVERIE, and a REVERIE file scored as R2R
    with pytest.raises(DataError, match=r"no entry has predObjId and ids look like .*R2R"):
        evaluate(
            [pred("1_0", "ps"), pred("1_1", "ps")],
            refs,
            GRAPHS,
            "reverie",
            goals={"square_7": ["s"]},
        )
    with pytest.raises(DataError, match=r"have predObjId .*REVERIE.*dataset reverie"):
        evaluate(
            [pred("1_7_0", "ps", 7), pred("1_7_1", "ps", 7)],
            [ref("1_0", "square", "pqr")],
            GRAPHS,
            "r2r",
        )


def test_wrong_split_hint():
    refs = [ref("1_0", "line", "abcd"), ref("1_1", "line", "abcd")]
    other = {"R2R val_seen": ["5_0", "5_1", "6_0"]}
    with pytest.raises(DataError, match=r"ids match R2R val_seen \(2 of 2\), not R2R val_unseen"):
        evaluate(
            [pred("5_0", "ab"), pred("5_1", "ab")],
            refs,
            GRAPHS,
            split="val_unseen",
            alternatives=lambda: other,
        )


def test_references_without_ground_truth_are_refused():
    with pytest.raises(DataError, match="no goal"):
        evaluate([pred("1_0", "a")], [ref("1_0", "line", "a")], GRAPHS)
    with pytest.raises(DataError, match="objId"):
        evaluate([pred("1_0", "a", 3)], [ref("1_0", "line", "ab")], GRAPHS, "reverie", goals={})


# ---- DTW against an independent plain-python DP; padding and batching -------------------------


def _dtw_reference(dist, p, r):
    d = [[math.inf] * (len(r) + 1) for _ in range(len(p) + 1)]
    d[0][0] = 0.0
    for i in range(1, len(p) + 1):
        for j in range(1, len(r) + 1):
            d[i][j] = dist[p[i - 1]][r[j - 1]] + min(d[i - 1][j], d[i][j - 1], d[i - 1][j - 1])
    return d[len(p)][len(r)]


def test_batched_dtw_matches_plain_dp_on_random_walks():
    rng = np.random.default_rng(0)
    graphs = {"line": LINE, "square": SQUARE, "dead": DEAD}
    table = M.DistanceTable(graphs)
    scans, preds, refs = [], [], []
    for _ in range(200):
        name = rng.choice(list(graphs))
        g = graphs[name]

        def walk(n, g=g):
            path = [int(rng.integers(g.num_nodes))]
            for _ in range(n - 1):
                path.append(int(rng.choice(g.neighbor_indices(path[-1]))))
            return path

        scans.append(table.scan_index[name])
        preds.append(walk(int(rng.integers(1, 12))))
        refs.append(walk(int(rng.integers(1, 8))))
    out = M.navigation_scores(table, np.array(scans), preds, refs, chunk=37)
    for k in range(200):
        dist = graphs[table.scans[scans[k]]].distances
        want = _dtw_reference(dist, preds[k], refs[k])
        assert out["dtw"][k] == pytest.approx(want), k
        tl = sum(dist[a][b] for a, b in itertools.pairwise(preds[k]))
        assert out["tl"][k] == pytest.approx(tl)


# ---- submission files ------------------------------------------------------------------------


def test_expand_path_and_headings():
    # choosing d then c from a walks a-b-d-b-c along shortest paths
    assert S.expand_path(DEAD, ["a", "d", "c", "c"]) == ["a", "b", "d", "b", "c"]
    traj = S.trajectory_from_nodes(DEAD, ["a", "d", "c"], start_heading=1.0)
    # headings clockwise from +y: a->b along +x = pi/2, b->d along +y = 0, d->b = pi, b->c = pi/2
    assert [t[0] for t in traj] == ["a", "b", "d", "b", "c"]
    assert [t[1] for t in traj] == pytest.approx([1.0, math.pi / 2, 0.0, math.pi, math.pi / 2])


def test_write_read_roundtrip(tmp_path):
    p = S.make_prediction(SQUARE, "1_7_0", ["p", "r", "s"], 0.5, pred_obj_id=7)
    path = S.write_predictions(tmp_path / "sub.json", [p], dataset="reverie")
    preds, problems = S.read_predictions(path)
    assert problems == [] and preds[0].pred_obj_id == 7
    assert preds[0].viewpoints == ["p", "r", "s"]
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(DataError, match="predObjId"):
        S.write_predictions(
            tmp_path / "bad.json", [S.Prediction("1_0", [("p", 0, 0)])], dataset="reverie"
        )


def test_parse_accepts_variants_and_reports_malformed():
    data = [
        {"instr_id": "1_0", "trajectory": ["p", ["q", "r"], ["s", 0.1, 0.2]]},
        {"instr_id": "1_1", "trajectory": [["p", 0, 0]], "predObjId": "66"},
        {"instr_id": "1_2", "trajectory": [["p", 0, 0]], "predObjId": True},
        {"trajectory": []},
        "junk",
    ]
    preds, problems = S.parse_predictions(data)
    assert preds[0].viewpoints == ["p", "q", "r", "s"] and preds[0].trajectory[3][2] == 0.2
    assert preds[1].pred_obj_id == 66
    assert [(i, k) for i, k, _ in problems] == [
        ("1_2", "malformed"),
        ("entry 3", "malformed"),
        ("entry 4", "malformed"),
    ]


def test_training_style_predictions_and_rxr_ids():
    # Prediction objects from chosen nodes (a generator, as a validation loop may pass them):
    # choosing d then c flattens to a-b-d-b-c, the dead-end detour above (SPL 4/8)
    refs = [ref("1_0", "dead", "abc")]
    gen = (S.make_prediction(DEAD, "1_0", nodes) for nodes in [["a", "d", "c"]])
    agg, items = evaluate(gen, refs, GRAPHS)
    assert agg["spl"] == pytest.approx(0.5) and items[0]["tl"] == pytest.approx(8.0)
    # an RxR submission keyed by the bare instruction_id matches "{path_id}_{instruction_id}"
    rxr_ref = dict(ref("5_17", "line", "abcd"), extra={"instruction_id": 17})
    entry = {"instruction_id": 17, "trajectory": [[v, 0, 0] for v in "abcd"]}
    agg, items = evaluate([entry], [rxr_ref], GRAPHS, "rxr")
    assert items[0]["instr_id"] == "5_17" and agg["sr"] == 1.0
