"""The authors' candidate directions (scanvp_candview_relangles.json) read and compared with the
graphs': a file made here by the simulator's rule, written from the raw connectivity JSON on its
own (not through Scenes), agrees everywhere; altered copies are caught and named."""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest
from conftest import shared_path

from bevbert_jax.errors import DataError
from bevbert_jax.main import main
from bevbert_jax.world import relangles, scenes

SCANS = ("Pm6F8kyY3z2", "8194nk5LbLH")


def simulator_table(conn_dir, scan: str) -> dict:
    """The file's entries for one scan by MatterSim's rule: a navigable neighbour (included,
    unobstructed) is listed in the view whose centre it is nearest, with its heading and
    elevation from that centre, from camera position to camera position."""
    data = json.loads((conn_dir / f"{scan}_connectivity.json").read_text())
    pos = [np.asarray(d["pose"], float).reshape(4, 4)[:3, 3] for d in data]
    out = {}
    for i, d in enumerate(data):
        if not d["included"]:
            continue
        cands = {}
        for j, free in enumerate(d["unobstructed"]):
            if not free or not data[j]["included"] or j == i:
                continue
            dx, dy, dz = pos[j] - pos[i]
            h, e = math.atan2(dx, dy), math.atan2(dz, math.hypot(dx, dy))
            best = None
            for view in range(36):
                rh = (h - (view % 12) * math.pi / 6 + math.pi) % (2 * math.pi) - math.pi
                re = e - (view // 12 - 1) * math.pi / 6
                dist = math.hypot(rh, re)
                if best is None or dist < best[1]:
                    best = [view, dist, rh, re]
            cands[data[j]["image_id"]] = best
        out[f"{scan}_{d['image_id']}"] = cands
    return out


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    conn = shared_path("matterport", "connectivity")
    d = tmp_path_factory.mktemp("rel")
    for s in SCANS:
        shutil.copy(conn / f"{s}_connectivity.json", d)
    table = {}
    for s in SCANS:
        table.update(simulator_table(d, s))
    return d, table


def _compare(tmp_path, conn, table):
    f = tmp_path / "scanvp_candview_relangles.json"
    f.write_text(json.dumps(table))
    return relangles.compare(relangles.read(f), scenes.Scenes(conn))


def test_the_simulators_rule_agrees_with_the_graphs(sim, tmp_path):
    conn, table = sim
    a = _compare(tmp_path, conn, table)
    assert a.viewpoints == len(table) and a.pairs == sum(len(c) for c in table.values())
    assert a.pairs > 100 and a.same_view == a.pairs
    assert max(a.heading_err) < 1e-6 and max(a.elevation_err) < 1e-6
    assert a.only_file == a.only_graph == a.other_scans == 0 and a.example == ""
    assert "agrees with the graphs' on 100.00 %" in a.summary()


def test_altered_files_are_caught_and_named(sim, tmp_path):
    conn, table = sim
    key = sorted(table)[3]
    cand = sorted(table[key])[0]

    shifted = copy.deepcopy(table)  # the view one heading step on, offsets kept
    v = shifted[key][cand]
    v[0] = (v[0] // 12) * 12 + (v[0] % 12 + 1) % 12
    a = _compare(tmp_path, conn, shifted)
    assert a.same_view == a.pairs - 1
    assert max(a.heading_err) == pytest.approx(30.0, abs=1e-6)
    assert a.example.startswith(f"{key} -> {cand}: view {v[0]}")

    mirrored = copy.deepcopy(table)  # headings mirrored (turning left for right)
    for c in mirrored.values():
        for v in c.values():
            v[0] = (v[0] // 12) * 12 + (12 - v[0] % 12) % 12
            v[2] = -v[2]
    a = _compare(tmp_path, conn, mirrored)
    assert a.same_view < 0.5 * a.pairs and np.median(a.heading_err) > 10

    edited = copy.deepcopy(table)
    edited[key]["not_a_viewpoint"] = [0, 0.0, 0.0, 0.0]
    del edited[key][cand]
    edited["noSuchScan_vp"] = {}
    a = _compare(tmp_path, conn, edited)
    assert (a.only_file, a.only_graph, a.other_scans) == (1, 1, 1)
    s = a.summary()
    assert "1 not edges of the graphs" in s and "1 edges missing from the file" in s


@pytest.mark.parametrize(
    "text, why",
    [
        ("[1, 2]", "expected a JSON object"),
        ('{"scan_vp": {"c": [40, 0, 0, 0]}}', r"scan_vp -> c: expected \[view 0\.\.35"),
        ('{"scan_vp": {"c": [1, 0, "x", 0]}}', "got \\[1, 0, 'x', 0\\]"),
        ('{"novp": {}}', "entry 'novp' is not"),
        ('{"a_b": ', "is not readable JSON"),
    ],
)
def test_bad_files_are_one_line(tmp_path, text, why):
    f = tmp_path / "r.json"
    f.write_text(text)
    with pytest.raises(DataError, match=why):
        relangles.read(f)


def test_check_data_states_the_difference(sim, tmp_path, capsys):
    conn, table = sim
    root = tmp_path / "D"
    ann = root / "datasets/R2R/annotations"
    ann.mkdir(parents=True)
    shutil.copytree(conn, root / "datasets/R2R/connectivity")
    shifted = copy.deepcopy(table)
    key = sorted(shifted)[0]
    cand = sorted(shifted[key])[0]
    shifted[key][cand][0] = (shifted[key][cand][0] + 12) % 36  # one row up or down
    (ann / "scanvp_candview_relangles.json").write_text(json.dumps(shifted))
    main(["check-data", "--config", "configs/r2r_pretrain.py", f"--config.data.root={root}"])
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("candidate directions"))
    assert "scanvp_candview_relangles.json" in line
    n = sum(len(c) for c in table.values())
    assert f"{len(table)} viewpoints, {n} candidates" in out
    assert f"{100 * (n - 1) / n:.2f} %" in out and f"largest: {key} -> {cand}" in out
    assert "the stages use the graphs' directions" in out
