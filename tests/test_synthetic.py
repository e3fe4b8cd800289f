"""Synthetic world: determinism, graphs, real formats, validation, atomic writing, CLI."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from bevbert_jax import synthetic
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.main import main
from bevbert_jax.world import instructions, observations, scenes
from bevbert_jax.world.tokenizers import BertTokenizer

TINY = [
    "world.train_houses=2",
    "world.val_seen_houses=1",
    "world.val_unseen_houses=1",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=6",
    "world.val_paths_per_house=3",
    "world.reverie_paths_per_house=3",
    "world.reverie_val_paths_per_house=2",
    "world.instructions_per_path=2",
    "world.val_instructions_per_path=2",
    "model.grid_feat_dim=16",
    "model.view_feat_dim=8",
]


def tiny_cfg(*extra):
    return config_lib.load_config("synthetic", [*TINY, *extra])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic") / "world"
    manifest = synthetic.make_world(tiny_cfg(), out, progress=False, log=None)
    return out, manifest


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_two_worker_processes_write_the_same_world(world, tmp_path):
    """Houses rendered in 2 spawned processes (make-world's default on 2 cores; the demo's
    for a world of 8 houses or more): the same files, byte for byte, as in-process."""
    out, manifest = world
    two = synthetic.make_world(tiny_cfg(), tmp_path / "w2", workers=2, progress=False, log=None)
    a, b = _files(out), _files(tmp_path / "w2")
    assert sorted(a) == sorted(b) and len(a) > 10
    assert [k for k in a if a[k] != b[k]] == ["world.json"]  # its generation_seconds
    manifest, two = dict(manifest), dict(two)
    assert manifest.pop("generation_seconds") >= 0 and two.pop("generation_seconds") >= 0
    assert manifest == two


def test_workers_that_stop_leave_the_other_houses_to_this_process(world, tmp_path, monkeypatch):
    """A pool whose workers die (as when spawn cannot re-import the caller's script) after the
    first house: the rest are rendered in-process, into the same world."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    class Broken:  # the first house done, then every worker gone
        def __init__(self, *a, **k):
            self.n = 0

        def submit(self, fn, *args):
            f = Future()
            if self.n == 0:
                f.set_result(fn(*args))
            else:
                f.set_exception(BrokenProcessPool("a worker died"))
            self.n += 1
            return f

        def shutdown(self, **k):
            pass

    monkeypatch.setattr(synthetic.generate, "ProcessPoolExecutor", Broken)
    synthetic.make_world(tiny_cfg(), tmp_path / "w2", workers=2, progress=False, log=None)
    a, b = _files(world[0]), _files(tmp_path / "w2")
    assert sorted(a) == sorted(b) and [k for k in a if a[k] != b[k]] == ["world.json"]


def test_a_missing_world_of_8_houses_or_more_is_made_by_two_workers(monkeypatch, tmp_path):
    """``prepare.ensure_world`` (pretrain, finetune, demo): the default world (30 houses) in 2
    processes on 2 cores; a smaller one in this process (spawning costs more than it saves)."""
    from bevbert_jax import prepare

    seen = []
    monkeypatch.setattr(
        synthetic.generate, "make_world", lambda cfg, root, **kw: seen.append(kw["workers"])
    )
    for extra in ([], TINY):
        cfg = config_lib.load_config("synthetic", [*extra, f"data.root={tmp_path / 'w'}"])
        prepare.ensure_world(cfg, progress=False, say=lambda m: None)
    assert seen == [min(2, os.cpu_count() or 1), 1]


def test_feature_dims_follow_the_model():
    c = tiny_cfg()
    assert c.world.grid_feat_dim == c.data.grid_feat_dim == c.model.grid_feat_dim == 16
    assert c.world.view_feat_dim == c.model.view_feat_dim == 8


def test_house_depends_only_on_seed_and_index():
    a = synthetic.process_house(tiny_cfg().world, 1, ("train",))
    b = synthetic.process_house(tiny_cfg("world.train_houses=7").world, 1, ("train",))
    c = synthetic.process_house(tiny_cfg("world.seed=3").world, 1, ("train",))
    assert a["floorplan"] == b["floorplan"]
    assert a["r2r"] == b["r2r"] and a["reverie"] == b["reverie"]
    for x, y in zip(a["arrays"], b["arrays"]):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert a["floorplan"]["rooms"] != c["floorplan"]["rooms"]


def test_world_is_deterministic(world, tmp_path):
    out, _ = world
    again = tmp_path / "again"
    synthetic.make_world(tiny_cfg(), again, progress=False, log=None)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        if f.name in ("world.json", "manifest.json"):
            continue
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_graphs_connected_edges_in_range(world):
    out, manifest = world
    cfg = tiny_cfg().world
    for scan in scenes.list_scans(out / "connectivity"):
        g = scenes.load_graph(out / "connectivity", scan)
        n = g.num_nodes
        adj = csr_matrix((np.ones(len(g.edges)), (g.edges[:, 0], g.edges[:, 1])), shape=(n, n))
        assert connected_components(adj, directed=False)[0] == 1
        assert g.weights.max() <= cfg.max_edge_length + 1e-6
        assert g.weights.min() >= 0.6 * cfg.viewpoint_spacing - 1e-6
        # no edge passes through a wall: sample every 2 cm against the wall footprints
        house = synthetic.load_floorplan(out, scan)
        walls = house.walls[house.walls[:, 2] < 0.5]
        for (a, b), w in zip(g.edges, g.weights):
            t = np.linspace(0, 1, max(2, int(w / 0.02)))[:, None]
            p = g.positions[a, :2] * (1 - t) + g.positions[b, :2] * t
            inside = (
                (p[:, None, 0] > walls[None, :, 0])
                & (p[:, None, 0] < walls[None, :, 3])
                & (p[:, None, 1] > walls[None, :, 1])
                & (p[:, None, 1] < walls[None, :, 4])
            )
            assert not inside.any(), f"{scan}: edge {a}-{b} crosses a wall"
        # viewpoints stand inside their rooms
        for pos, room in zip(house.vp_pos, house.vp_room):
            x0, y0, x1, y1 = house.rooms[room].inner
            assert x0 < pos[0] < x1 and y0 < pos[1] < y1


def test_files_in_the_real_formats(world):
    out, manifest = world
    words, bert = set(), BertTokenizer()
    cat = scenes.Scenes(out / "connectivity")
    assert manifest["splits"]["val_seen"][0] in manifest["splits"]["train"]
    assert not set(manifest["splits"]["val_unseen"]) & set(manifest["splits"]["train"])
    for split in synthetic.SPLITS:
        recs = json.loads((out / "R2R" / f"R2R_{split}.json").read_text())
        assert recs
        for r in recs:
            assert set(r) == {"distance", "scan", "path_id", "path", "heading", "instructions"}
            assert isinstance(r["path_id"], int) and 0 <= r["heading"] < 2 * np.pi
            g = cat[r["scan"]]
            assert 3 <= len(r["path"]) - 1 <= 7
            assert r["path"] == g.shortest_path(r["path"][0], r["path"][-1])
            assert r["distance"] == pytest.approx(g.path_length(r["path"]), abs=0.01)
        items = instructions.load_annotations(out / "R2R" / f"R2R_{split}.json", "r2r")
        assert not instructions.check_paths(items, cat)
        enc = instructions.load_annotations(out, "r2r_enc", split=split)
        pre = instructions.load_annotations(out, "pretrain_jsonl", split=split)
        assert [i.instr_encoding for i in enc] == [i.instr_encoding for i in pre]
        assert [i.instr_id for i in items] == [i.instr_id for i in pre]
        # data.vocab='corpus': the _enc ids are those of the world's own vocab.txt, which
        # holds every piece BERT cuts the world's instructions into and nothing else
        lines = (out / "vocab.txt").read_text().splitlines()
        for it in pre:
            pieces = bert.tokenize(it.instruction)
            assert [lines[i] for i in it.instr_encoding] == ["[CLS]", *pieces, "[SEP]"]
        words.update(lines[i] for it in pre for i in it.instr_encoding)
    bboxes = instructions.load_bboxes(out / "REVERIE" / "BBoxes.json")
    for split in synthetic.SPLITS:
        rev = instructions.load_annotations(out, "reverie", split=split)
        words.update(p for it in rev for p in bert.tokenize(it.instruction))
        assert rev and not instructions.check_paths(rev, cat)
        for it in rev:
            # the target object is visible from the goal viewpoint
            assert str(it.obj_id) in bboxes[f"{it.scan}_{it.path[-1]}"]
    assert set((out / "vocab.txt").read_text().splitlines()) == words | {"[PAD]", "[UNK]", "[MASK]"}
    store = observations.open_store(out / "observations")
    assert len(store) == manifest["counts"]["viewpoints"]
    scan = manifest["splits"]["train"][0]
    g = cat[scan]
    obs = store.get(scan, g.ids[0])
    assert obs["grid_feats"].shape == (12, 14, 14, 16)
    assert obs["view_feats"].shape == (36, 8)
    assert obs["depth"].shape == (12, 14, 14) and obs["depth"].min() > 0
    assert obs["semantics"].dtype == np.uint8 and 1 <= obs["semantics"].min()
    assert obs["semantics"].max() <= 40


@pytest.mark.parametrize(
    "override,needle",
    [
        (["world.rooms_max=12", "world.house_max_length=12"], "do not fit"),
        (["world.max_viewpoints=0"], "zero viewpoints"),
        (["world.path_min_edges=90"], "path_min_edges"),
        (["world.val_seen_houses=5", "world.train_houses=2"], "val_seen reuses"),
        (["world.max_edge_length=1.0"], "max_edge_length"),
    ],
)
def test_impossible_configs_fail_validation(override, needle):
    with pytest.raises(ConfigError, match=needle):
        config_lib.load_config("synthetic", override)


def test_path_length_beyond_the_graph_says_what_to_change():
    wc = tiny_cfg("world.path_min_edges=40", "world.path_max_edges=45").world
    with pytest.raises(ConfigError, match="lower world.path_min_edges"):
        synthetic.process_house(wc, 0, ("train",))


def test_interrupted_world_leaves_nothing(tmp_path, monkeypatch):
    real = synthetic.process_house
    calls = []

    def flaky(wc, index, splits):
        calls.append(index)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(wc, index, splits)

    monkeypatch.setattr(synthetic.generate, "process_house", flaky)
    out = tmp_path / "w"
    with pytest.raises(KeyboardInterrupt):
        synthetic.make_world(tiny_cfg(), out, progress=False, log=None)
    assert list(tmp_path.iterdir()) == []


def test_existing_world_needs_overwrite(world):
    out, _ = world
    with pytest.raises(DataError, match="--overwrite"):
        synthetic.make_world(tiny_cfg(), out, progress=False, log=None)


def test_cli_make_and_show_world(tmp_path):
    out = tmp_path / "w"
    args = [
        "make-world",
        "--config",
        "configs/synthetic.py",
        "--world",
        str(out),
        "--workers",
        "1",
        "--no-progress",
        *(f"--config.{o}" for o in TINY),
        "--config.world.train_houses=1",
        "--config.world.val_seen_houses=0",
        "--config.world.val_unseen_houses=0",
    ]
    assert main(args) == 0
    manifest = json.loads((out / "world.json").read_text())
    assert manifest["counts"]["houses"] == 1 and manifest["seed"] == 0
    png = tmp_path / "house.png"
    assert main(["show-world", "--world", str(out), "--scan", "syn0000", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["show-world", "--world", str(out), "--scan", "nope", "--out", str(png)]) == 2
    assert (
        main(["make-world", "--world", str(tmp_path / "x"), "--config.world.max_viewpoints=0"]) == 2
    )
    assert not Path(tmp_path / "x").exists()
