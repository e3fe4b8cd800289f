"""extract-features end to end on the built-in world: skyboxes written by make-skyboxes, read
back as Matterport's, give the world's own depth, and a store build-maps takes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import assert_same_shards, mid_shard, run_cli

from bevbert_jax import main as cli
from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.features import encode, skybox
from bevbert_jax.models import vit
from bevbert_jax.world import observations
from tests.test_features_encoders import _random_state

SCAN = "syn0000"  # the small world's train house (7 viewpoints)
SMALL = ("world.train_houses=1", "world.rooms_min=2", "world.rooms_max=3")


def _weights(path, seed=0, family="clip"):
    """A one-block, 64-wide ViT on 56 px images (14 x 14 patches of 4 px), as an .npz."""
    base = vit.CLIP_B16 if family == "clip" else vit.IMAGENET_B16
    clip = family == "clip"
    sizes = dict(
        width=64, layers=1, heads=1, mlp=64, proj_dim=16 * clip, num_classes=5 * (not clip)
    )
    sizes.update(image=56, patch=4)
    cfg = dataclasses.replace(base, **sizes)
    np.savez(path, **_random_state(cfg, np.random.default_rng(seed), family))
    return path


@pytest.fixture(scope="module")
def extracted(tmp_path_factory):
    from bevbert_jax import synthetic

    base = tmp_path_factory.mktemp("extract")
    world = base / "world"
    flags = [f"data.root={world}", *testing.TINY_WORLD, *SMALL]
    synthetic.make_world(config_lib.load_config("tiny", flags), world, progress=False, log=None)
    argv = ["make-skyboxes", "--world", str(world), "--scan", SCAN, "--size", "64", "--no-progress"]
    assert cli.main(argv) == 0
    weights = _weights(base / "clip_tiny.npz")
    store = base / "feat"
    argv = [
        "extract-features", "--weights", str(weights), "--scans", str(world / "scans"),
        "--observations", str(store), "--semantics", str(world / "observations"),
        "--scan", SCAN, "--view-size", "30x40", "--batch", "1", "--no-progress",
        "--config", "tiny", f"--config.data.root={world}",
    ]  # fmt: skip
    assert cli.main(argv) == 0
    return world, store, argv, flags


def test_extracted_depth_is_the_worlds_and_semantics_are_copied(extracted):
    world, store, _, _ = extracted
    ours, theirs = observations.open_store(store), observations.open_store(world / "observations")
    keys = ours.keys()
    assert len(keys) == 7 and {s for s, _ in keys} == {SCAN}
    assert set(keys) <= set(theirs.keys())
    rel = []
    for k in keys:
        a, b = ours.get(*k), theirs.get(*k)
        assert a["view_feats"].shape == (36, 16) and a["grid_feats"].shape == (12, 14, 14, 64)
        np.testing.assert_array_equal(a["semantics"], b["semantics"])
        assert np.all(a["depth"] > 0)
        r = np.abs(a["depth"] - b["depth"]) / b["depth"]
        assert np.median(r) < 0.01, k  # the world: one ray per cell centre; ours: a 16 x 16 mean
        rel.append(r)
    rel = np.concatenate([r.ravel() for r in rel])
    assert np.quantile(rel, 0.9) < 0.05
    assert np.isfinite(ours.get(*keys[0])["view_feats"].astype(np.float32)).all()


def test_a_rerun_resumes_and_other_weights_are_refused(extracted, capsys, tmp_path):
    world, store, argv, _ = extracted
    before = json.loads((store / "manifest.json").read_text())
    assert cli.main(argv) == 0
    assert "0 viewpoints extracted" in capsys.readouterr().out
    assert json.loads((store / "manifest.json").read_text())["shards"] == before["shards"]
    other = list(argv)
    other[other.index("--weights") + 1] = str(_weights(tmp_path / "other.npz", seed=1))
    assert cli.main(other) == 2
    err = capsys.readouterr().err.strip()
    assert "made otherwise (grid, views differ)" in err and len(err.splitlines()) == 1


# slow (8 s) for CI's 10 minutes; the merge itself (ArrayStoreWriter.absorb) is tested in
# test_observations.py
@pytest.mark.slow
def test_two_hosts_extract_halves_and_merge_into_the_same_store(extracted, tmp_path):
    from bevbert_jax.features import extract

    world, store, argv, _ = extracted
    enc = encode.Encoder("clip-vit-b16", argv[argv.index("--weights") + 1])
    attrs = json.loads((store / "manifest.json").read_text())["attrs"]
    out = tmp_path / "merged"
    kw = dict(scans=[SCAN], semantics=observations.open_store(world / "observations"),
              pano=extract.render.ViewSpec(30, 40, 60.0, tuple(range(36))), progress=False,
              barrier=lambda: None)  # fmt: skip
    conn = world / "connectivity"
    one = extract.extract_features(
        world / "scans", conn, out, enc, enc, attrs, process=(1, 2), **kw
    )
    assert one["written"] == 3 and not (out / "manifest.json").exists()
    zero = extract.extract_features(
        world / "scans", conn, out, enc, enc, attrs, process=(0, 2), **kw
    )
    assert zero["written"] == 4 and sorted(p.name for p in out.iterdir() if p.is_dir()) == []
    merged, single = observations.open_store(out), observations.open_store(store)
    assert sorted(merged.keys()) == sorted(single.keys())
    for k in single.keys():
        a, b = merged.get(*k), single.get(*k)
        for f in b:
            np.testing.assert_allclose(a[f].astype(np.float32), b[f].astype(np.float32),
                                       rtol=1e-3, atol=1e-3, err_msg=f)  # fmt: skip
    assert merged.verify() == []


def test_build_maps_takes_the_extracted_store(extracted, tmp_path):
    from bevbert_jax.maps import build, dataset

    world, store, _, flags = extracted
    over = [*flags, f"data.observations={store}", "model.view_feat_dim=16",
            "model.grid_feat_dim=64"]  # fmt: skip
    cfg = config_lib.load_config("tiny", over)
    build.build_maps(cfg, tmp_path / "maps" / "train", split="train", progress=False)
    ds = dataset.open_maps(tmp_path / "maps", split="train")
    build.build_maps(config_lib.load_config("tiny", flags), tmp_path / "own" / "train",
                     split="train", progress=False)  # fmt: skip
    own = dataset.open_maps(tmp_path / "own", split="train")
    assert len(ds) == len(own) > 0  # every sample of the world's own store, none dropped
    agree = []
    for i in range(len(ds)):
        a, b = ds[i], own[i]
        for k in ("txt_ids", "hsap_target", "node_cell", "node_dists"):  # depth moves none
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a["map_feats"].shape[-1] == 64
        agree.append(np.mean(a["map_mask"] == b["map_mask"]))  # cells observed: from depth
    assert np.mean(agree) > 0.95, np.mean(agree)


def test_the_authors_hdf5_layout_reads_back(extracted, tmp_path, capsys):
    world, store, argv, _ = extracted
    ours = observations.open_store(store)
    assert cli.main([*argv, "--hdf5", str(tmp_path)]) == 0  # the store is complete: files only
    names = {"view_feats": "pth_vit_base_patch16_224_clip.hdf5",
             "grid_feats": "vit_b16_224_clip_patch.hdf5", "depth": "depth_14x14.hdf5",
             "semantics": "semantic_14x14.hdf5"}  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names.values())
    back = {f: observations.H5Store(tmp_path / n, field=f) for f, n in names.items()}
    for k in ours.keys():
        a = ours.get(*k)
        np.testing.assert_array_equal(back["view_feats"].get(*k)["view_feats"], a["view_feats"])
        np.testing.assert_array_equal(back["grid_feats"].get(*k)["grid_feats"], a["grid_feats"])
        np.testing.assert_allclose(back["depth"].get(*k)["depth"], np.minimum(a["depth"], 10.0),
                                   rtol=1e-6)  # fmt: skip
        s = a["semantics"]
        want = np.where((s >= 1) & (s <= 39), s, 40)  # their 0 is misc, read back as 40
        np.testing.assert_array_equal(back["semantics"].get(*k)["semantics"], want)
    capsys.readouterr()
    assert cli.main([*argv, "--hdf5", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "pth_vit_base_patch16_224_clip.hdf5 exists" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(DataError, match="exists"):
        observations.write_authors_files(
            ours, tmp_path, {"depth": "depth_14x14.hdf5"}, progress=False
        )


def test_user_errors_are_one_line(extracted, capsys, tmp_path):
    world, store, argv, _ = extracted

    def fails(args, *needles):
        assert cli.main(args) == 2
        err = capsys.readouterr().err.strip()
        assert "Traceback" not in err and len(err.splitlines()) == 1, err
        for n in needles:
            assert n in err, err

    swap = lambda flag, value: [value if a == argv[argv.index(flag) + 1] else a for a in argv]  # noqa: E731
    fails(swap("--weights", str(tmp_path / "none.pt")), "encoder weights not found")
    fails(swap("--scans", str(tmp_path / "nowhere")), "--scans", "does not exist")
    fails(swap("--observations", str(world / "observations")), "did not write", "another folder")
    fails(swap("--view-size", "big"), "HEIGHTxWIDTH")
    timm = _weights(tmp_path / "timm.npz", family="timm")
    fails(swap("--weights", str(timm)), "no visual.conv1.weight", "not a clip-vit-b16 encoder")
    fails(["make-skyboxes", "--world", str(tmp_path)], "not a synthetic world")
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(world, broken, ignore=shutil.ignore_patterns("scans", "observations", "maps*"))
    conn = broken / "connectivity" / f"{SCAN}_connectivity.json"
    conn.write_text(json.dumps(json.loads(conn.read_text())[1:]))
    fails(["make-skyboxes", "--world", str(broken), "--scan", SCAN], "lacks viewpoint", "damaged")


def test_full_size_faces_and_the_encoder_sizes_are_read_as_stored(tmp_path):
    rgb = (
        np.zeros((6, 16, 16, 3), np.uint8) + np.arange(6, dtype=np.uint8)[:, None, None, None] * 40
    )
    for i, p in enumerate(skybox.face_paths(tmp_path, "s", "v")):
        from PIL import Image

        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgb[i]).save(p, quality=95)
    back = skybox.read_faces(tmp_path, "s", "v", source="full")
    assert np.abs(back.astype(int) - rgb).max() <= 2
    state = encode.load_state(_weights(tmp_path / "w.npz", family="timm"))
    cfg = encode.config_from_state(state, "imagenet-vit-b16")
    assert (cfg.width, cfg.layers, cfg.heads, cfg.mlp, cfg.num_classes) == (64, 1, 1, 64, 5)
    assert (cfg.image, cfg.patch, cfg.resize, cfg.act) == (56, 4, 62, "gelu")
    with pytest.raises(DataError, match="unknown encoder"):
        encode.config_from_state(state, "resnet")


def test_preprocess_resizes_as_pil_and_crops_as_torchvision():
    from PIL import Image

    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (30, 40, 3)).astype(np.uint8)
    img = np.asarray(Image.fromarray(small).resize((640, 480), Image.BILINEAR))  # smooth-ish
    cfg = vit.CLIP_B16
    got = np.asarray(encode.preprocess(img[None].astype(np.float32), cfg))[0]
    ref = Image.fromarray(img).resize((298, 224), Image.BICUBIC)  # short side 224, 640 * 224 / 480
    ref = np.asarray(ref)[:, 37 : 37 + 224].astype(np.float32)
    ref = (ref / 255.0 - np.asarray(cfg.mean)) / np.asarray(cfg.std)
    err = np.abs(got - ref) * np.asarray(cfg.std) * 255.0  # in 8-bit levels
    assert got.shape == (224, 224, 3)
    assert np.median(err) <= 1.0 and np.quantile(err, 0.99) <= 3.0


@pytest.mark.slow
def test_extract_features_killed_mid_shard_resumes_to_the_same_store(extracted, tmp_path):
    """kill -9 while a shard is being written (one finished, the next's ``.partial`` there):
    the rerun's store holds the shard files of an uninterrupted extraction, byte for byte."""
    argv = extracted[2]
    i = argv.index("--observations") + 1

    def cmd(out):
        return [*argv[:i], str(out), *argv[i + 1 :], "--shard-size", "2"]

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    run_cli(cmd(whole))
    assert run_cli(cmd(killed), kill_when=lambda: mid_shard(killed)), "it ended unkilled"
    run_cli(cmd(killed))
    assert_same_shards(killed, whole)


def test_a_bad_pose_and_a_skybox_of_another_size_are_one_line(extracted, capsys, tmp_path):
    """Each names its file; the other viewpoints are extracted, and a rerun after the odd
    skybox is remade adds it: the store an undisturbed run writes."""
    import shutil

    from PIL import Image

    world, store, argv, _ = extracted
    copy = tmp_path / "world"
    shutil.copytree(world, copy, ignore=shutil.ignore_patterns("maps*"))
    args = [a.replace(str(world), str(copy)) for a in argv]
    i = args.index("--observations") + 1
    out = tmp_path / "feat"
    args[i] = str(out)
    args += ["--shard-size", "2"]
    conn = copy / "connectivity" / f"{SCAN}_connectivity.json"
    vps = json.loads(conn.read_text())
    odd = skybox.small_path(copy / "scans", SCAN, vps[3]["image_id"])
    good = odd.read_bytes()
    Image.fromarray(np.zeros((32, 6 * 32, 3), np.uint8)).save(odd)
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert f"another size than the other viewpoints', e.g. {odd} (faces of 32 pixels" in err
    assert "the others' 64)" in err
    assert "the other 6 viewpoints are written" in err
    kept = observations.open_store(out, allow_incomplete=True)
    assert len(kept.keys()) == 6 and (SCAN, vps[3]["image_id"]) not in kept.keys()
    odd.write_bytes(good)
    assert cli.main(args) == 0
    assert "6 viewpoints already extracted; 1 to go" in capsys.readouterr().out
    a, b = observations.open_store(out), observations.open_store(store)
    assert sorted(a.keys()) == sorted(b.keys())
    for key in b.keys():
        x, y = a.get(*key), b.get(*key)
        assert all(np.array_equal(x[f], y[f]) for f in y)

    bent = json.loads(conn.read_text())
    bent[2]["pose"] = [2 * v for v in bent[2]["pose"][:12]] + bent[2]["pose"][12:]
    conn.write_text(json.dumps(bent))
    args[i] = str(tmp_path / "feat2")
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(conn) in err, err
    assert f"viewpoint {bent[2]['image_id']}" in err and "is not a rotation" in err
    bent[2]["pose"] = bent[2]["pose"][:15]
    conn.write_text(json.dumps(bent))
    assert cli.main(args) == 2
    assert "16 finite numbers" in capsys.readouterr().err


def _undistorted_from_faces(scans, scan, vp, pose_rot, depth_faces, size=(64, 80)):
    """Matterport's 18 undistorted depth images of a viewpoint (3 pitches x 6 yaws, 90 x 75
    degrees, planar 0.25 mm units) sampled nearest from its depth faces, and their .conf lines."""
    from PIL import Image

    from bevbert_jax.features import camera_depth

    h, w = size
    fx, fy, cx, cy = w / 2, (h / 2) / np.tan(np.radians(37.5)), w / 2 - 0.5, h / 2 - 0.5
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    cam = np.stack([(xs - cx) / fx, -(ys - cy) / fy, -np.ones((h, w))], -1)
    r15 = pose_rot @ camera_depth.I15_TO_POSE
    s = depth_faces.shape[1]
    lines = []
    for c, pitch in enumerate((50.0, 0.0, -50.0)):
        lines.append(f"intrinsics_matrix {fx} 0 {cx} 0 {fy} {cy} 0 0 1")
        for a in range(6):
            y, p = np.radians(60.0 * (a - 5)), np.radians(pitch)  # yaw about the camera's up
            ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
            rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
            rot = r15 @ ry @ rx
            pose_dirs = cam @ (pose_rot.T @ rot).T  # the rays in the skybox pose frame
            proj = np.einsum("hwk,fak->hwfa", pose_dirs, skybox.FACE_AXES)
            f = proj[..., 2].argmax(-1)
            sel = np.take_along_axis(proj, f[..., None, None], -2)[..., 0, :]
            u = np.clip(np.round((sel[..., 0] / sel[..., 2] + 1) * s / 2 - 0.5), 0, s - 1)
            v = np.clip(np.round((sel[..., 1] / sel[..., 2] + 1) * s / 2 - 0.5), 0, s - 1)
            euclid = depth_faces[f, v.astype(int), u.astype(int)]
            planar = euclid / np.linalg.norm(cam, axis=-1)
            png = scans / scan / camera_depth.DEPTH_DIR / f"{vp}_d{c}_{a}.png"
            png.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.round(planar * 4000).astype(np.uint16)).save(png)
            t = np.eye(4)
            t[:3, :3] = rot
            nums = " ".join(f"{x:.9f}" for x in t.reshape(-1))
            lines.append(f"scan {png.name} {vp}_i{c}_{a}.jpg {nums}")
    return lines


def test_from_matterports_files_alone_to_the_authors_four_files(extracted, tmp_path):
    """Only the _sami.jpg faces, the undistorted depth images and the camera parameters (no
    simulator script's strips): extract-features --hdf5, with its defaults, writes the authors'
    four files, with the depth of the depth skyboxes they were made from."""
    import shutil

    from PIL import Image

    from bevbert_jax.features import camera_depth

    world, store, argv, _ = extracted
    scans = tmp_path / "scans"
    vps = json.loads((world / "connectivity" / f"{SCAN}_connectivity.json").read_text())
    lines = []
    for v in vps:
        vp = v["image_id"]
        faces = skybox.read_faces(world / "scans", SCAN, vp)
        for k, p in enumerate(skybox.face_paths(scans, SCAN, vp)):
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(faces[k]).save(p, quality=95)
        depth = skybox.read_depth(world / "scans", SCAN, vp)
        rot = skybox.pose_rotation(v["pose"])
        lines += _undistorted_from_faces(scans, SCAN, vp, rot, depth)
    conf = camera_depth.conf_path(scans, SCAN)
    conf.parent.mkdir(parents=True)
    conf.write_text("dataset matterport\n" + "\n".join(lines) + "\n")
    assert not list(scans.rglob("*_small.*"))  # no strip of the simulator's scripts
    args = list(argv)
    args[args.index("--scans") + 1] = str(scans)
    args[args.index("--observations") + 1] = str(tmp_path / "feat")
    out = tmp_path / "authors"
    assert cli.main([*args, "--hdf5", str(out)]) == 0  # --skybox auto: the six faces here
    names = ["depth_14x14.hdf5", "pth_vit_base_patch16_224_clip.hdf5", "semantic_14x14.hdf5",
             "vit_b16_224_clip_patch.hdf5"]  # fmt: skip
    assert sorted(p.name for p in out.iterdir()) == names
    made = observations.H5Store(out / "depth_14x14.hdf5", field="depth")
    ref = observations.open_store(store)
    rel = []
    for scan, vp in ref.keys():
        a = made.get(scan, vp)["depth"]  # metres again (their file: / 10, clipped at 1)
        b = np.minimum(ref.get(scan, vp)["depth"], 10.0)
        rel.append(np.abs(a - b) / b)
    rel = np.concatenate([r.ravel() for r in rel])
    assert np.median(rel) < 0.005 and np.quantile(rel, 0.9) < 0.02
    shutil.rmtree(out)
