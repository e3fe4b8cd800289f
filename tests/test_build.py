"""Offline map builder: a tiny hand-made world, hand-checked metric maps, interrupt + resume.

World: the graph of tests/test_topo.py (A..G) and an array store with 16-d features. Node A
sees only through view 12 (heading 0), at a planar depth of 1.2 m, with grid feature value =
image column; every other node has random depth and features.
"""

import json
import math
import pickle

import numpy as np
import pytest

from bevbert_jax import batch, geometry
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps import build, dataset, metric
from bevbert_jax.maps.topo import TopoMap, topo_kwargs
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import observations, scenes
from bevbert_jax.world.instructions import InstrItem

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
D = 16  # tiny config: view_feat_dim = grid_feat_dim = 16
CHAIR = 3  # mpcat40 index of 'chair' -> MSI label 2


def _config(**kw):
    return config_lib.load_config("tiny", {"maps.kappa": "1", **kw})


def _observations(rng):
    obs = {}
    for i, vp in enumerate(IDS):
        depth = rng.uniform(0.3, 4.0, (12, 14, 14)).astype(np.float32)
        grid = rng.standard_normal((12, 14, 14, D)).astype(np.float16)
        sem = rng.integers(0, 42, (12, 14, 14)).astype(np.uint8)
        if vp == "A":
            depth[:] = 0.0
            depth[0] = 1.2  # view 12 looks north (heading 0)
            grid[:] = 0
            grid[0] = np.arange(14, dtype=np.float16)[None, :, None]  # value = image column
            sem[:] = 0
            sem[0, :, :7] = CHAIR
        view = np.full((36, D), i, np.float16) + np.arange(36, dtype=np.float16)[:, None] / 64
        obs[("toy", vp)] = dict(view_feats=view, grid_feats=grid, depth=depth, semantics=sem)
    return obs


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    conn = root / "connectivity"
    conn.mkdir()
    data = scenes.to_connectivity(IDS, np.array(POS, float), EDGES)
    (conn / "toy_connectivity.json").write_text(json.dumps(data))
    obs = _observations(np.random.default_rng(0))
    fields = {f: (a.shape, a.dtype) for f, a in obs[("toy", "A")].items()}
    with observations.ArrayStoreWriter(root / "observations", fields, shard_size=3) as w:
        for (scan, vp), arrays in obs.items():
            w.add(scan, vp, **arrays)
    items = [
        InstrItem("1_0", "1", "toy", ["A", "B", "C"], 0.0, "", [101, 2000, 2001, 102]),
        InstrItem("2_0", "2", "toy", ["D", "A"], math.pi / 2, "", [101, 3000, 102]),
        InstrItem("1_1", "1", "toy", ["A", "B", "C"], 0.0, "", [101, 2002, 102]),
    ]
    return dict(
        root=root,
        conn=conn,
        obs=obs,
        items=items,
        store=observations.open_store(root / "observations"),
    )


def _inputs(world, store=None, items=None, conn=None):
    return inputs_lib.Inputs(
        items or world["items"],
        scenes.Scenes(conn or world["conn"]),
        store if store is not None else world["store"],
        dict(observations=str(world["root"] / "observations")),
    )


@pytest.fixture(scope="module")
def built(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "train"
    cfg = _config()
    manifest = build.build_maps(cfg, out, inputs=_inputs(world), shard_size=2, progress=False)
    return cfg, out, manifest


@pytest.fixture(scope="module")
def built_unfinished(world, tmp_path_factory):
    """The same build with ``maps.metric_in_records=False``: the loader averages the grids."""
    out = tmp_path_factory.mktemp("maps_unfinished") / "train"
    cfg = _config(**{"maps.metric_in_records": "False"})
    manifest = build.build_maps(cfg, out, inputs=_inputs(world), shard_size=2, progress=False)
    return cfg, out, manifest


def test_plan_shares_records_between_instructions(world):
    plan = build.make_plan(world["items"])
    assert len(plan.paths) == 2 and len(plan.records) == 5
    # (instruction, record, t, L): 1_1 reuses the records of 1_0
    assert plan.samples.tolist() == [
        [0, 0, 0, 3],
        [0, 1, 1, 3],
        [0, 2, 2, 3],
        [1, 3, 0, 2],
        [1, 4, 1, 2],
        [2, 0, 0, 3],
        [2, 1, 1, 3],
        [2, 2, 2, 3],
    ]


def test_manifest_and_layout(built):
    cfg, out, m = built
    assert m["complete"] and m["num_records"] == 5 and m["num_samples"] == 8
    assert m["num_shards"] == 3 and [s["num_records"] for s in m["shards"]] == [2, 2, 1]
    assert sorted(p.name for p in out.glob("records-*")) == [
        "records-00000.array_record",
        "records-00001.array_record",
        "records-00002.array_record",
    ]
    assert not list(out.glob("*.tmp"))


def test_samples_match_the_batch_spec(built):
    cfg, out, _ = built
    ds = dataset.open_maps(out)
    assert len(ds) == 8
    spec = batch.batch_spec(cfg, tasks=("hsap", "msi"))
    for i in range(len(ds)):
        x = ds[i]
        missing = set(spec) - set(x)
        assert missing == {"msi_cells"}  # the random MSI mask is the task builder's
        for k, v in x.items():
            assert v.shape == spec[k].shape and v.dtype == spec[k].dtype, k
    x = ds[5]  # 1_1 at t = 0
    assert x["txt_ids"][:4].tolist() == [101, 2002, 102, 0] and x["txt_mask"].sum() == 3
    assert ds.meta(5)["instr_id"] == "1_1" and ds.meta(5)["vps"] == ["A"]


def test_topo_fields_round_trip(built, world):
    cfg, out, _ = built
    ds = dataset.open_maps(out)
    graph = scenes.load_graph(world["conn"], "toy")
    x = ds[2]  # 1_0 at C
    ref = TopoMap.from_path(graph, ["A", "B", "C"], 2, 0.0, **topo_kwargs(cfg))
    for k, v in ref.arrays().items():
        np.testing.assert_allclose(x[k], v, atol=1e-6, err_msg=k)
    for k, v in ref.pano_arrays(cfg.maps.view_angle_frame, cfg.model.angle_feat_dim).items():
        np.testing.assert_allclose(x[k], v, atol=1e-6, err_msg=k)
    # targets: stop at the end of the path; the next expert node before it (B = slot 2)
    assert x["hsap_target"] == 0 and x["hsap_local_target"] == 0
    assert ds[0]["hsap_target"] == 2 and ds[0]["hsap_local_target"] == 2
    # pano features: view v of step k is row v of that node's view features
    np.testing.assert_allclose(x["pano_feats"][1, :36], world["obs"][("toy", "B")]["view_feats"])
    assert not x["pano_feats"][3:].any() and not x["pano_feats"][:, 36:].any()


def test_metric_map_by_hand(built):
    # Sample 0: at A facing north, kappa nodes = [A] (B, D, G not visited). 7x7 cells of 1 m.
    # Points at 1.2 m ahead -> row 3 - round(1.2) = 2. Image column c has x = 1.2 (c + 0.5 - 7)
    # / 7: c 0..3 -> col 2, c 4..9 -> col 3, c 10..13 -> col 4. Rows 0..3 of the image are
    # more than 0.5 m above the camera and dropped. Feature = c, so the cell means are 1.5,
    # 6.5 and 11.5; chairs (class 3 -> label 2) are in columns 0..6 -> cells 2 and 3.
    cfg, out, _ = built
    x = dataset.open_maps(out)[0]
    mask = np.zeros((7, 7), bool)
    mask[2, 2:5] = True
    np.testing.assert_array_equal(x["map_mask"], mask)
    for col, value in ((2, 1.5), (3, 6.5), (4, 11.5)):
        np.testing.assert_allclose(x["map_feats"][2, col], value, rtol=1e-3)
    assert not x["map_feats"][~mask].any()
    labels = x["msi_labels"]
    assert labels[2, 2, CHAIR - 1] == 1 and labels[2, 3, CHAIR - 1] == 1
    assert labels.sum() == 2
    # candidates of A facing north: B 2 m ahead (row 1), D 1 m left (col 2), G 2 m right
    # (col 5); plus the centre (stop)
    nav = np.zeros((7, 7), bool)
    nav[[3, 1, 3, 3], [3, 3, 2, 5]] = True
    np.testing.assert_array_equal(x["map_nav"], nav)


@pytest.mark.parametrize("which", ["built", "built_unfinished"])
def test_metric_map_matches_direct_build(which, world, request):
    # Sample 2: at C (facing east) with kappa = 1 -> nodes C and B: the loader's map equals
    # metric.build_metric_map on the raw observations, whether the records hold the map or the
    # loader averages the grids.
    cfg, out, _ = request.getfixturevalue(which)
    ds = dataset.open_maps(out)
    assert ("map_cells" in ds.record(0)) == (which == "built")
    x, meta = ds[2], ds.meta(2)
    assert meta["kappa_vps"] == ["C", "B"]
    obs = world["obs"]
    nodes = meta["kappa_vps"]
    pos = np.array([POS[IDS.index(v)] for v in nodes], float)
    feats, counts, labels = metric.build_metric_map(
        np.stack([obs[("toy", v)]["grid_feats"] for v in nodes]),
        np.stack([obs[("toy", v)]["depth"] for v in nodes]),
        np.tile(geometry.view_heading(geometry.HORIZON_VIEWS), (2, 1)),
        pos,
        pos[0],
        math.pi / 2,
        map_scale=7,
        cell_size=1.0,
        height_threshold=0.5,
        semantics=np.stack([obs[("toy", v)]["semantics"] for v in nodes]),
    )
    np.testing.assert_allclose(x["map_feats"], feats, atol=1e-6)
    np.testing.assert_array_equal(x["map_mask"], counts > 0)
    np.testing.assert_array_equal(x["msi_labels"], labels.astype(np.float32))


def test_records_with_the_map_are_the_occupied_cells(built, built_unfinished):
    # Stored: the occupied cells' float32 means (+ 40 label bits); the point cells stay; the
    # samples are the loader's own averages, bit for bit.
    (_, out, _), (_, out_u, _) = built, built_unfinished
    ds, du = dataset.open_maps(out), dataset.open_maps(out_u)
    for r in range(ds.num_records):
        rec = ds.record(r)
        cells = np.asarray(rec["point_cells"]).reshape(-1)
        occupied = np.unique(cells[cells < 49])
        np.testing.assert_array_equal(rec["map_cells"], occupied)
        assert rec["map_cell_feats"].shape == (occupied.size, D)
        assert rec["map_cell_feats"].dtype == np.float32
        assert rec["map_cell_labels"].shape == (occupied.size, 5)
        np.testing.assert_array_equal(du.record(r)["point_cells"], rec["point_cells"])
    for i in range(len(ds)):
        a, b = ds[i], du[i]
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


class Interrupt(Exception):
    pass


def test_interrupt_and_resume_gives_identical_shards(built, world, tmp_path):
    cfg, clean, _ = built
    out = tmp_path / "train"

    def hook(event, shard, record):
        if event == "record" and record == 3:  # mid shard 1 (records 2, 3)
            raise Interrupt

    with pytest.raises(Interrupt):
        build.build_maps(cfg, out, inputs=_inputs(world), shard_size=2, progress=False, hook=hook)
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"] and [s["index"] for s in m["shards"]] == [0]
    assert sorted(p.name for p in out.glob("records-*")) == ["records-00000.array_record"]
    with pytest.raises(DataError, match="not complete"):
        dataset.open_maps(out)
    first = (out / "records-00000.array_record").stat()
    seen = []
    build.build_maps(
        cfg,
        out,
        inputs=_inputs(world),
        shard_size=2,
        progress=False,
        hook=lambda e, s, r: seen.append((e, s, r)),
    )
    assert ("record", 0, 0) not in seen and ("shard", 1, -1) in seen  # shard 0 skipped
    assert (out / "records-00000.array_record").stat().st_mtime_ns == first.st_mtime_ns
    for k in range(3):
        name = f"records-0000{k}.array_record"
        assert (out / name).read_bytes() == (clean / name).read_bytes(), name
    for name in ("samples.npy", "text.npy", "text_len.npy", "instr_ids.json"):
        assert (out / name).read_bytes() == (clean / name).read_bytes(), name
    # a finished build is a no-op; another config is refused unless overwritten
    again = build.build_maps(
        cfg,
        out,
        inputs=_inputs(world),
        shard_size=2,
        progress=False,
        hook=lambda *a: pytest.fail("rebuilt a finished build"),
    )
    assert again["complete"]
    other = _config(**{"maps.kappa": "0"})
    with pytest.raises(DataError, match="another config"):
        build.build_maps(other, out, inputs=_inputs(world), progress=False)
    build.build_maps(other, out, inputs=_inputs(world), progress=False, overwrite=True)
    assert dataset.open_maps(out).meta(2)["kappa_vps"] == ["C"]


def _expect_clean_failure(cfg, out, inputs, match):
    with pytest.raises(DataError, match=match) as err:
        build.build_maps(cfg, out, inputs=inputs, shard_size=2, progress=False)
    assert not list(out.glob("*.tmp"))
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"]
    assert {p.name for p in out.glob("records-*")} == {s["file"] for s in m["shards"]}
    return str(err.value)


def _online_error(inputs, vp) -> str:
    """What the fine-tuning environment says when it observes ``vp`` of the toy scan."""
    with pytest.raises(DataError) as err:
        NavEnv(inputs.scenes, inputs.store).observe("toy", vp, 0.0)
    return str(err.value)


def test_bad_inputs_name_scan_and_viewpoint(world, tmp_path):
    cfg = _config()
    obs = {k: dict(v) for k, v in world["obs"].items()}
    obs[("toy", "C")]["depth"] = obs[("toy", "C")]["depth"].copy()
    obs[("toy", "C")]["depth"][2, 5, 5] = np.nan
    bad = _inputs(world, observations.MemoryStore(obs))
    said = _expect_clean_failure(
        cfg, tmp_path / "nan", bad, r"scan toy viewpoint C: depth has 1 non-finite.*pano view 14"
    )
    assert _online_error(bad, "C") == said  # the same line offline and online
    del obs[("toy", "C")]
    _expect_clean_failure(
        cfg,
        tmp_path / "missing",
        _inputs(world, observations.MemoryStore(obs)),
        r"scan toy viewpoint C: not in .*no depth",
    )
    no_depth = {k: {f: a for f, a in v.items() if f != "depth"} for k, v in world["obs"].items()}
    _expect_clean_failure(
        cfg,
        tmp_path / "nodepth",
        _inputs(world, observations.MemoryStore(no_depth)),
        r"scan toy viewpoint A: .*no depth",
    )
    obs = {k: dict(v) for k, v in world["obs"].items()}
    obs[("toy", "B")]["grid_feats"] = obs[("toy", "B")]["grid_feats"].copy()
    obs[("toy", "B")]["grid_feats"][0, 10, 3, 0] = np.inf  # lands on the map at C
    bad = _inputs(world, observations.MemoryStore(obs))
    said = _expect_clean_failure(
        cfg,
        tmp_path / "inf",
        bad,
        r"scan toy viewpoint B: grid_feats has 1 non-finite values \(first at horizon view 0, "
        r"grid cell \(10, 3\)\)",
    )
    assert _online_error(bad, "B") == said
    for arrays in obs.values():
        arrays["grid_feats"] = np.zeros((12, 14, 14, D + 1), np.float16)
    _expect_clean_failure(
        cfg,
        tmp_path / "width",
        _inputs(world, observations.MemoryStore(obs)),
        r"scan toy viewpoint A: grid_feats has 17 channels, the config expects 16 "
        r"\(model.grid_feat_dim\)",
    )
    bad = [InstrItem("9_0", "9", "toy", ["A", "C"], 0.0, "", [101, 102])]
    _expect_clean_failure(
        cfg,
        tmp_path / "path",
        _inputs(world, items=bad),
        r"scan toy: path step 0 A -> C is not an edge",
    )
    conn = tmp_path / "conn"
    conn.mkdir()
    data = scenes.to_connectivity(IDS, np.array(POS, float), EDGES)
    data[1]["pose"] = [2.0 * v if k in (0, 5, 10) else v for k, v in enumerate(data[1]["pose"])]
    (conn / "toy_connectivity.json").write_text(json.dumps(data))
    _expect_clean_failure(
        cfg,
        tmp_path / "pose",
        _inputs(world, conn=conn),
        r"scan toy viewpoint B: the camera pose is not rigid",
    )


def test_limits_name_the_config_key(world, tmp_path):
    with pytest.raises(DataError, match="maps.max_nodes"):
        build.build_maps(
            _config(**{"maps.max_nodes": "6"}),
            tmp_path / "n",
            inputs=_inputs(world),
            progress=False,
        )
    with pytest.raises(DataError, match="maps.max_steps"):
        build.build_maps(
            _config(**{"maps.max_steps": "2"}),
            tmp_path / "s",
            inputs=_inputs(world),
            progress=False,
        )


def test_grain_source_and_pickle(built):
    import grain.python as gp

    _, out, _ = built
    ds = dataset.open_maps(out)
    src = gp.MapDataset.source(ds.grain_source())
    np.testing.assert_array_equal(src[3]["node_dists"], ds[3]["node_dists"])
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone[4]["map_feats"], ds[4]["map_feats"])


def test_tfds_data_source_reads_the_maps_in_place(built):
    # The optional TFDS builder (.[tfds], in .[dev] so CI runs this): tfds.data_source gives the
    # loader's samples, a grain pipeline batches them, and only TFDS's description is written.
    import grain
    import tensorflow_datasets as tfds

    from bevbert_jax.maps import tfds_builder

    cfg, out, manifest = built
    root = out.parent
    before = {p: p.stat().st_mtime_ns for p in out.iterdir()}
    src = tfds.data_source("bevbert_maps", split="train", builder_kwargs=dict(maps=str(root)))
    ds = dataset.open_maps(out)
    assert len(src) == len(ds) == manifest["num_samples"]
    for i in (0, len(ds) - 1):
        a, b = src[i], ds[i]
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    builder = tfds.builder("bevbert_maps", maps=str(root))
    assert builder.info.splits["train"].num_examples == manifest["num_samples"]
    sizes = manifest["sizes"]
    for name, feature in builder.info.features.items():
        assert feature.shape == batch.FIELD_BY_NAME[name].shape(sizes), name
    info = root / tfds_builder.INFO_FOLDER / "bevbert_maps" / "1.0.0"
    assert sorted(p.name for p in info.iterdir()) == [
        "dataset_info.json",
        "features.json",
        "metadata.json",
    ]
    assert {p: p.stat().st_mtime_ns for p in out.iterdir()} == before
    first = grain.MapDataset.source(src).batch(2)[0]
    assert first["map_feats"].shape == (2, *ds[0]["map_feats"].shape)
    np.testing.assert_array_equal(first["node_mask"][1], ds[1]["node_mask"])
    with pytest.raises(DataError, match=r"has no split 'val_seen' \(built: train\).*build-maps"):
        builder.as_data_source("val_seen")
    # a description left by another build of the folder is replaced, not trusted
    (info / "metadata.json").write_text('{"train": "stale"}')
    fresh = tfds.builder("bevbert_maps", maps=str(root))
    assert dict(fresh.info.metadata) == {
        "train": f"{manifest['config_hash']}:{manifest['plan_hash']}"
    }
    # ... but a stale folder holding a file that is not TFDS's description is left alone
    assert not info.exists()  # the stale description went; tfds.builder does not prepare
    info.mkdir(parents=True)
    (info / "metadata.json").write_text('{"train": "stale"}')
    (info / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match=r"holds files .*notes.txt"):
        tfds.builder("bevbert_maps", maps=str(root))
    assert (info / "notes.txt").read_text() == "mine"


def test_show_map_writes_a_png(built, tmp_path):
    from bevbert_jax import main

    _, out, _ = built
    png = tmp_path / "m.png"
    assert (
        main.main(
            [
                "show-map",
                "--maps",
                str(out.parent),
                "--split",
                "train",
                "--index",
                "2",
                "--out",
                str(png),
            ]
        )
        == 0
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert main.main(["show-map", "--maps", str(out), "--index", "99"]) == 2  # DataError


def test_build_maps_cli_from_config_paths(world, tmp_path):
    from bevbert_jax import main

    root = tmp_path / "data"
    (root / "R2R").mkdir(parents=True)
    ann = [
        dict(
            scan="toy",
            path_id=7,
            path=["A", "B"],
            heading=0.0,
            instructions=["walk to the bedroom", "go north"],
        )
    ]
    (root / "R2R" / "R2R_train.json").write_text(json.dumps(ann))
    args = [
        "build-maps",
        "--config",
        "tiny",
        "--split",
        "train",
        "--no-progress",
        f"--config.data.root={root}",
        f"--config.data.connectivity_dir={world['conn']}",
        f"--config.data.observations={world['root'] / 'observations'}",
        "--config.data.dataset=r2r",
    ]
    assert main.main(args) == 0
    ds = dataset.open_maps(root / "maps", split="train")
    assert len(ds) == 4 and ds.num_records == 2
    assert ds.meta(3)["instr_id"] == "7_1" and ds[3]["txt_ids"][0] == 101
    assert main.main(args) == 0  # finished: a no-op


def test_build_maps_cli_says_how_many_instructions_it_cuts(world, tmp_path, capsys):
    from bevbert_jax import main

    root = tmp_path / "data"
    (root / "R2R").mkdir(parents=True)
    # [CLS] walk to the bedroom [SEP] is 6 tokens, [CLS] go north [SEP] 4: at 5, one is cut
    ann = [dict(scan="toy", path_id=7, path=["A", "B"], heading=0.0,
                instructions=["walk to the bedroom", "go north"])]  # fmt: skip
    (root / "R2R" / "R2R_train.json").write_text(json.dumps(ann))
    args = ["build-maps", "--config", "tiny", "--split", "train", "--no-progress",
            f"--config.data.root={root}", f"--config.data.connectivity_dir={world['conn']}",
            f"--config.data.observations={world['root'] / 'observations'}",
            "--config.data.dataset=r2r", "--config.model.max_text_len=5"]  # fmt: skip
    assert main.main(args) == 0
    out = capsys.readouterr().out
    assert "train: 1 of 2 instructions (50.0 %) are longer than model.max_text_len=5" in out
    assert "(the longest: 6)" in out
    ds = dataset.open_maps(root / "maps", split="train")
    assert ds[0]["txt_ids"].tolist() == [101, 3328, 2000, 1996, 102]  # the closing id kept


def test_synthetic_world_end_to_end(tmp_path):
    from bevbert_jax import synthetic

    cfg = config_lib.load_config("synthetic:world=test", [f"data.root={tmp_path / 'world'}"])
    synthetic.make_world(cfg, tmp_path / "world", progress=False, log=None)
    m = build.build_maps(
        cfg, tmp_path / "maps" / "train", split="train", progress=False, shard_size=16
    )
    assert m["complete"] and m["num_samples"] > m["num_records"] > 0
    ds = dataset.open_maps(tmp_path / "maps", split="train")
    store = ds.store
    graph_dir = tmp_path / "world" / "connectivity"
    spec = batch.batch_spec(cfg, tasks=("hsap", "msi"))
    for i in range(0, len(ds), 7):
        x, meta = ds[i], ds.meta(i)
        for k, v in x.items():
            assert v.shape == spec[k].shape and v.dtype == spec[k].dtype, k
        g = scenes.load_graph(graph_dir, meta["scan"])
        # expert (shortest) paths never revisit: visited nodes = walked steps 1..t+1
        assert x["node_visited"].sum() == meta["t"] + 1
        assert sorted(x["node_step_ids"][x["node_visited"]]) == list(range(1, meta["t"] + 2))
        if meta["t"] + 1 < meta["path_len"]:
            nxt = meta["node_vps"][x["hsap_target"] - 1]
            assert g.has_edge(meta["vps"][-1], nxt) and not x["node_visited"][x["hsap_target"]]
        else:
            assert x["hsap_target"] == 0
        # the finished map equals a direct build from the raw observations
        nodes = meta["kappa_vps"]
        obs = store.get_many([(meta["scan"], v) for v in nodes])
        pos = np.stack([g.position(v) for v in nodes])
        feats, counts = metric.build_metric_map(
            obs["grid_feats"],
            obs["depth"],
            np.tile(geometry.view_heading(geometry.HORIZON_VIEWS), (len(nodes), 1)),
            pos,
            pos[0],
            meta["heading"],
            map_scale=cfg.maps.map_scale,
            cell_size=cfg.maps.cell_size,
        )
        np.testing.assert_allclose(x["map_feats"], feats, atol=1e-4)
        np.testing.assert_array_equal(x["map_mask"], counts > 0)
        assert x["map_mask"].sum() > 10  # a rendered room fills part of the map


def test_a_cut_instruction_is_reported(world, tmp_path):
    # 1_0 has 4 tokens, the others 3: at max_text_len 3 one of three is cut, its [SEP] kept
    lines = []
    cfg = _config(**{"model.max_text_len": "3"})
    out = tmp_path / "train"
    build.build_maps(cfg, out, inputs=_inputs(world), progress=False, log=lines.append)
    assert len(lines) == 1, lines
    assert "1 of 3 instructions (33.3 %)" in lines[0] and "max_text_len=3" in lines[0]
    assert "the longest: 4" in lines[0]
    ds = dataset.open_maps(out)
    assert ds[0]["txt_ids"].tolist() == [101, 2000, 102]
    lines.clear()
    build.build_maps(_config(), tmp_path / "whole", inputs=_inputs(world), log=lines.append)
    assert lines == []
