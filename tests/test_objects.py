"""REVERIE objects: the authors' HDF5 layout, the synthetic world's objects, the map builder's
object fields on a hand-made world, and the round trip world -> maps -> MRC/OG -> losses.

Hand-made world: the graph of tests/test_build.py (A..G). The agent walks A -> B -> C from
heading 0; it arrives at B facing heading 0 (B is 2 m north of A) and at C facing pi / 2 (C is
3 m east of B). Objects: A sees 10 (20 x 10 px) and 11 (40 x 40); B sees 20 (10 x 10), 21
(50 x 10), 22 (5 x 5) and 23 (30 x 30); C sees 30 (64 x 48). With 3 objects per step the
slots are A: [11, 10], B: [23, 21, 20] (22, the smallest, is dropped), C: [30].
"""

import json
import math

import numpy as np
import pytest

from bevbert_jax import batch as batch_lib
from bevbert_jax import geometry
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps import build, dataset
from bevbert_jax.pretrain import tasks as T
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import objects as O
from bevbert_jax.world import observations, scenes
from bevbert_jax.world.instructions import InstrItem

h5py = pytest.importorskip("h5py")

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
D, C = 16, 5  # tiny config: view_feat_dim = obj_feat_dim = 16; 5 object classes
# viewpoint -> [(id, heading, elevation, w, h)] in store order
SEEN = {
    "A": [(10, 0.5, -0.1, 20, 10), (11, math.pi, 0.2, 40, 40)],
    "B": [
        (20, 1.0, 0.0, 10, 10),
        (21, -2.0, 0.1, 50, 10),
        (22, 0.3, 0.0, 5, 5),
        (23, 2.5, -0.3, 30, 30),
    ],
    "C": [(30, math.pi / 2, 0.3, 64, 48)],
}


# ---- the authors' HDF5 layout -----------------------------------------------------------------


def _write_authors_file(path, feat_dim=4, n_cls=3):
    """Two viewpoints as the authors' file holds them: [n, Fo + Cobj] rows, attrs per object."""
    with h5py.File(path, "w") as f:
        ds = f.create_dataset(
            "scanA_vp1",
            data=np.array([[1, 2, 3, 4, 0.0, 1.0, 2.0], [5, 6, 7, 8, 3.0, 0.0, 0.0]], np.float32),
        )
        ds.attrs["directions"] = np.array([[0.5, -0.2], [3.0, 0.1]], np.float32)
        ds.attrs["sizes"] = np.array([[64, 48], [320, 240]], np.float32)  # (w, h)
        ds.attrs["bboxes"] = np.array([[0, 0, 63, 47], [10, 10, 329, 249]], np.float32)
        ds.attrs["obj_ids"] = np.array(["7", "12"], dtype="S")  # strings, as theirs
        ds = f.create_dataset("scanA_vp2", data=np.zeros((1, feat_dim + n_cls), np.float16))
        ds.attrs["directions"] = np.zeros((1, 2), np.float32)
        ds.attrs["sizes"] = np.array([[10, 20]], np.float32)
        ds.attrs["obj_ids"] = np.array(["3"], dtype=h5py.string_dtype())
    return path


def test_h5_reader_reads_the_authors_layout(tmp_path):
    store = O.H5ObjectStore(_write_authors_file(tmp_path / "obj.hdf5"), 4, 3)
    o = store.get("scanA", "vp1")
    np.testing.assert_array_equal(o.ids, [7, 12])
    np.testing.assert_array_equal(o.feats, [[1, 2, 3, 4], [5, 6, 7, 8]])
    # MRC targets: softmax of the stored class logits (the reference's vp_obj_probs)
    e = np.exp([0.0, 1.0, 2.0])
    np.testing.assert_allclose(o.probs[0], e / e.sum(), rtol=1e-6)
    np.testing.assert_allclose(
        o.probs[1], np.exp([3.0, 0, 0]) / np.exp([3.0, 0, 0]).sum(), rtol=1e-6
    )
    np.testing.assert_allclose(o.headings, [0.5, 3.0])
    np.testing.assert_allclose(o.elevations, [-0.2, 0.1])
    # box feature [h / 480, w / 640, h * w / (640 * 480)] of a 640 x 480 image
    np.testing.assert_allclose(o.boxes(), [[0.1, 0.1, 0.01], [0.5, 0.5, 0.25]], rtol=1e-6)
    assert store.get("scanA", "vp2").ids.tolist() == [3]
    none = store.get("scanA", "nowhere")  # no dataset: no objects
    assert len(none) == 0 and none.feats.shape == (0, 4) and none.probs.shape == (0, 3)


def test_h5_reader_refuses_another_layout(tmp_path):
    path = _write_authors_file(tmp_path / "obj.hdf5")
    with pytest.raises(DataError, match="obj_feat_dim=5.*obj_prob_size=3"):
        O.H5ObjectStore(path, 5, 3).get("scanA", "vp1")
    with h5py.File(path, "a") as f:
        del f["scanA_vp1"].attrs["sizes"]
    with pytest.raises(DataError, match="sizes"):
        O.H5ObjectStore(path, 4, 3).get("scanA", "vp1")
    with pytest.raises(DataError, match="data.objects"):
        O.H5ObjectStore(tmp_path / "absent.hdf5", 4, 3)


def test_check_data_reads_the_object_file_with_the_models_widths(tmp_path):
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.world import survey

    path = _write_authors_file(tmp_path / "obj.hdf5")  # 4 feature + 3 class columns

    def row(feat_dim):
        cfg = config_lib.load_config(
            "tiny",
            {
                "data.objects": str(path),
                "model.obj_feat_dim": str(feat_dim),
                "model.obj_prob_size": "3",
            },
        )
        return survey.objects_row(cfg)

    good = row(4)
    assert good.status == "found" and good.holds == "2 viewpoints with objects"
    assert good.note == ""
    bad = row(5)
    assert bad.note.startswith("bad: ") and "obj_feat_dim=5" in bad.note
    assert "scanA_vp1" in bad.note  # names the dataset


def test_writer_round_trips_through_the_reader(tmp_path):
    arrays = dict(
        ids=np.array([5, 9]),
        feats=np.arange(8, dtype=np.float32).reshape(2, 4),
        logits=np.log(np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]], np.float32)),
        headings=np.array([1.0, 2.0], np.float32),
        elevations=np.array([0.0, -0.5], np.float32),
        sizes=np.array([[16, 32], [224, 224]], np.float32),
    )
    n = O.write_h5_objects(
        tmp_path / "o.hdf5",
        [("s", "v", arrays), ("s", "empty", {k: v[:0] for k, v in arrays.items()})],
        image_size=(224, 224),
        dtype="float32",
    )
    assert n == 1
    o = O.H5ObjectStore(tmp_path / "o.hdf5", 4, 3).get("s", "v")
    assert o.image_size == (224, 224) and o.ids.tolist() == [5, 9]
    np.testing.assert_allclose(o.probs, [[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]], rtol=1e-5)
    np.testing.assert_allclose(o.boxes()[1], [1.0, 1.0, 1.0])


def test_select_keeps_the_largest_boxes_first():
    sizes = np.array([[10, 10], [20, 5], [30, 30], [10, 10], [1, 1]], np.float32)
    o = O.Objects(np.arange(5), np.zeros((5, 1)), np.zeros((5, 1)), np.zeros(5), np.zeros(5), sizes)
    assert O.select(o, 10).tolist() == [2, 0, 1, 3, 4]  # equal areas keep the store's order
    assert O.select(o, 2).tolist() == [2, 0]


# ---- the synthetic world's objects ------------------------------------------------------------


def test_synthetic_objects_of_a_hand_made_room():
    from bevbert_jax.synthetic import house as L
    from bevbert_jax.synthetic import layout
    from bevbert_jax.synthetic import render as R

    rooms = [L.Room(0, "bedroom", (-2.0, -2.0, 2.0, 2.0))]
    cabinet = L.Obj(0, "cabinet", 0, boxes=[(-0.5, 1.0, 0.0, 0.5, 1.4, 1.0)])  # ahead, low
    plant = L.Obj(1, "plant", 0, cyl=(1.0, 0.0, 0.25, 0.0, 1.2))  # east
    house = L.House(
        scan="hand",
        ceiling=2.5,
        camera_height=1.5,
        rooms=rooms,
        doors=[],
        walls=layout.build_walls(rooms, [], 2.5),
        objects=[cabinet, plant],
    )
    prims = R.Primitives(house)
    obs = R.render_viewpoint(prims, (0.0, 0.0, 1.5))
    enc = R.VisualEncoder(0, 16, 8, 0.1)
    o = R.object_observations(obs, house, enc, 0, prims.room_type, np.random.default_rng(0))
    area = o["sizes"][:, 0] * o["sizes"][:, 1]
    assert sorted(o["ids"].tolist()) == [0, 1] and np.all(np.diff(area) <= 0)
    cab, pl = (int(np.flatnonzero(o["ids"] == i)[0]) for i in (0, 1))
    # directions: the cabinet straight ahead and below the camera, the plant due east
    assert abs(float(geometry.wrap_angle(o["headings"][cab]))) < math.radians(3)
    assert o["elevations"][cab] < -math.radians(20)
    assert abs(float(o["headings"][pl]) - math.pi / 2) < math.radians(3)
    # the class distribution peaks at the object's kind
    assert np.argmax(o["logits"][cab]) == R.OBJECT_CLASSES.index("cabinet")
    assert np.argmax(o["logits"][pl]) == R.OBJECT_CLASSES.index("plant")
    assert o["feats"].shape == (2, 8) and o["logits"].shape == (2, len(R.OBJECT_CLASSES))
    # 1 m wide cabinet front 1 m ahead: 1 / tan(45 deg) of the 14-cell image width, 112 px
    assert 96 <= o["sizes"][cab, 0] <= 128
    again = R.object_observations(obs, house, enc, 0, prims.room_type, np.random.default_rng(0))
    np.testing.assert_array_equal(again["feats"], o["feats"])


# ---- the map builder on a hand-made world -----------------------------------------------------


def _objects(vp, image_size=(640, 480)):
    rows = SEEN[vp]
    ids = np.array([r[0] for r in rows])
    probs = np.stack([np.roll(np.array([0.6, 0.1, 0.1, 0.1, 0.1], np.float32), i % C) for i in ids])
    return O.Objects(
        ids,
        np.stack([np.full(D, i, np.float32) for i in ids]),
        probs,
        np.array([r[1] for r in rows], np.float32),
        np.array([r[2] for r in rows], np.float32),
        np.array([r[3:] for r in rows], np.float32),
        image_size,
    )


@pytest.fixture(scope="module")
def hand_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("objworld")
    conn = root / "connectivity"
    conn.mkdir()
    (conn / "toy_connectivity.json").write_text(
        json.dumps(scenes.to_connectivity(IDS, np.array(POS, float), EDGES))
    )
    rng = np.random.default_rng(0)
    obs = {
        ("toy", vp): dict(
            view_feats=rng.standard_normal((36, D)).astype(np.float16),
            grid_feats=rng.standard_normal((12, 14, 14, D)).astype(np.float16),
            depth=rng.uniform(0.3, 4.0, (12, 14, 14)).astype(np.float32),
            semantics=rng.integers(0, 42, (12, 14, 14)).astype(np.uint8),
        )
        for vp in IDS
    }
    store = observations.MemoryStore(obs)
    objs = O.MemoryObjectStore({("toy", vp): _objects(vp) for vp in SEEN}, D, C)
    path = ["A", "B", "C"]
    items = [
        InstrItem("1_30_0", "1", "toy", path, 0.0, "", [101, 2000, 102], obj_id=30),
        InstrItem("1_22_0", "1", "toy", path, 0.0, "", [101, 2001, 102], obj_id=22),
        InstrItem("1_21_0", "1", "toy", path, 0.0, "", [101, 2002, 102], obj_id=21),
    ]
    return dict(root=root, conn=conn, store=store, objects=objs, items=items)


def _build(world, out, **over):
    cfg = config_lib.load_config(
        "tiny",
        {"maps.kappa": "1", "model.obj_feat_dim": str(D), "model.obj_prob_size": str(C), **over},
    )
    inputs = inputs_lib.Inputs(
        world["items"],
        scenes.Scenes(world["conn"]),
        world["store"],
        dict(observations="memory"),
        world["objects"],
    )
    build.build_maps(cfg, out, inputs=inputs, shard_size=2, progress=False)
    return cfg, dataset.open_maps(out, store=world["store"], objects=world["objects"])


def _sample(ds, instr, t):
    i = int(np.flatnonzero((ds.samples[:, 0] == instr) & (ds.samples[:, 2] == t))[0])
    return ds[i], ds.meta(i)


def test_object_fields_by_hand(hand_world, tmp_path):
    cfg, ds = _build(hand_world, tmp_path / "maps")
    assert cfg.model.max_objects == 3
    x, meta = _sample(ds, 0, 2)  # target 30, at C
    assert meta["obj_ids"] == [[11, 10], [23, 21, 20], [30]]  # largest first, 22 dropped
    spec = batch_lib.batch_spec(cfg, tasks=("mrc", "og"))
    for k in ("obj_feats", "obj_angles", "obj_boxes", "obj_mask", "mrc_probs", "og_target"):
        assert x[k].shape == spec[k].shape and x[k].dtype == spec[k].dtype, k
    np.testing.assert_array_equal(x["obj_mask"].sum(1), [2, 3, 1, 0])
    np.testing.assert_array_equal(x["obj_feats"][1, :, 0], [23, 21, 20])
    assert not x["obj_feats"][3].any() and not x["obj_feats"][0, 2].any()
    # angles relative to the agent heading at each step: 0 at A and B, pi / 2 at C
    a = x["obj_angles"]
    np.testing.assert_allclose(a[0, 0], [0.0, -1.0, math.sin(0.2), math.cos(0.2)], atol=1e-6)
    np.testing.assert_allclose(
        a[0, 1], [math.sin(0.5), math.cos(0.5), math.sin(-0.1), math.cos(-0.1)], atol=1e-6
    )
    np.testing.assert_allclose(
        a[1, 1], [math.sin(-2.0), math.cos(-2.0), math.sin(0.1), math.cos(0.1)], atol=1e-6
    )
    np.testing.assert_allclose(a[2, 0], [0.0, 1.0, math.sin(0.3), math.cos(0.3)], atol=1e-6)
    # boxes [h / 480, w / 640, area share]
    np.testing.assert_allclose(x["obj_boxes"][1, 0], [30 / 480, 30 / 640, 900 / 307200])
    np.testing.assert_allclose(x["obj_boxes"][2, 0], [0.1, 0.1, 0.01])
    # OG: the target's slot at the current (last) step; MRC: that step's distributions
    cur = int(x["node_step_ids"].max()) - 1
    assert cur == 2 and int(x["og_target"]) == 0
    np.testing.assert_allclose(x["mrc_probs"][0], np.roll([0.6, 0.1, 0.1, 0.1, 0.1], 0))
    assert not x["mrc_probs"][1:].any()
    # a visited node averages its 36 views and its step's objects
    w = x["node_view_w"]
    for step, n_obj in enumerate([2, 3, 1]):
        node = int(np.flatnonzero(x["node_step_ids"] == step + 1)[0])
        assert w[node, 0] == pytest.approx(1 / (36 + n_obj))
        k = 37 + 3  # tokens per step: V + O
        assert sorted(x["node_view_idx"][node, 36 : 36 + n_obj]) == [
            step * k + 37 + o for o in range(n_obj)
        ]
    # target 22 is seen at B but dropped (smallest); nowhere at C
    assert int(_sample(ds, 1, 1)[0]["og_target"]) == -1
    assert int(_sample(ds, 1, 2)[0]["og_target"]) == -1
    # target 21 is slot 1 at B (prefix t = 1), absent at C
    xb, mb = _sample(ds, 2, 1)
    assert mb["target_obj"] == 21 and int(xb["og_target"]) == 1
    np.testing.assert_allclose(
        xb["mrc_probs"][:3, 0], [_objects("B").probs[k, 0] for k in (3, 1, 0)]
    )
    assert int(_sample(ds, 2, 2)[0]["og_target"]) == -1
    # the example builders agree: MRC masks and zeroes only current-step objects
    ex = T.ExampleBuilder(cfg)("mrc", x, np.random.default_rng(0))
    assert ex["mrc_mask"].tolist() == [True, False, False]
    assert not ex["obj_feats"][2, 0].any() and ex["obj_feats"][1].any()
    assert int(T.ExampleBuilder(cfg)("og", x, np.random.default_rng(0))["og_target"]) == 0


def test_world_frame_and_more_objects(hand_world, tmp_path):
    cfg, ds = _build(
        hand_world,
        tmp_path / "maps",
        **{"maps.view_angle_frame": "world", "model.max_objects": "4"},
    )
    x, meta = _sample(ds, 0, 2)
    assert meta["obj_ids"][1] == [23, 21, 20, 22]
    # absolute: the object at C keeps its heading pi / 2
    np.testing.assert_allclose(
        x["obj_angles"][2, 0], [1.0, 0.0, math.sin(0.3), math.cos(0.3)], atol=1e-6
    )
    assert int(_sample(ds, 1, 1)[0]["og_target"]) == 3  # 22 is kept now, in the last slot


def test_builder_without_an_object_store_names_the_key(hand_world, tmp_path):
    cfg = config_lib.load_config(
        "tiny", {"model.obj_feat_dim": str(D), "model.obj_prob_size": str(C)}
    )
    inputs = inputs_lib.Inputs(
        hand_world["items"],
        scenes.Scenes(hand_world["conn"]),
        hand_world["store"],
        dict(observations="memory"),
    )
    with pytest.raises(DataError, match="data.objects"):
        build.build_maps(cfg, tmp_path / "m", inputs=inputs, progress=False)


# ---- the round trip on a tiny synthetic REVERIE world -----------------------------------------

WORLD = [
    "world.train_houses=2",
    "world.val_seen_houses=1",
    "world.val_unseen_houses=1",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=2",
    "world.val_paths_per_house=1",
    "world.reverie_paths_per_house=3",
    "world.reverie_val_paths_per_house=1",
    "world.instructions_per_path=2",
    "world.val_instructions_per_path=2",
    "model.grid_feat_dim=16",
    "model.view_feat_dim=8",
    "model.max_objects=24",
    "maps.max_cands=16",
    "maps.max_nodes=48",
    "maps.max_steps=8",
    "maps.map_scale=7",
    "maps.cell_size=1.0",
]


@pytest.mark.slow  # a world, its REVERIE maps, the object model: ~35-60 s; -m slow
def test_synthetic_reverie_round_trip(tmp_path):
    jax = pytest.importorskip("jax")
    from bevbert_jax import synthetic
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain.losses import reduce_loss, task_losses

    cfg = config_lib.load_config(
        "tiny:dataset=reverie", [*WORLD, f"data.root={tmp_path / 'world'}"]
    )
    assert cfg.model.obj_feat_dim == cfg.model.view_feat_dim == 8
    synthetic.make_world(cfg, tmp_path / "world", progress=False, log=None)
    # the object file agrees with BBoxes.json: the same objects seen from each viewpoint
    bbox = json.loads((tmp_path / "world" / "REVERIE" / "BBoxes.json").read_text())
    store = O.open_objects(cfg)
    for key in list(bbox)[:10]:
        scan, vp = key.split("_")
        assert sorted(store.get(scan, vp).ids.tolist()) == sorted(int(k) for k in bbox[key])
    build.build_maps(cfg, tmp_path / "maps" / "train", split="train", progress=False)
    ds = dataset.open_maps(tmp_path / "maps", split="train")
    full = T.eligible_indices(ds, "og")
    hits = 0
    for i in full:
        x, meta = ds[int(i)], ds.meta(int(i))
        last = meta["obj_ids"][-1]
        want = last.index(meta["target_obj"]) if meta["target_obj"] in last else -1
        assert int(x["og_target"]) == want
        hits += want >= 0
    assert hits >= len(full) // 2  # REVERIE goals see their target (kept: 24 per step)
    builder = T.ExampleBuilder(cfg)
    idx = [int(i) for i in full[:4]]
    model = bevbert.from_config(cfg)
    params = None
    for task in ("mrc", "og"):
        b = T.collate([builder.example(ds, i, task, seed=0) for i in idx])
        if params is None:
            params = bevbert.init_params(model, cfg, jax.random.key(0))
        out = model.apply({"params": params}, b, task)
        values, weights = task_losses(task, out, b)
        loss = float(reduce_loss(values, weights))
        assert np.isfinite(loss) and loss > 0 and float(weights.sum()) > 0, task
