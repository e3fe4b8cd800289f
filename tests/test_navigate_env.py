"""navigate.env and navigate.baselines: the environment on a tiny synthetic world, on a hand-made
graph (hand-checked headings), on a real Matterport graph with made-up HDF5 feature files in the
authors' layout, and its bad-input messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps.topo import TopoMap
from bevbert_jax.navigate import baselines
from bevbert_jax.navigate.env import Episode, NavEnv, episodes_from_items
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import objects as objects_lib
from bevbert_jax.world import observations, scenes
from bevbert_jax.world.instructions import InstrItem

WORLD = [*testing.TINY_WORLD, "world.val_seen_houses=0", "world.val_unseen_houses=0"]

# a hand-made 2 x 3 grid, 2 m edges (no D-E edge): A B C on y = 0, D E F on y = 2
IDS = ["A", "B", "C", "D", "E", "F"]
POS = np.array([[0, 0, 1.5], [2, 0, 1.5], [4, 0, 1.5], [0, 2, 1.5], [2, 2, 1.5], [4, 2, 1.5]])
EDGES = [(0, 1), (1, 2), (0, 3), (1, 4), (2, 5), (4, 5)]


def _config(root, *extra, spec="tiny"):
    return config_lib.load_config(spec, [*WORLD, f"data.root={root}", *extra])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from bevbert_jax import synthetic

    root = tmp_path_factory.mktemp("navworld") / "world"
    cfg = _config(root)
    synthetic.make_world(cfg, root, progress=False, log=None)
    inputs = inputs_lib.load_inputs(cfg, "train")
    return dict(root=root, cfg=cfg, items=inputs.items, store=inputs.store)


@pytest.fixture(scope="module")
def env(world):
    return NavEnv.from_config(world["cfg"])


def _grid_env(store_data=None, **kw):
    g = scenes.parse_connectivity(scenes.to_connectivity(IDS, POS, EDGES), "grid")
    rng = np.random.default_rng(0)
    data = store_data or {
        ("grid", vp): dict(
            view_feats=rng.standard_normal((36, 4)).astype(np.float16),
            grid_feats=rng.standard_normal((12, 14, 14, 3)).astype(np.float16),
            depth=rng.uniform(0.5, 3, (12, 14, 14)).astype(np.float32),
        )
        for vp in IDS
    }
    return NavEnv({"grid": g}, observations.MemoryStore(data, path="<grid store>"), **kw), data


def _episode(scan, path, heading=0.0, instr_id="x_0"):
    return Episode(instr_id, scan, tuple(path), heading, np.zeros(4, np.int32), np.ones(4, bool))


# ---- episodes ---------------------------------------------------------------------------------
def test_episodes_from_items_pad_and_truncate():
    items = [
        InstrItem("7_0", "7", "s", ["a", "b"], 1.5, "go", [101, 5, 6, 102], obj_id=None),
        InstrItem("8_1", "8", "s", ["c"], 0.0, "", [101, 1, 2, 3, 4, 5, 102], obj_id=42),
    ]
    e1, e2 = episodes_from_items(items, max_len=5, pad_id=0)
    assert e1.txt_ids.tolist() == [101, 5, 6, 102, 0] and e1.txt_ids.dtype == np.int32
    assert e1.txt_mask.tolist() == [True, True, True, True, False]
    assert (e1.start, e1.goal, e1.heading, e1.instruction) == ("a", "b", 1.5, "go")
    assert e2.txt_ids.tolist() == [101, 1, 2, 3, 102]  # closing token kept last
    assert e2.txt_mask.all() and e2.obj_id == 42 and e2.start == e2.goal == "c"
    padded = episodes_from_items(items[:1], max_len=6, pad_id=9)[0]
    assert padded.txt_ids.tolist() == [101, 5, 6, 102, 9, 9]


# ---- the hand-made grid -----------------------------------------------------------------------
def test_walk_headings_by_hand():
    env, _ = _grid_env()
    # A -> B looks east (view 12 + 3 = 15, heading 90 deg), B -> E north (heading 0),
    # E -> F east, F -> C south (180 deg), C stays put (keeps 180), C -> B west (270 deg)
    traj = env.walk("grid", ["A", "B", "E", "F", "C", "C", "B"], 0.3)
    assert [v for v, _, _ in traj] == ["B", "E", "F", "C", "C", "B"]
    np.testing.assert_allclose(
        [h for _, h, _ in traj], np.radians([90, 0, 90, 180, 180, 270]), atol=1e-12
    )
    assert all(e == 0.0 for _, _, e in traj)
    assert env.walk("grid", ["A"], 0.3) == []
    with pytest.raises(DataError, match=r"move 1 B -> D is not an edge"):
        env.walk("grid", ["A", "B", "D"], 0.0)


def test_observe_by_hand():
    env, data = _grid_env(view_feat_dim=4, grid_feat_dim=3)
    obs = env.observe("grid", "B", math.pi / 2)  # facing east
    assert obs.viewpoint == "B" and obs.scan == "grid" and obs.heading == math.pi / 2
    np.testing.assert_array_equal(obs.position, [2, 0, 1.5])
    # B's neighbours in graph order: A (west, -90 deg relative), C (east, 0), E (north, -90+..)
    assert [c.viewpoint for c in obs.candidates] == ["A", "C", "E"]
    np.testing.assert_allclose(
        [c.rel_heading for c in obs.candidates], np.radians([180 - 360, 0, -90]), atol=1e-12
    )
    assert [c.view_index for c in obs.candidates] == [21, 15, 12]  # 270, 90, 0 deg at the horizon
    assert obs.view_feats.dtype == np.float32 and obs.view_feats.shape == (36, 4)
    np.testing.assert_array_equal(obs.view_feats, data[("grid", "B")]["view_feats"])
    np.testing.assert_array_equal(obs.grid_feats, data[("grid", "B")]["grid_feats"])
    np.testing.assert_array_equal(obs.depth, data[("grid", "B")]["depth"])
    assert obs.objects is None and obs.object_ids.shape == (0,) and obs.semantics is None
    assert env.observe("grid", "B", 0.0).view_feats is obs.view_feats  # cached


def test_objects_kept_largest_first():
    o = objects_lib.Objects(
        ids=np.array([7, 8, 9], np.int64),
        feats=np.arange(6, dtype=np.float32).reshape(3, 2),
        probs=np.full((3, 2), 0.5, np.float32),
        headings=np.zeros(3, np.float32),
        elevations=np.zeros(3, np.float32),
        sizes=np.array([[2, 5], [10, 5], [5, 6]], np.float32),  # areas 10, 50, 30
    )
    objs = objects_lib.MemoryObjectStore({("grid", "A"): o}, feat_dim=2, prob_size=2)
    env, _ = _grid_env(objects=objs, max_objects=2)
    obs = env.observe("grid", "A", 0.0)
    assert obs.object_ids.tolist() == [8, 9] and obs.object_ids.dtype == np.int64
    np.testing.assert_array_equal(obs.objects.feats, [[2, 3], [4, 5]])
    assert env.observe("grid", "B", 0.0).object_ids.tolist() == []
    with pytest.raises(DataError, match="no object store"):
        _grid_env(max_objects=2)


def test_bad_episodes():
    env, _ = _grid_env()
    env.check_episode(_episode("grid", ["A", "B", "C", "F"]))
    with pytest.raises(DataError, match=r"episode x_0: unknown scan 'nope'"):
        env.check_episode(_episode("nope", ["A"]))
    with pytest.raises(DataError, match=r"episode x_0: the start viewpoint Z is not"):
        env.check_episode(_episode("grid", ["Z", "A"]))
    with pytest.raises(DataError, match=r"episode x_0: path step 1 B -> D is not an edge.*grid"):
        env.check_episode(_episode("grid", ["A", "B", "D"]))
    with pytest.raises(DataError, match=r"viewpoint 2 of the path Q"):
        env.check_episode(_episode("grid", ["A", "B", "Q"]))


def test_store_missing_a_viewpoint_names_it():
    env, data = _grid_env()
    del data[("grid", "E")]
    env, _ = _grid_env(store_data=data)
    assert env.missing_viewpoints("grid") == ["E"]
    env.observe("grid", "B", 0.0)
    with pytest.raises(DataError) as e:
        env.observe("grid", "E", 0.0)
    msg = str(e.value)
    assert "viewpoint E" in msg and "scan grid" in msg and "<grid store>" in msg


def test_feature_size_mismatch_names_the_key():
    with pytest.raises(DataError, match=r"view_feats are 4-d but model.view_feat_dim=8"):
        _grid_env(view_feat_dim=8)
    with pytest.raises(DataError, match=r"grid_feats are 3-d but model.grid_feat_dim=16"):
        _grid_env(view_feat_dim=4, grid_feat_dim=16)
    _, data = _grid_env()
    store = observations.MemoryStore({k: {"depth": v["depth"]} for k, v in data.items()})
    with pytest.raises(DataError, match="has no view_feats, grid_feats"):
        NavEnv({}, store)


# ---- the synthetic world ----------------------------------------------------------------------
def test_from_config_observes_the_synthetic_world(world, env):
    assert env.view_feat_dim == 8 and env.grid_feat_dim == 16 and env.max_objects == 0
    assert env.max_steps == int(world["cfg"].agent.max_steps)
    store = world["store"]
    for ep in episodes_from_items(world["items"], 80, 0):
        g = env.graph(ep.scan)
        obs = env.reset(ep)
        assert obs.viewpoint == ep.start and obs.heading == ep.heading
        np.testing.assert_array_equal(obs.position, g.position(ep.start))
        assert obs.candidates == tuple(g.candidates(ep.start, ep.heading))
        raw = store.get(ep.scan, ep.start)
        np.testing.assert_array_equal(obs.view_feats, raw["view_feats"].astype(np.float32))
        np.testing.assert_array_equal(obs.grid_feats, raw["grid_feats"])
        np.testing.assert_array_equal(obs.depth, raw["depth"])
        np.testing.assert_array_equal(obs.semantics, raw["semantics"])
        assert env.missing_viewpoints(ep.scan) == []


def test_walk_matches_topomap_from_path(world, env):
    eps = episodes_from_items(world["items"], 80, 0)
    assert len(eps) >= 8
    for ep in eps:
        g = env.graph(ep.scan)
        topo = TopoMap.from_path(
            g, ep.path, heading=ep.heading, max_nodes=g.num_nodes + 1, max_cands=16, max_steps=16
        )
        traj = env.walk(ep.scan, list(ep.path), ep.heading)
        assert [v for v, _, _ in traj] == list(ep.path[1:])
        assert [h for _, h, _ in traj] == [st.heading for st in topo.steps[1:]]
        for (vp, h, _), st in zip(traj, topo.steps[1:]):
            assert env.observe(ep.scan, vp, h).candidates == st.candidates


def test_from_config_bad_input(world, tmp_path):
    with pytest.raises(DataError, match=r"view_feats are 8-d but model.view_feat_dim=12"):
        NavEnv.from_config(_config(world["root"], "model.view_feat_dim=12"))
    with pytest.raises(DataError, match=r"grid_feats are 16-d but model.grid_feat_dim=32"):
        NavEnv.from_config(_config(world["root"], "model.grid_feat_dim=32"))
    with pytest.raises(
        DataError, match=r"observations: not found \(tried .*none; data.observations"
    ):
        NavEnv.from_config(_config(world["root"], f"data.observations={tmp_path / 'none'}"))


def test_from_config_reverie_objects(world):
    cfg = _config(world["root"], spec="tiny:dataset=reverie")
    env = NavEnv.from_config(cfg)
    assert env.max_objects == int(cfg.model.max_objects) > 0
    objs = objects_lib.open_objects(cfg)
    seen = 0
    for ep in episodes_from_items(inputs_lib.load_inputs(cfg, "train").items, 80, 0):
        for vp in ep.path:
            obs = env.observe(ep.scan, vp, ep.heading)
            allobj = objs.get(ep.scan, vp)
            area = allobj.sizes[:, 0] * allobj.sizes[:, 1]
            assert len(obs.object_ids) == min(len(allobj), env.max_objects)
            # the kept ones are the largest boxes, largest first
            kept_area = obs.objects.sizes[:, 0] * obs.objects.sizes[:, 1]
            assert np.all(np.diff(kept_area) <= 0)
            if len(allobj) > len(kept_area) and len(kept_area):
                assert kept_area[-1] >= np.sort(area)[::-1][len(kept_area)]
            assert set(obs.object_ids.tolist()) <= set(allobj.ids.tolist())
            seen += len(obs.object_ids)
    assert seen > 0


def test_store_folder_missing_a_viewpoint(world, tmp_path):
    """An array-store folder without one of the graph's viewpoints: the error names the folder."""
    src = world["store"]
    scan = world["items"][0].scan
    drop = world["items"][0].path[-1]
    keys = [k for k in src.keys() if k[0] == scan and k[1] != drop]
    out = tmp_path / "obs_missing"
    observations.copy_store(src, out, keys=keys, progress=False)
    env = NavEnv(scenes.Scenes(world["root"] / "connectivity"), observations.open_store(out))
    assert env.missing_viewpoints(scan) == [drop]
    with pytest.raises(DataError) as e:
        env.observe(scan, drop, 0.0)
    assert drop in str(e.value) and scan in str(e.value) and str(out) in str(e.value)


# ---- the authors' HDF5 layout on a real graph -------------------------------------------------
REAL_SCAN = "gZ6f7yhEvPG"  # the smallest Matterport graph (8 viewpoints)
# R2R train path_id 1304
REAL_PATH = [
    "80929af5cf234ae38ac3a2a4e60e4342",
    "ba27da20782d4e1a825f0a133ad84da9",
    "47d8a8282c1c4a7fb3eeeacc45e9d959",
    "46cecea0b30e4786b673f5e951bf82d4",
]


def _write_h5(path, arrays, dtype):
    import h5py

    with h5py.File(path, "w") as f:
        for key, a in arrays.items():
            f.create_dataset(key, data=a.astype(dtype))


def test_hdf5_store_on_a_real_graph(shared_data, tmp_path):
    conn = shared_data("matterport", "connectivity")
    graph = scenes.load_graph(conn, REAL_SCAN)
    rng = np.random.default_rng(3)
    keys = [f"{REAL_SCAN}_{vp}" for vp in graph.ids]
    views = {k: rng.standard_normal((36, 8 + 5)) for k in keys}  # 8 features + 5 "logits"
    grids = {k: rng.standard_normal((12, 196, 16)) for k in keys}
    depth = {k: rng.uniform(0.0, 1.0, (12, 14, 14)) for k in keys}
    files = dict(
        view_feats=tmp_path / "pth_vit_base_patch16_224_imagenet.hdf5",
        grid_feats=tmp_path / "vit_b16_224_clip_patch.hdf5",
        depth=tmp_path / "depth_14x14.hdf5",
    )
    _write_h5(files["view_feats"], views, np.float32)
    _write_h5(files["grid_feats"], grids, np.float16)
    drop = next(vp for vp in reversed(graph.ids) if vp not in REAL_PATH)
    _write_h5(files["depth"], {k: v for k, v in depth.items() if not k.endswith(drop)}, np.float32)
    store = observations.open_store({f: str(p) for f, p in files.items()}, feat_dim=8)
    env = NavEnv(scenes.Scenes(conn), store, view_feat_dim=8, grid_feat_dim=16)
    ep = _episode(REAL_SCAN, REAL_PATH, heading=6.101)
    env.check_episode(ep)
    topo = TopoMap.from_path(
        graph, REAL_PATH, heading=6.101, max_nodes=9, max_cands=16, max_steps=8
    )
    traj = [(REAL_PATH[0], 6.101, 0.0)] + env.walk(REAL_SCAN, REAL_PATH, 6.101)
    assert [h for _, h, _ in traj] == [st.heading for st in topo.steps]
    for (vp, h, _), st in zip(traj, topo.steps):
        obs = env.observe(REAL_SCAN, vp, h)
        k = f"{REAL_SCAN}_{vp}"
        np.testing.assert_array_equal(obs.view_feats, views[k][:, :8].astype(np.float32))
        assert obs.grid_feats.shape == (12, 14, 14, 16)
        np.testing.assert_array_equal(
            obs.grid_feats[3, 2, 5], grids[k][3, 2 * 14 + 5].astype(np.float16)
        )
        np.testing.assert_allclose(obs.depth, depth[k].astype(np.float32) * 10, rtol=1e-6)
        assert obs.candidates == st.candidates
    assert env.missing_viewpoints(REAL_SCAN) == [drop]
    with pytest.raises(DataError) as e:
        env.observe(REAL_SCAN, drop, 0.0)
    msg = str(e.value)
    assert drop in msg and REAL_SCAN in msg and str(files["depth"]) in msg
    assert str(files["view_feats"]) not in msg  # only the file that lacks it
    with pytest.raises(DataError, match=r"view_feats are 8-d but model.view_feat_dim=768"):
        NavEnv(scenes.Scenes(conn), store, view_feat_dim=768)


# ---- baselines --------------------------------------------------------------------------------
def _valid_walk(g, traj, start, heading):
    assert traj[0] == (start, heading, 0.0)
    for (a, _, _), (b, _, _) in zip(traj[:-1], traj[1:]):
        assert g.has_edge(a, b), (a, b)


def test_random_walk(world, env):
    eps = episodes_from_items(world["items"], 80, 0)
    for k, ep in enumerate(eps):
        g = env.graph(ep.scan)
        traj = baselines.random_walk(env, ep, 5, np.random.default_rng(k))
        assert len(traj) == 6
        _valid_walk(g, traj, ep.start, ep.heading)
        assert traj[1:] == env.walk(ep.scan, [v for v, _, _ in traj], ep.heading)
        assert baselines.random_walk(env, ep, 5, k) == traj  # seeded
    ep = eps[0]
    many = {tuple(v for v, _, _ in baselines.random_walk(env, ep, 5, s)) for s in range(20)}
    assert len(many) > 1
    assert baselines.random_walk(env, ep, 0, 0) == [(ep.start, ep.heading, 0.0)]


def test_random_node(world, env):
    eps = episodes_from_items(world["items"], 80, 0)
    for k, ep in enumerate(eps):
        g = env.graph(ep.scan)
        traj = baselines.random_node(env, ep, k)
        _valid_walk(g, traj, ep.start, ep.heading)
        vps = [v for v, _, _ in traj]
        assert vps[-1] != ep.start and len(set(vps)) == len(vps)
        assert g.path_length(vps) == pytest.approx(g.distance(ep.start, vps[-1]))
        assert baselines.random_node(env, ep, k) == traj
    ends = {baselines.random_node(env, eps[0], s)[-1][0] for s in range(40)}
    assert len(ends) > 3  # uniformly drawn goals spread over the house


def test_baselines_on_a_lonely_node():
    g = scenes.parse_connectivity(scenes.to_connectivity(["A", "B"], POS[:2], []), "two")
    store = observations.MemoryStore(
        {
            ("two", v): dict(
                view_feats=np.zeros((36, 2), np.float16),
                grid_feats=np.zeros((12, 14, 14, 2), np.float16),
                depth=np.ones((12, 14, 14), np.float32),
            )
            for v in "AB"
        }
    )
    env = NavEnv({"two": g}, store)
    ep = _episode("two", ["A"], heading=1.0)
    assert baselines.random_walk(env, ep, 5, 0) == [("A", 1.0, 0.0)]
    assert baselines.random_node(env, ep, 0) == [("A", 1.0, 0.0)]
