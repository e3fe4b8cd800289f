"""``bevbert-jax evaluate`` end to end on a tiny data root built from the hand-made graphs."""

from __future__ import annotations

import json

import pytest
from test_evaluation import DEAD, LINE, SQUARE

from bevbert_jax import main
from bevbert_jax.world.scenes import to_connectivity


@pytest.fixture
def root(tmp_path):
    conn = tmp_path / "connectivity"
    conn.mkdir()
    for g in (LINE, SQUARE, DEAD):
        data = to_connectivity(g.ids, g.positions, [tuple(e) for e in g.edges])
        (conn / f"{g.scan}_connectivity.json").write_text(json.dumps(data))
    (tmp_path / "R2R").mkdir()
    rec = lambda pid, scan, path, n: dict(
        path_id=pid,
        scan=scan,
        path=list(path),
        heading=0.0,
        instructions=[f"walk {k}" for k in range(n)],
    )
    (tmp_path / "R2R" / "R2R_val_seen.json").write_text(
        json.dumps([rec(1, "line", "abcd", 2), rec(2, "dead", "abc", 1)])
    )
    (tmp_path / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([rec(7, "square", "pqr", 2)]))
    (tmp_path / "REVERIE").mkdir()
    (tmp_path / "REVERIE" / "REVERIE_val_seen.json").write_text(
        json.dumps(
            [
                dict(
                    id="7_9",
                    path_id=7,
                    objId=9,
                    scan="square",
                    path=list("pqr"),
                    heading=0.0,
                    instructions=["find the lamp"],
                )
            ]
        )
    )
    (tmp_path / "REVERIE" / "BBoxes.json").write_text(
        json.dumps(
            {
                "square_r": {"9": {"name": "lamp", "visible_pos": [13], "bbox2d": [[1, 2, 3, 4]]}},
                "square_q": {"9": {"name": "lamp", "visible_pos": [], "bbox2d": []}},
            }
        )
    )
    return tmp_path


def _write(path, entries):
    path.write_text(json.dumps(entries))
    return str(path)


def _entry(iid, vps, obj=None):
    e = {"instr_id": iid, "trajectory": [[v, 0.0, 0.0] for v in vps]}
    if obj is not None:
        e["predObjId"] = obj
    return e


def _run(root, *args):
    return main.main(["evaluate", *args, f"--config.data.root={root}"])


def test_r2r_scores_written_and_printed(root, tmp_path, capsys):
    preds = _write(
        tmp_path / "p.json", [_entry("1_0", "abcd"), _entry("1_1", "abc"), _entry("2_0", "abdbc")]
    )
    out = tmp_path / "out" / "scores.json"
    assert (
        _run(
            root,
            "--predictions",
            preds,
            "--dataset",
            "r2r",
            "--split",
            "val_seen",
            "--out",
            str(out),
        )
        == 0
    )
    s = json.loads(out.read_text())
    # SR 1, 1, 1; SPL 1, 1 (TL 4 <= 6), 4/8 -> 2.5/3; TL (6 + 4 + 8)/3 = 6
    assert s["aggregate"]["sr"] == 1.0
    assert s["aggregate"]["spl"] == pytest.approx(2.5 / 3)
    assert s["aggregate"]["tl"] == pytest.approx(6.0)
    assert [i["instr_id"] for i in s["items"]] == ["1_0", "1_1", "2_0"]
    assert s["split"] == "val_seen" and s["num_valid"] == 3
    assert not list(out.parent.glob("*.tmp"))
    text = capsys.readouterr().out
    assert "SPL" in text and "83.33 %" in text and "NDTW" in text


def test_expert_spl_from_the_config(root, tmp_path):
    preds = _write(tmp_path / "p.json", [_entry("7_0", "pqr"), _entry("7_1", "pqr")])
    assert _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "val_unseen") == 0
    s = json.loads((tmp_path / "p.json.scores.json").read_text())
    assert s["aggregate"]["spl"] == pytest.approx(2**-0.5)  # 3sqrt2 / 6
    assert (
        _run(
            root,
            "--predictions",
            preds,
            "--dataset",
            "r2r",
            "--split",
            "val_unseen",
            "--config.eval.spl=expert",
        )
        == 0
    )
    s = json.loads((tmp_path / "p.json.scores.json").read_text())
    assert s["aggregate"]["spl"] == 1.0 and s["spl"] == "expert"


def test_wrong_split_says_which_it_looks_like(root, tmp_path, capsys):
    preds = _write(
        tmp_path / "p.json", [_entry("1_0", "abcd"), _entry("1_1", "abcd"), _entry("2_0", "abc")]
    )
    assert _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "val_unseen") == 2
    err = capsys.readouterr().err
    assert (
        "hint: the ids match R2R val_seen (R2R_val_seen.json) (3 of 3), not R2R val_unseen (0 of 3)"
    ) in err
    assert not (tmp_path / "p.json.scores.json").exists()


def test_lenient_lists_what_it_counted_as_failures(root, tmp_path, capsys):
    preds = _write(
        tmp_path / "p.json", [_entry("1_0", "abcd"), _entry("1_1", "ad"), _entry("5_5", "abc")]
    )
    assert _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "val_seen") == 2
    err = capsys.readouterr().err
    assert "1_1 (step 0: a -> d)" in err and "5_5" in err and "2_0" in err
    assert (
        _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "val_seen", "--lenient")
        == 0
    )
    s = json.loads((tmp_path / "p.json.scores.json").read_text())
    assert s["aggregate"]["sr"] == pytest.approx(1 / 3)
    assert s["problems"] == {"missing": ["2_0"], "unknown_id": ["5_5"], "not_adjacent": ["1_1"]}
    assert "jump between non-adjacent viewpoints [1]: 1_1" in capsys.readouterr().out


def test_reverie_with_bboxes_under_the_root(root, tmp_path):
    preds = _write(tmp_path / "p.json", [_entry("7_9_0", "pqr", obj=9)])
    assert _run(root, "--predictions", preds, "--dataset", "reverie", "--split", "val_seen") == 0
    s = json.loads((tmp_path / "p.json.scores.json").read_text())
    assert set(s["aggregate"]) == {"tl", "ne", "sr", "osr", "spl", "rgs", "rgspl"}
    assert s["aggregate"]["sr"] == 1.0 and s["aggregate"]["rgs"] == 1.0
    # the same file scored as R2R: ids and predObjId say REVERIE
    assert _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "val_seen") == 2


def test_missing_split_and_annotations(root, tmp_path, capsys):
    preds = _write(tmp_path / "p.json", [_entry("1_0", "abcd")])
    assert _run(root, "--predictions", preds, "--dataset", "r2r") == 2
    assert "--split" in capsys.readouterr().err
    assert _run(root, "--predictions", preds, "--dataset", "r2r", "--split", "test") == 2
    err = capsys.readouterr().err
    assert "test annotations: not found" in err and "R2R/R2R_test.json" in err
    assert "check-data" in err


def test_out_that_is_an_input_is_refused(root, tmp_path, capsys):
    # issue 10.1: --out equal to --predictions / --annotations (also through a link) used to
    # overwrite the input with the scores and exit 0
    entries = [_entry("1_0", "abcd"), _entry("1_1", "abc"), _entry("2_0", "abdbc")]
    preds = _write(tmp_path / "p.json", entries)
    before = (tmp_path / "p.json").read_bytes()
    ann = root / "R2R" / "R2R_val_seen.json"
    ann_before = ann.read_bytes()
    link = tmp_path / "link.json"
    link.symlink_to(tmp_path / "p.json")
    for out, flag in (
        (preds, "--predictions"),
        (str(link), "--predictions"),
        (str(ann), "--annotations"),
    ):
        assert (
            _run(
                root,
                "--predictions",
                preds,
                "--dataset",
                "r2r",
                "--split",
                "val_seen",
                "--out",
                out,
            )
            == 2
        )
        err = capsys.readouterr().err
        assert f"is the {flag} file" in err and "pass another --out" in err
        assert len(err.strip().splitlines()) == 1
    assert (
        _run(
            root,
            "--predictions",
            preds,
            "--dataset",
            "r2r",
            "--annotations",
            str(ann),
            "--out",
            str(ann),
        )
        == 2
    )
    assert "is the --annotations file" in capsys.readouterr().err
    assert (tmp_path / "p.json").read_bytes() == before and ann.read_bytes() == ann_before
    assert (
        _run(
            root,
            "--predictions",
            preds,
            "--dataset",
            "r2r",
            "--split",
            "val_seen",
            "--out",
            str(tmp_path),
        )
        == 2
    )
    assert "is a folder" in capsys.readouterr().err
