"""Instruction readers on hand-made files of every format, their errors, path checks on a
hand-made graph, REVERIE boxes, and the real R2R / REVERIE files."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.world import instructions as ins
from bevbert_jax.world import scenes

# "walk past the sofa" -> [CLS] walk past the sofa [SEP] (ids = vocab.txt line number - 1)
WALK = [101, 3328, 2627, 1996, 10682, 102]
STOP = [101, 2644, 102]  # "stop": vocab line 2645


def _write_json(path, data, gz=False):
    text = json.dumps(data)
    if gz:
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    return path


def _write_jsonl(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


R2R = [
    {
        "distance": 7.5,
        "scan": "sA",
        "path_id": 12,
        "path": ["a", "b", "c"],
        "heading": 1.5,
        "instructions": ["Walk past the sofa.", "stop"],
    },
    {
        "scan": "sB",
        "path_id": 40,
        "path": ["x"],
        "heading": 0,
        "instructions": ["walk past the sofa"],
    },
]


def test_r2r_one_item_per_instruction(tmp_path):
    items = ins.load_annotations(_write_json(tmp_path / "R2R_x.json", R2R), "r2r")
    assert [it.instr_id for it in items] == ["12_0", "12_1", "40_0"]
    a, b, c = items
    assert a.path_id == "12" and a.scan == "sA" and a.path == ["a", "b", "c"]
    assert a.heading == 1.5 and a.distance == 7.5 and a.obj_id is None
    assert a.instruction == "Walk past the sofa."
    assert a.instr_encoding == WALK[:-1] + [1012, 102]  # "." is vocab line 1013
    assert b.instr_encoding == STOP
    assert c.instr_encoding == WALK and c.distance is None and isinstance(c.heading, float)
    # truncation keeps [SEP] last
    short = ins.read_r2r(tmp_path / "R2R_x.json", max_len=3)
    assert short[0].instr_encoding == [101, 3328, 102]


def test_r2r_enc_and_prevalent(tmp_path):
    recs = [dict(R2R[0], instr_encodings=[[101, 5, 6, 7, 8, 102], [101, 9, 102]])]
    p = _write_json(tmp_path / "R2R_x_enc.json.gz", recs, gz=True)
    enc = ins.load_annotations(p, "r2r_enc", max_len=4)
    assert [it.instr_encoding for it in enc] == [[101, 5, 6, 102], [101, 9, 102]]
    assert ins.load_annotations(p, "prevalent")[0].instr_encoding == [101, 5, 6, 7, 8, 102]
    # r2r ignores stored encodings and tokenizes the text
    assert ins.load_annotations(p, "r2r")[1].instr_encoding == STOP
    # prevalent without encodings tokenizes
    p2 = _write_json(tmp_path / "aug.json", [dict(R2R[1], path_id="aug_7")])
    aug = ins.load_annotations(p2, "prevalent")
    assert aug[0].instr_id == "aug_7_0" and aug[0].instr_encoding == WALK
    with pytest.raises(
        DataError,
        match=r"aug\.json: record 0 \(path_id=aug_7\) lacks "
        r"'instr_encodings'",
    ):
        ins.load_annotations(p2, "r2r_enc")


def test_pretrain_jsonl(tmp_path):
    rows = [
        {
            "instr_id": "6250_2",
            "scan": "sA",
            "path": ["a", "b"],
            "heading": 3.0,
            "instr_encoding": [101, 11, 12, 13, 102],
        },
        {
            "instr_id": "77_5_0",
            "path_id": 77,
            "objId": 5,
            "scan": "sA",
            "path": ["a"],
            "heading": 0.5,
            "instr_encoding": [101, 102],
            "pos_vps": ["a"],
        },
    ]
    items = ins.load_annotations(
        _write_jsonl(tmp_path / "pt.jsonl", rows), "pretrain_jsonl", max_len=3
    )
    assert items[0].instr_id == "6250_2" and items[0].path_id == "6250"
    assert items[0].instr_encoding == [101, 11, 102] and items[0].instruction == ""
    assert items[1].path_id == "77" and items[1].obj_id == 5
    assert items[1].extra == {"pos_vps": ["a"]}


def test_rxr_ids_languages_and_tokenizer(tmp_path):
    rows = [
        {
            "instruction_id": 3,
            "path_id": 9,
            "scan": "sA",
            "path": ["a", "b"],
            "heading": 1.0,
            "instruction": "walk past the sofa",
            "language": "en-US",
            "annotator_id": 4,
            "timed_instruction": [{"word": "walk"}],
        },
        {
            "instruction_id": 8,
            "path_id": 9,
            "scan": "sA",
            "path": ["a", "b"],
            "heading": 1.0,
            "instruction": "\u0906\u0917\u0947",
            "language": "hi-IN",
        },
        {
            "instruction_id": 11,
            "scan": "sB",
            "path": ["x"],
            "heading": 2.0,
            "instruction": "stop",
            "language": "en-IN",
        },
    ]
    p = _write_jsonl(tmp_path / "rxr_val_seen_guide.jsonl", rows)
    with pytest.raises(DataError, match="need a tokenizer"):
        ins.load_annotations(p, "rxr")
    tok = ins.BertTokenizer()
    items = ins.load_annotations(p, "rxr", tokenizer=tok)
    assert [it.instr_id for it in items] == ["9_3", "9_8", "11"]
    assert items[0].instr_encoding == WALK and items[2].instr_encoding == STOP
    assert items[0].extra == {"instruction_id": 3, "language": "en-US", "annotator_id": 4}
    en = ins.load_annotations(p, "rxr", tokenizer=tok, languages=["en"])
    assert [it.instr_id for it in en] == ["9_3", "11"]
    assert [it.instr_id for it in ins.read_rxr(p, tok, languages=["en-IN"])] == ["11"]
    # pre-encoded (the authors' *_enc_xlmr.jsonl) needs no tokenizer
    enc_rows = [dict(rows[0], instr_encoding=[0, 44, 55, 2])]
    enc = ins.load_annotations(_write_jsonl(tmp_path / "e.jsonl", enc_rows), "rxr")
    assert enc[0].instr_encoding == [0, 44, 55, 2]


REVERIE = [
    {
        "id": "1357_66",
        "path_id": 1357,
        "objId": 66,
        "scan": "sA",
        "path": ["a", "b"],
        "heading": 4.59,
        "instructions": ["walk past the sofa", "stop"],
    },
    {
        "id": "1357_70",
        "path_id": 1357,
        "objId": 70,
        "scan": "sA",
        "path": ["a", "c"],
        "heading": 4.59,
        "instructions": ["stop"],
    },
]


def test_reverie_pretraining_lines_name_the_object_in_the_instr_id(tmp_path):
    """The authors' pretrain/REVERIE_{split}_enc.jsonl: no objId key, the target is the middle
    of instr_id (pretrain_src/data/dataset.py splits it so)."""
    line = dict(scan="sA", path=["a", "b"], heading=1.0, instr_encoding=[101, 7, 102])
    rows = [{**line, "instr_id": "4634_215_0", "pos_vps": ["b"]}, {**line, "instr_id": "4634_9_1"}]
    items = ins.load_annotations(_write_jsonl(tmp_path / "r.jsonl", rows), "reverie_jsonl")
    assert [(it.instr_id, it.path_id, it.obj_id) for it in items] == [
        ("4634_215_0", "4634", 215),
        ("4634_9_1", "4634", 9),
    ]
    assert items[0].extra == {"pos_vps": ["b"]}
    for bad, why in (("4634_0", "4634_0"), ("4634_x_0", "4634_x_0")):
        with pytest.raises(
            DataError, match=rf"r2\.jsonl: record 0.*{{path_id}}_{{objId}}_{{k}}.*'{why}'"
        ):
            ins.load_annotations(
                _write_jsonl(tmp_path / "r2.jsonl", [{**line, "instr_id": bad}]), "reverie_jsonl"
            )
    with pytest.raises(DataError, match="'objId' must be an integer, got 'x'"):
        ins.load_annotations(
            _write_jsonl(tmp_path / "r3.jsonl", [{**line, "instr_id": "1_2", "objId": "x"}]),
            "pretrain_jsonl",
        )


def test_reverie_ids_and_objects(tmp_path):
    items = ins.load_annotations(_write_json(tmp_path / "REVERIE_v.json", REVERIE), "reverie")
    assert [it.instr_id for it in items] == ["1357_66_0", "1357_66_1", "1357_70_0"]
    assert [it.obj_id for it in items] == [66, 66, 70]
    assert items[0].path_id == "1357" and items[0].instr_encoding == WALK
    test = [
        {
            "id": "2021",
            "scan": "sB",
            "path": ["x"],
            "heading": 0.6,
            "instructions": ["stop", "walk past the sofa"],
        }
    ]
    t = ins.load_annotations(_write_json(tmp_path / "REVERIE_test.json", test), "reverie")
    assert [(it.instr_id, it.path_id, it.obj_id) for it in t] == [
        ("2021_0", "2021", None),
        ("2021_1", "2021", None),
    ]


def test_split_names(tmp_path):
    (tmp_path / "R2R").mkdir()
    (tmp_path / "REVERIE").mkdir()
    _write_json(tmp_path / "R2R" / "R2R_val_seen.json", R2R)
    _write_json(tmp_path / "REVERIE" / "REVERIE_train.json", REVERIE)
    assert len(ins.load_annotations(tmp_path, "r2r", split="val_seen")) == 3
    assert ins.annotation_path(tmp_path, "reverie", "train").name == "REVERIE_train.json"
    with pytest.raises(DataError, match=r"no r2r file for split 'val_unseeen'.*R2R_val_unseeen"):
        ins.load_annotations(tmp_path, "r2r", split="val_unseeen")
    with pytest.raises(DataError, match="is a folder"):
        ins.load_annotations(tmp_path, "r2r")
    with pytest.raises(DataError, match="unknown dataset 'r3r'; use one of r2r"):
        ins.load_annotations(tmp_path, "r3r", split="train")


def test_bad_files_give_one_line_errors(tmp_path):
    def err(path, dataset, match):
        with pytest.raises(DataError, match=match) as e:
            ins.load_annotations(path, dataset)
        assert "\n" not in str(e.value) and str(path.name) in str(e.value)

    rev = _write_json(tmp_path / "rev.json", REVERIE)
    err(rev, "r2r", "looks like a reverie file, use dataset=reverie")
    r2r = _write_json(tmp_path / "r2r.json", R2R)
    err(r2r, "reverie", "lacks 'id'; looks like a r2r file, use dataset=r2r")
    err(r2r, "pretrain_jsonl", "is a JSON list, not JSON lines")
    jl = _write_jsonl(
        tmp_path / "pt.jsonl",
        [{"instr_id": "1_0", "scan": "s", "path": ["a"], "heading": 0, "instr_encoding": [1]}] * 2,
    )
    err(jl, "r2r", "is a JSON-lines file, not a JSON list; use dataset=pretrain_jsonl")
    broken = tmp_path / "broken.json"
    broken.write_text('[{"scan": "s", "path_id": 1,')
    err(broken, "r2r", r"broken\.json is not valid JSON \(")
    bad_line = tmp_path / "bad.jsonl"
    bad_line.write_text(json.dumps({"instr_id": "1_0"}) + "\n{oops\n")
    err(bad_line, "pretrain_jsonl", r"bad\.jsonl:2 is not valid JSON")
    err(tmp_path / "missing.json", "r2r", "missing.json does not exist")
    obj = _write_json(tmp_path / "obj.json", {"sA_a": {"1": {"visible_pos": []}}})
    err(obj, "reverie", "holds a JSON object.*use load_bboxes")
    heading = _write_json(tmp_path / "heading.json", [dict(R2R[0], heading="east")])
    err(heading, "r2r", r"record 0 \(path_id=12\): 'heading' must be a number")
    path = _write_json(tmp_path / "path.json", [dict(R2R[0], path=[])])
    err(path, "r2r", "'path' must be a non-empty list")
    dup = _write_json(tmp_path / "dup.json", [R2R[0], R2R[0]])
    err(dup, "r2r", "instruction id 12_0 occurs twice")
    enc = _write_json(tmp_path / "enc.json", [dict(R2R[0], instr_encodings=[[1]])])
    err(enc, "r2r_enc", "one encoding per instruction")


# ---- path checks -----------------------------------------------------------------------------


@pytest.fixture
def line_graph(tmp_path):
    """Scan 'sA': a - b - c - d on a line, 1 m apart; 'e' excluded."""
    ids = ["a", "b", "c", "d", "e"]
    pos = np.array([[0, 0, 1.5], [0, 1, 1.5], [0, 2, 1.5], [0, 3, 1.5], [5, 5, 1.5]])
    conn = scenes.to_connectivity(ids, pos, [(0, 1), (1, 2), (2, 3), (3, 4)])
    conn[4]["included"] = False
    d = tmp_path / "conn"
    d.mkdir()
    (d / "sA_connectivity.json").write_text(json.dumps(conn))
    return scenes.Scenes(d)


def _item(iid, path, scan="sA"):
    return ins.InstrItem(iid, iid.split("_")[0], scan, path, 0.0, "", [101, 102])


def test_check_paths_reports_every_bad_step(line_graph):
    items = [
        _item("1_0", ["a", "b", "c", "d"]),
        _item("2_0", ["a", "c", "d"]),
        _item("2_1", ["a", "c", "d"]),
        _item("3_0", ["a", "b", "e"]),
        _item("4_0", ["a"], scan="zzz"),
        _item("5_0", ["d", "c", "a", "b"]),
    ]
    bad = ins.check_paths(items, line_graph)
    assert bad == [
        ("2_0", 0, "a", "c"),
        ("2_1", 0, "a", "c"),
        ("3_0", 2, "e", "e"),
        ("4_0", -1, "zzz", ""),
        ("5_0", 1, "c", "a"),
    ]
    assert bad[0].instr_id == "2_0" and bad[0].step == 0
    assert ins.check_paths(items[:1], line_graph, strict=True) == []
    with pytest.raises(
        DataError,
        match=r"5 path steps are not graph edges: 2_0 step 0: a -> c;"
        r".*3_0 step 2: e not a node.*unknown scan zzz",
    ):
        ins.check_paths(items, line_graph, strict=True)


# ---- REVERIE boxes ---------------------------------------------------------------------------


def test_load_bboxes_and_object_viewpoints(tmp_path):
    boxes = {
        "sA_a": {
            "66": {
                "name": "coffee table",
                "visible_pos": [3, 4],
                "bbox2d": [[1, 2, 3, 4], [5, 6, 7, 8]],
            },
            "70": {"name": "lamp", "visible_pos": [], "bbox2d": []},
        },
        "sA_b": {"66": {"name": "coffee table", "visible_pos": [15], "bbox2d": [[0, 0, 9, 9]]}},
        "sB_x": {},
    }
    for gz in (False, True):
        p = _write_json(tmp_path / ("BBoxes.json" + (".gz" if gz else "")), boxes, gz=gz)
        assert ins.load_bboxes(p) == boxes
    assert ins.object_viewpoints(boxes) == {"sA_66": ["a", "b"]}
    bad = _write_json(tmp_path / "b2.json", [1, 2])
    with pytest.raises(DataError, match="b2.json holds a JSON list"):
        ins.load_bboxes(bad)
    with pytest.raises(DataError, match="BBoxes.json.gz.* do not exist"):
        ins.load_bboxes(tmp_path / "nope" / "BBoxes.json.gz")


# ---- real data -------------------------------------------------------------------------------

R2R_COUNTS = {"train": 14039, "val_seen": 1021, "val_unseen": 2349, "test": 4173}


@pytest.fixture(scope="module")
def r2r_real():
    from conftest import shared_path

    root = shared_path()
    return root, {s: ins.load_annotations(root, "r2r", split=s) for s in R2R_COUNTS}


def test_real_r2r_counts_ids_and_paths(r2r_real):
    from conftest import shared_path

    root, splits = r2r_real
    for split, n in R2R_COUNTS.items():
        items = splits[split]
        assert len(items) == n, split
        assert len({it.instr_id for it in items}) == n, split
        assert all(
            it.instr_encoding[0] == 101
            and it.instr_encoding[-1] == 102
            and len(it.instr_encoding) <= 80
            for it in items
        )
    cat = scenes.Scenes(shared_path("matterport", "connectivity"))
    bad = ins.check_paths(
        [it for s in ("train", "val_seen", "val_unseen") for it in splits[s]], cat
    )
    assert bad == [], f"{len(bad)} bad steps, e.g. {bad[:5]}"
    # the test split holds start viewpoints only; they must be graph nodes
    assert ins.check_paths(splits["test"], cat) == []
    first = splits["train"][0]
    assert first.instr_id == "6250_0" and first.scan == "VLzqgDo317F" and first.distance == 11.66


def test_real_reverie_and_bboxes(shared_data):
    from conftest import shared_path

    root = shared_path()
    cat = scenes.Scenes(shared_path("matterport", "connectivity"))
    counts = {}
    for split in ("train", "val_seen", "val_unseen", "test"):
        items = ins.load_annotations(root, "reverie", split=split)
        assert len({it.instr_id for it in items}) == len(items)
        counts[split] = len(items)
        if split != "test":
            assert all(it.obj_id is not None for it in items)
        bad = ins.check_paths(items, cat)
        assert bad == [], f"REVERIE {split}: {len(bad)} bad steps, e.g. {bad[:5]}"
    assert counts == {"train": 10290, "val_seen": 1384, "val_unseen": 3433, "test": 6144}
    boxes = ins.load_bboxes(shared_data("REVERIE", "BBoxes.json.gz"))
    assert len(boxes) == 10567
    assert sum(len(v) for v in boxes.values()) == 38293
    # every val_seen target object is visible from somewhere in its scan
    seen = ins.load_annotations(root, "reverie", split="val_seen")
    obj_vps = ins.object_viewpoints(boxes)
    assert all(f"{it.scan}_{it.obj_id}" in obj_vps for it in seen)
