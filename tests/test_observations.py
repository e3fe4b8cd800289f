"""Observation stores: our sharded array store (round trip, shards, crash safety, resume), the
authors' HDF5 layouts (reshape, depth scale, semantics), composite and copy, and the errors."""

from __future__ import annotations

import json
import pickle

import h5py
import numpy as np
import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.world import observations as obs

FIELDS = {
    "view_feats": (36, 8),
    "grid_feats": (12, 14, 14, 4),
    "depth": (12, 14, 14),
    "semantics": (12, 14, 14),
}


def _sample(rng, i):
    return {
        "view_feats": rng.normal(size=(36, 8)),
        "grid_feats": rng.normal(size=(12, 14, 14, 4)),
        "depth": rng.uniform(0, 10, size=(12, 14, 14)),
        "semantics": rng.integers(0, 42, size=(12, 14, 14)) if i else np.full((12, 14, 14), 41),
    }


KEYS = [("scanA", f"vp{i}") for i in range(5)] + [("scanB", "vpX"), ("scanB", "vpY")]


@pytest.fixture
def written(tmp_path):
    rng = np.random.default_rng(0)
    data = {k: _sample(rng, i) for i, k in enumerate(KEYS)}
    out = tmp_path / "store"
    with obs.ArrayStoreWriter(out, FIELDS, shard_size=3) as w:
        for (scan, vp), d in data.items():
            w.add(scan, vp, **d)
    return out, data


def test_array_store_round_trip(written):
    out, data = written
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["num_keys"] == 7
    assert [s["count"] for s in m["shards"]] == [3, 3, 1]
    # default dtypes: features float16, depth float32, semantics uint8
    assert m["fields"]["grid_feats"] == {"shape": [12, 14, 14, 4], "dtype": "<f2"}
    assert m["fields"]["semantics"]["dtype"] == "|u1"
    # shard files are plain .npy, readable without the store
    raw = np.load(out / "shard-00001.depth.npy")
    assert raw.shape == (3, 12, 14, 14) and raw.dtype == np.float32
    np.testing.assert_array_equal(raw[1], data[KEYS[4]]["depth"].astype(np.float32))
    assert np.load(out / "shard-00002.grid_feats.npy").shape == (1, 12, 14, 14, 4)
    assert not list(out.glob("*.partial"))

    store = obs.open_store(out)
    assert isinstance(store, obs.ArrayStore)
    assert store.keys() == KEYS and len(store) == 7 and ("scanB", "vpY") in store
    assert ("scanB", "vpZ") not in store
    assert store.fields["view_feats"] == ((36, 8), np.dtype(np.float16))
    for (scan, vp), d in data.items():
        got = store.get(scan, vp)
        assert set(got) == set(FIELDS)
        np.testing.assert_array_equal(got["view_feats"], d["view_feats"].astype(np.float16))
        np.testing.assert_array_equal(got["grid_feats"], d["grid_feats"].astype(np.float16))
        np.testing.assert_array_equal(got["depth"], d["depth"].astype(np.float32))
        np.testing.assert_array_equal(got["semantics"], d["semantics"].astype(np.uint8))
    only = store.get("scanA", "vp2", fields=("depth",))
    assert list(only) == ["depth"]
    only["depth"][:] = -1  # a fresh array: the store is unchanged
    assert store.get("scanA", "vp2", ["depth"])["depth"].min() >= 0
    many = store.get_many([("scanB", "vpY"), ("scanA", "vp0")], ["semantics", "depth"])
    assert many["depth"].shape == (2, 12, 14, 14)
    np.testing.assert_array_equal(many["semantics"][1], np.full((12, 14, 14), 41, np.uint8))


def test_array_store_errors(written, tmp_path):
    out, data = written
    store = obs.open_store(out)
    with pytest.raises(DataError, match=r"has no viewpoint vpZ of scan scanB") as e:
        store.get("scanB", "vpZ")
    assert str(out) in str(e.value)
    with pytest.raises(DataError, match="has no field rgb"):
        store.get("scanA", "vp0", ["rgb"])
    with pytest.raises(DataError, match="already holds an array store; pass mode='a'"):
        obs.ArrayStoreWriter(out, FIELDS)
    w = obs.ArrayStoreWriter(tmp_path / "w", {"depth": (12, 14, 14), "semantics": (12, 14, 14)})
    ok = {"depth": np.zeros((12, 14, 14)), "semantics": np.zeros((12, 14, 14), int)}
    with pytest.raises(DataError, match=r"depth of s/v has shape \(14, 14\)"):
        w.add("s", "v", depth=np.zeros((14, 14)), semantics=ok["semantics"])
    with pytest.raises(DataError, match="missing semantics"):
        w.add("s", "v", depth=ok["depth"])
    with pytest.raises(DataError, match=r"values outside 0\.\.255"):
        w.add("s", "v", depth=ok["depth"], semantics=np.full((12, 14, 14), 300))
    w.add("s", "v", **ok)
    with pytest.raises(DataError, match="was already added"):
        w.add("s", "v", **ok)
    w.close()
    w16 = obs.ArrayStoreWriter(tmp_path / "f16", {"grid_feats": (2,)})
    with pytest.raises(DataError, match="exceeds the float16 range"):
        w16.add("s", "v", grid_feats=np.array([1.0, 1e6]))
    with pytest.raises(DataError, match="has non-finite values"):
        w16.add("s", "v", grid_feats=np.array([1.0, np.nan]))
    with pytest.raises(DataError, match="has no manifest.json"):
        obs.open_store(tmp_path)
    with pytest.raises(DataError, match="does not exist"):
        obs.open_store(tmp_path / "nowhere")
    # overwrite replaces the old store entirely
    with obs.ArrayStoreWriter(out, {"depth": (12, 14, 14)}, overwrite=True) as w2:
        w2.add("s", "v", depth=np.ones((12, 14, 14)))
    again = obs.open_store(out)
    assert again.keys() == [("s", "v")] and list(again.fields) == ["depth"]
    assert not list(out.glob("shard-*.view_feats.npy"))


def test_crash_leaves_only_whole_shards_and_resume(tmp_path):
    out = tmp_path / "store"
    spec = {"depth": (12, 14, 14)}
    val = lambda i: np.full((12, 14, 14), float(i), np.float32)
    w = obs.ArrayStoreWriter(out, spec, shard_size=2)
    for i in range(3):
        w.add("s", f"v{i}", depth=val(i))
    # "crash": the writer is abandoned without close(); the half shard (v2) is in a .partial
    assert list(out.glob("*.partial"))
    del w
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"] and [s["count"] for s in m["shards"]] == [2]
    with pytest.raises(DataError, match="is incomplete"):
        obs.open_store(out)
    part = obs.open_store(out, allow_incomplete=True)
    assert part.keys() == [("s", "v0"), ("s", "v1")]
    # resume: keys already stored are `in` the writer; .partial leftovers are removed
    with obs.ArrayStoreWriter(out, spec, shard_size=2, mode="a") as w:
        assert ("s", "v1") in w and ("s", "v2") not in w
        assert not list(out.glob("*.partial"))
        for i in range(5):
            if ("s", f"v{i}") not in w:
                w.add("s", f"v{i}", depth=val(i))
    store = obs.open_store(out)
    assert len(store) == 5
    for i in range(5):
        assert float(store.get("s", f"v{i}")["depth"][3, 4, 5]) == float(i)
    # an exception inside `with` keeps whole rows but never marks the store complete
    with pytest.raises(RuntimeError), obs.ArrayStoreWriter(tmp_path / "e", spec) as w:
        w.add("s", "a", depth=val(7))
        raise RuntimeError("boom")
    e = obs.open_store(tmp_path / "e", allow_incomplete=True)
    assert e.keys() == [("s", "a")] and not e.manifest["complete"]
    with pytest.raises(DataError, match="holds fields depth"):
        obs.ArrayStoreWriter(out, {"depth": (12, 14, 14), "semantics": (12, 14, 14)}, mode="a")


# ---- the authors' HDF5 layouts ---------------------------------------------------------------


@pytest.fixture
def authors_files(tmp_path):
    """Small files in the layouts of MarSaKi/VLN-BEVBert's precompute_features scripts."""
    rng = np.random.default_rng(1)
    keys = [("17DRP5sb8fy", "00ebbf37"), ("17DRP5sb8fy", "0a2b5c9d"), ("2azQ1b91cZZ", "ffe0")]
    raw = {"grid": {}, "depth": {}, "sem": {}, "view": {}}
    paths = {
        "grid": tmp_path / "vit_b16_224_clip_patch.hdf5",
        "depth": tmp_path / "depth_14x14.hdf5",
        "sem": tmp_path / "semantic_14x14.hdf5",
        "view": tmp_path / "pth_vit_base_patch16_224_clip.hdf5",
    }
    for scan, vp in keys:
        k = f"{scan}_{vp}"
        raw["grid"][k] = rng.normal(size=(12, 196, 5)).astype(np.float16)
        raw["depth"][k] = rng.uniform(0, 1, size=(12, 14, 14)).astype(np.float32)
        raw["sem"][k] = rng.integers(0, 40, size=(12, 14, 14)).astype(np.uint8)
        raw["view"][k] = rng.normal(size=(36, 6 + 3)).astype(np.float32)  # 6 feats + 3 logits
    for name, p in paths.items():
        with h5py.File(p, "w") as f:
            for k, a in raw[name].items():
                f.create_dataset(k, data=a, compression="gzip" if name in ("grid", "sem") else None)
    return keys, raw, paths


def test_h5_authors_layouts(authors_files):
    keys, raw, paths = authors_files
    grid = obs.open_store(paths["grid"])
    depth = obs.open_store(paths["depth"])
    sem = obs.open_store(paths["sem"])
    view = obs.open_store(paths["view"], feat_dim=6)
    assert [s.field for s in (grid, depth, sem, view)] == [
        "grid_feats",
        "depth",
        "semantics",
        "view_feats",
    ]
    assert grid._handle is None  # nothing opened until first use
    assert grid.fields == {"grid_feats": ((12, 14, 14, 5), np.dtype(np.float16))}
    assert sorted(grid.keys()) == sorted(keys) and keys[2] in grid and ("x", "y") not in grid
    handle = grid._handle
    scan, vp = keys[1]
    k = f"{scan}_{vp}"
    g = grid.get(scan, vp)["grid_feats"]
    assert grid._handle is handle  # the same handle is reused
    # patch p of view v is row p // 14, column p % 14
    for v, r, c in [(0, 0, 0), (3, 0, 13), (11, 13, 0), (7, 6, 9)]:
        np.testing.assert_array_equal(g[v, r, c], raw["grid"][k][v, 14 * r + c])
    d = depth.get(scan, vp)["depth"]
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, raw["depth"][k] * 10.0, rtol=1e-6)
    s = sem.get(scan, vp)["semantics"]
    r = raw["sem"][k]
    assert (s[r == 0] == 40).all() and (s[r != 0] == r[r != 0]).all()  # 0 (misc) -> 40
    assert (obs.H5Store(paths["sem"], semantic_zero_as=0).get(scan, vp)["semantics"] == r).all()
    vf = view.get(scan, vp)["view_feats"]
    np.testing.assert_array_equal(vf, raw["view"][k][:, :6])
    assert obs.open_store(paths["view"]).fields["view_feats"][0] == (36, 9)
    # pickling (e.g. to data-loader workers) drops the open handle and re-opens on use
    clone = pickle.loads(pickle.dumps(grid))
    np.testing.assert_array_equal(clone.get(scan, vp)["grid_feats"], g)


def test_h5_errors(authors_files, tmp_path):
    keys, raw, paths = authors_files
    depth = obs.open_store(paths["depth"])
    with pytest.raises(
        DataError,
        match=r"depth_14x14\.hdf5 has no viewpoint nope of scan "
        r"17DRP5sb8fy",
    ):
        depth.get("17DRP5sb8fy", "nope")
    with pytest.raises(DataError, match="does not exist; download the authors'"):
        obs.open_store(tmp_path / "semantic_14x14_missing.hdf5")
    metres = tmp_path / "depth_metres.h5"
    with h5py.File(metres, "w") as f:
        f.create_dataset("s_v", data=np.full((12, 14, 14), 4.0, np.float32))
    with pytest.raises(DataError, match="pass depth_scale=1.0"):
        obs.open_store(metres).get("s", "v")
    assert obs.open_store(metres, depth_scale=1.0).get("s", "v")["depth"].max() == 4.0
    with pytest.raises(DataError, match="pass field="):
        obs.open_store(tmp_path / "depth_metres.h5", field="rgb")
    odd = tmp_path / "features.h5"
    with h5py.File(odd, "w") as f:
        f.create_dataset("s_v", data=np.zeros((12, 14, 14), np.float32))
    with pytest.raises(DataError, match="field None unknown; pass field="):
        obs.open_store(odd)
    with pytest.raises(DataError, match=r"expected \[36, F\] view features"):
        obs.open_store(odd, field="view_feats").get("s", "v")
    notes = tmp_path / "notes.txt"
    notes.write_text("x")
    with pytest.raises(DataError, match="neither an HDF5 file"):
        obs.open_store(notes)
    with pytest.raises(DataError, match="unknown option"):
        obs.open_store(paths["depth"], depth_scal=10)


def test_composite_and_copy(authors_files, tmp_path):
    keys, raw, paths = authors_files
    # semantics from our own store holding only two of the three viewpoints
    with obs.ArrayStoreWriter(tmp_path / "sem", {"semantics": (12, 14, 14)}) as w:
        for scan, vp in keys[:2]:
            w.add(scan, vp, semantics=np.full((12, 14, 14), 7))
    comp = obs.open_store(
        {"grid_feats": paths["grid"], "depth": paths["depth"], "semantics": tmp_path / "sem"}
    )
    assert isinstance(comp, obs.CompositeStore)
    assert set(comp.fields) == {"grid_feats", "depth", "semantics"}
    assert comp.keys() == [k for k in obs.open_store(paths["grid"]).keys() if k in keys[:2]]
    assert keys[0] in comp and keys[2] not in comp
    scan, vp = keys[0]
    got = comp.get(scan, vp)
    np.testing.assert_allclose(got["depth"], raw["depth"][f"{scan}_{vp}"] * 10, rtol=1e-6)
    assert (got["semantics"] == 7).all() and got["grid_feats"].shape == (12, 14, 14, 5)
    assert list(comp.get(scan, vp, ["depth"])) == ["depth"]
    with pytest.raises(DataError, match="has no viewpoint ffe0 of scan 2azQ1b91cZZ"):
        comp.get(*keys[2])
    with pytest.raises(DataError, match="has no field depth"):
        obs.CompositeStore({"depth": obs.open_store(tmp_path / "sem")})
    # copy the authors' files into our shards (features float16)
    src = obs.open_store({"grid_feats": paths["grid"], "depth": paths["depth"]})
    copied = obs.copy_store(src, tmp_path / "copy", shard_size=2, progress=False)
    assert copied.keys() == src.keys() and len(copied.manifest["shards"]) == 2
    assert copied.fields["grid_feats"] == ((12, 14, 14, 5), np.dtype(np.float16))
    for scan, vp in keys:
        a, b = copied.get(scan, vp), src.get(scan, vp)
        np.testing.assert_array_equal(a["grid_feats"], b["grid_feats"])
        np.testing.assert_array_equal(a["depth"], b["depth"])


def test_memory_store():
    d = {("s", "v"): {"depth": np.ones((12, 14, 14), np.float32)}}
    m = obs.open_store(obs.MemoryStore(d))
    assert m.fields == {"depth": ((12, 14, 14), np.dtype(np.float32))}
    assert ("s", "v") in m and m.keys() == [("s", "v")]
    assert m.get("s", "v")["depth"].sum() == 12 * 14 * 14
    with pytest.raises(DataError, match="has no viewpoint w of scan s"):
        m.get("s", "w")
    with pytest.raises(DataError, match="entry"):
        obs.MemoryStore({**d, ("s", "w"): {"depth": np.ones((12, 14), np.float32)}})


def test_absorb_moves_another_stores_shards_and_keeps_their_checksums(tmp_path):
    from bevbert_jax.world.observations import ArrayStore, ArrayStoreWriter

    fields = {"depth": ((2, 2), "float32")}
    rows = {("s", f"v{i}"): np.full((2, 2), i, np.float32) for i in range(5)}
    with ArrayStoreWriter(tmp_path / "part", fields, shard_size=2) as w:
        for (s, v), a in list(rows.items())[2:]:
            w.add(s, v, depth=a)
    with ArrayStoreWriter(tmp_path / "main", fields, shard_size=2) as w:
        for (s, v), a in list(rows.items())[:2]:
            w.add(s, v, depth=a)
        assert w.absorb(tmp_path / "part") == 3
    assert not (tmp_path / "part" / "manifest.json").exists()
    assert not list((tmp_path / "part").glob("*.npy"))
    merged = ArrayStore(tmp_path / "main")
    assert sorted(merged.keys()) == sorted(rows)
    for (s, v), a in rows.items():
        np.testing.assert_array_equal(merged.get(s, v)["depth"], a)
    assert merged.verify() == []
    with ArrayStoreWriter(tmp_path / "again", fields) as w:
        w.add("s", "v0", depth=rows[("s", "v0")])
    with ArrayStoreWriter(tmp_path / "main", fields, mode="a") as w:
        with pytest.raises(DataError, match="both hold s_v0"):
            w.absorb(tmp_path / "again")
    with ArrayStoreWriter(tmp_path / "other", {"depth": ((3,), "float32")}) as w:
        w.add("s", "x", depth=np.zeros(3, np.float32))
    with ArrayStoreWriter(tmp_path / "main", fields, mode="a") as w:
        with pytest.raises(DataError, match="only stores of the same fields merge"):
            w.absorb(tmp_path / "other")
