"""Skybox conventions and the renderer, against directions and depths computed independently."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevbert_jax import geometry
from bevbert_jax.errors import DataError
from bevbert_jax.features import render, skybox
from tests.conftest import SHARED_DATA

# a level Matterport-like pose camera looking along heading 40 degrees (x right, y down, z forward)
H0 = math.radians(40.0)
FWD = np.array([math.sin(H0), math.cos(H0), 0.0])
RIGHT = np.array([math.cos(H0), -math.sin(H0), 0.0])
DOWN = np.array([0.0, 0.0, -1.0])
POSE_R = np.stack([RIGHT, DOWN, FWD], 1)  # columns: the camera axes in the world


# The Matterport3D Simulator's skybox rendering, written from its source (not from the module
# under test): src/lib/NavGraph.cpp cuts the strip into slots 0..5 and uploads them, top row
# first, as the cube map's faces below; OpenGL's cube-map table gives a face pixel's cube
# direction; src/lib/MatterSim.cpp draws the cube with model matrix R_pose and view
# rotX(-90 deg + elevation) rotZ(180 deg + heading), so the texel at cube direction v is seen
# looking along world -R_pose v.
SLOT_TARGET = {0: "+Y", 1: "+Z", 2: "+X", 3: "-Z", 4: "-X", 5: "-Y"}
GL_CUBE = {  # target: cube direction of face coordinates (sc along a row, tc down the rows)
    "+X": lambda sc, tc: (np.ones_like(sc), -tc, -sc),
    "-X": lambda sc, tc: (-np.ones_like(sc), -tc, sc),
    "+Y": lambda sc, tc: (sc, np.ones_like(sc), tc),
    "-Y": lambda sc, tc: (sc, -np.ones_like(sc), -tc),
    "+Z": lambda sc, tc: (sc, -tc, np.ones_like(sc)),
    "-Z": lambda sc, tc: (-sc, -tc, -np.ones_like(sc)),
}


def _face_pixel_dirs(rotation, size, slots=SLOT_TARGET):
    """Unit world direction each skybox face pixel shows [6, S, S, 3], by the simulator's rules."""
    t = (np.arange(size) + 0.5) / size * 2 - 1
    sc, tc = np.broadcast_arrays(t[None, :], t[:, None])
    out = []
    for slot in range(6):
        v = np.stack(GL_CUBE[slots[slot]](sc, tc), -1)
        d = -np.einsum("wc,hkc->hkw", np.asarray(rotation, np.float64), v)
        out.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(out)


def _look(heading, elevation):
    """The simulator's camera direction: heading clockwise from +y, elevation up."""
    h, e = np.asarray(heading, np.float64), np.asarray(elevation, np.float64)
    return np.stack([np.sin(h) * np.cos(e), np.cos(h) * np.cos(e), np.sin(e)], -1)


def _pixel_dirs(spec, mirror=False):
    """Unit world ray of each rendered pixel: view k at heading 30 deg x (k % 12) and elevation
    30 deg x (k // 12 - 1) (the simulator's 36 discretised views), a pinhole camera."""
    f = (spec.height / 2) / math.tan(math.radians(spec.vfov) / 2)
    out = []
    for k in spec.views:
        h, e = math.radians(30.0 * (k % 12)), math.radians(30.0 * (k // 12 - 1))
        h = -h if mirror else h
        fwd = _look(h, e)
        right = np.array([math.cos(h), -math.sin(h), 0.0])
        up = np.cross(right, fwd)
        xs = (np.arange(spec.width) + 0.5 - spec.width / 2) / f
        ys = (np.arange(spec.height) + 0.5 - spec.height / 2) / f
        d = fwd + xs[None, :, None] * right - ys[:, None, None] * up
        out.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(out)


def _view_errors(faces, rotation, spec, mirror=False):
    """Angle (degrees) between what each rendered pixel shows and its ray, for faces whose
    texels hold their own direction."""
    got = np.asarray(render.render_rgb(faces.astype(np.float32), rotation, spec))
    got = got / np.linalg.norm(got, axis=-1, keepdims=True)
    want = _pixel_dirs(spec, mirror)
    return np.degrees(np.arccos(np.clip((got * want).sum(-1), -1, 1)))


def test_face_frames_look_where_the_simulator_puts_them():
    fr = skybox.face_frames(POSE_R)
    size = 8
    t = (np.arange(size) + 0.5) / size * 2 - 1
    mine = fr[:, None, None, 2] + t[None, None, :, None] * fr[:, None, None, 0]
    mine = mine + t[None, :, None, None] * fr[:, None, None, 1]
    mine /= np.linalg.norm(mine, axis=-1, keepdims=True)
    np.testing.assert_allclose(mine, _face_pixel_dirs(POSE_R, size), atol=1e-12)
    np.testing.assert_allclose(fr[0, 2], [0, 0, 1], atol=1e-12)  # up
    np.testing.assert_allclose(fr[5, 2], [0, 0, -1], atol=1e-12)  # down
    heads = np.degrees(geometry.heading_of(fr[1:5, 2]))
    # the pose camera looks along heading 40: face 3 looks with it, face 1 behind it
    np.testing.assert_allclose(heads, [220, 310, 40, 130], atol=1e-9)  # turning right
    for f in range(6):  # each face is a proper photo: right x down = look
        np.testing.assert_allclose(np.cross(fr[f, 0], fr[f, 1]), fr[f, 2], atol=1e-12)
    np.testing.assert_allclose(fr[0, 1], fr[1, 2], atol=1e-12)  # up face's bottom meets face 1
    np.testing.assert_allclose(fr[5, 1], -fr[1, 2], atol=1e-12)  # down face's top meets face 1


def test_rendered_views_match_the_simulator_and_the_controls_fail():
    """Texels that hold their own direction (simulator rules): every view pixel shows its ray;
    two faces swapped, a face turned, the heading mirrored and the faces turned 180 degrees
    about the vertical (this module before 2026-12-25) are each caught."""
    size = 32
    spec = render.ViewSpec(12, 16, 60.0, tuple(range(36)))
    faces = _face_pixel_dirs(POSE_R, size)
    assert _view_errors(faces, POSE_R, spec).max() < 0.6

    def off(err):  # the share of pixels more than 10 degrees off
        return float((err > 10.0).mean())

    assert off(_view_errors(faces[[0, 3, 2, 1, 4, 5]], POSE_R, spec)) > 0.3  # 1 and 3 swapped
    turned = faces.copy()
    turned[2] = np.rot90(turned[2])
    assert off(_view_errors(turned, POSE_R, spec)) > 0.15
    assert off(_view_errors(faces, POSE_R, spec, mirror=True)) > 0.5
    half_turn = np.diag([-1.0, 1.0, -1.0])  # about the pose's y (down) axis
    old = _face_pixel_dirs(POSE_R @ half_turn, size)
    assert np.median(_view_errors(old, POSE_R, spec)) > 90


@pytest.mark.skipif(
    not (SHARED_DATA / "matterport" / "connectivity").is_dir(),
    reason="../shared/data/matterport/connectivity (real poses) is not on this machine",
)
def test_real_poses_give_level_side_faces():
    """On every real pose the up face looks up and the side faces are level (a few cameras
    are tilted by up to 24 degrees)."""
    off = []
    for path in sorted((SHARED_DATA / "matterport" / "connectivity").glob("*_connectivity.json")):
        for vp in json.loads(path.read_text()):
            fr = skybox.face_frames(skybox.pose_rotation(vp["pose"]))
            off += [fr[0, 2, 2], -fr[5, 2, 2], *np.cos(np.arcsin(fr[1:5, 2, 2]))]
    deg = np.degrees(np.arccos(np.clip(off, -1, 1)))
    assert len(deg) == 6 * 10_800
    assert np.median(deg) < 2.0 and deg.max() < 25.0


@pytest.mark.skipif(
    not (SHARED_DATA / "matterport" / "connectivity").is_dir(),
    reason="../shared/data/matterport/connectivity (real poses) is not on this machine",
)
def test_real_poses_render_as_the_simulator_does():
    """Two real poses (the most level and the most tilted camera of a scan): texels that hold
    their direction (simulator rules) are seen along every view pixel's ray; a swap is caught."""
    path = sorted((SHARED_DATA / "matterport" / "connectivity").glob("*_connectivity.json"))[0]
    poses = [skybox.pose_rotation(vp["pose"]) for vp in json.loads(path.read_text())]
    tilt = [abs(float(r[2, 1])) for r in poses]  # the pose's y axis off the vertical
    spec = render.ViewSpec(12, 16, 60.0, tuple(range(36)))
    for rot in (poses[int(np.argmin(tilt))], poses[int(np.argmax(tilt))]):
        faces = _face_pixel_dirs(rot, 32)
        assert _view_errors(faces, rot, spec).max() < 0.6
        assert (_view_errors(faces[[0, 3, 2, 1, 4, 5]], rot, spec) > 10).mean() > 0.3


@pytest.mark.parametrize("source", ["small", "full"])
def test_both_skybox_sources_put_a_marker_where_the_simulator_shows_it(tmp_path, source):
    """Markers painted by the simulator's rules into _skybox_small.jpg or the six _sami.jpg
    faces: each at the centre of the view that looks at it, nowhere else."""
    from PIL import Image

    size = 64
    dirs = _face_pixel_dirs(POSE_R, size)
    targets = {5 + 12: (150.0, 0.0), 9: (270.0, -30.0), 2 * 12 + 1: (30.0, 30.0)}  # view: (h, e)
    faces = np.zeros((6, size, size, 3), np.uint8)
    for ch, (h, e) in enumerate(targets.values()):
        near = dirs @ _look(math.radians(h), math.radians(e)) > math.cos(math.radians(6.0))
        faces[..., ch] = np.where(near, 255, 0)
    if source == "small":
        skybox.write_strip(skybox.small_path(tmp_path, "s", "v"), faces)
    else:
        for f, p in enumerate(skybox.face_paths(tmp_path, "s", "v")):
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(faces[f]).save(p, quality=95)
    back = skybox.read_faces(tmp_path, "s", "v", source=source)
    got = np.asarray(
        render.render_rgb(back, POSE_R, render.ViewSpec(32, 32, 60.0, tuple(range(36))))
    )
    for ch, view in enumerate(targets):
        centre = got[:, 14:18, 14:18, ch].mean((1, 2))
        assert centre[view] > 200 and np.delete(centre, view).max() < 30, (view, centre.round())


def test_full_faces_shrink_as_the_simulators_downsize_script(tmp_path):
    from PIL import Image

    faces = np.zeros((6, 4, 4, 3), np.uint8)
    faces[2, :2, :2, 0] = [[10, 11], [12, 14]]  # sum 47: 11.75 -> 12
    faces[2, :2, 2:, 1] = [[1, 2], [2, 5]]  # sum 10: 2.5 -> 3 (half up)
    faces[4, 2:, 2:, 2] = 255
    small = skybox.downsize(faces, 2)
    assert small.shape == (6, 2, 2, 3) and small.dtype == np.uint8
    assert small[2, 0, 0, 0] == 12 and small[2, 0, 1, 1] == 3 and small[4, 1, 1, 2] == 255
    assert int(small.sum()) == 12 + 3 + 255
    assert skybox.downsize(faces, 4) is faces
    with pytest.raises(DataError, match="do not shrink to 3 by whole blocks"):
        skybox.downsize(faces, 3)
    big = np.repeat(
        np.repeat(np.arange(6, dtype=np.uint8)[:, None, None, None] * 40, 1024, 1), 1024, 2
    )
    for f, p in enumerate(skybox.face_paths(tmp_path, "s", "v")):
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.repeat(big[f], 3, -1)).save(p, quality=95)
    got = skybox.read_faces(tmp_path, "s", "v", source="full")
    assert got.shape == (6, 512, 512, 3)
    assert np.abs(got.astype(int) - np.arange(6)[:, None, None, None] * 40).max() <= 1


def test_views_read_the_faces_in_every_direction_and_across_seams():
    """Faces painted with their own pixel directions: every rendered pixel shows its ray."""
    size = 48
    faces = _face_pixel_dirs(POSE_R, size).astype(np.float32)
    spec = render.ViewSpec(24, 32, 60.0, tuple(range(36)))
    got = np.asarray(render.render_rgb(faces, POSE_R, spec))
    want = _pixel_dirs(spec)
    got = got / np.linalg.norm(got, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip((got * want).sum(-1), -1, 1)))
    assert ang.max() < 0.5, ang.max()  # bilinear on a smooth field: far below a pixel (1.9 deg)
    up = render.ViewSpec(16, 16, 120.0, (24, 30))  # wide views over the up face's seams
    got = np.asarray(render.render_rgb(faces, POSE_R, up))
    got = got / np.linalg.norm(got, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip((got * _pixel_dirs(up)).sum(-1), -1, 1)))
    assert ang.max() < 0.5, ang.max()


def test_a_marker_appears_in_the_view_that_looks_at_it():
    size = 64
    dirs = _face_pixel_dirs(POSE_R, size)
    target = _look(math.radians(150.0), math.radians(30.0))  # view 2 * 12 + 5
    faces = np.where((dirs @ target > math.cos(math.radians(4.0)))[..., None], 255.0, 0.0)
    faces = np.concatenate([faces, np.zeros_like(faces)], -1).astype(np.float32)  # 2 channels
    got = np.asarray(
        render.render_rgb(faces, POSE_R, render.GRID_VIEWS._replace(views=tuple(range(36))))
    )
    assert got.shape == (36, 224, 224, 2)
    centre = got[:, 111:113, 111:113, 0].min((1, 2))
    assert centre[29] > 254.9 and np.delete(centre, 29).max() == 0.0
    rows, cols = np.nonzero(got[29, ..., 0] > 128)
    assert abs(rows.mean() - 111.5) < 1.0 and abs(cols.mean() - 111.5) < 1.0
    rows, cols = np.nonzero(got[17, ..., 0] > 128)  # same heading, horizon: above the centre
    assert rows.mean() < 60 and abs(cols.mean() - 111.5) < 1.0
    rows, cols = np.nonzero(got[28, ..., 0] > 128)  # 30 degrees to its left: right of centre
    assert cols.mean() > 160 and abs(rows.mean() - 111.5) < 30
    assert got[..., 1].max() == 0.0


def _room_depth(dirs, half):
    """Euclidean distance along unit directions to the walls of an axis-aligned box room."""
    t = np.full(dirs.shape[:-1], np.inf)
    for a in range(3):
        with np.errstate(divide="ignore"):
            ta = np.where(dirs[..., a] > 0, half[a][1], half[a][0]) / np.abs(dirs[..., a])
        t = np.minimum(t, ta)
    return t


def test_depth_is_planar_metres_of_the_room_and_pools_over_known_pixels():
    size = 256
    half = [(2.0, 3.0), (1.5, 4.0), (1.4, 1.1)]  # -x +x, -y +y, -z +z distances to the walls
    faces = _room_depth(_face_pixel_dirs(POSE_R, size), half).astype(np.float32)
    faces[1, :8, :8] = 0.0  # a hole
    spec = render.GRID_VIEWS
    got = np.asarray(render.render_depth(faces, POSE_R, spec))
    dirs = _pixel_dirs(spec)
    axis = geometry.direction(geometry.view_heading(np.asarray(spec.views)), 0.0)
    want = _room_depth(dirs, half) * np.einsum("vhwc,vc->vhw", dirs, axis)
    ok = got > 0
    assert ok.mean() > 0.99
    rel = np.abs(got[ok] - want[ok]) / want[ok]
    assert np.median(rel) < 0.005 and np.quantile(rel, 0.99) < 0.05
    pooled = np.asarray(render.pool_depth(got))
    assert pooled.shape == (12, 14, 14)
    block = got[3, 16:32, 32:48]
    assert pooled[3, 1, 2] == pytest.approx(block[block > 0].mean(), rel=1e-5)


def test_pool_depth_by_hand():
    d = np.zeros((4, 4), np.float32)
    d[0, 0], d[1, 1] = 2.0, 4.0  # block (0, 0): mean of the two non-zero pixels
    d[2:, 2:] = 1.0
    np.testing.assert_allclose(np.asarray(render.pool_depth(d, grid=2)), [[3.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="blocks"):
        render.pool_depth(np.zeros((5, 4)), grid=2)


def test_strip_files_round_trip_and_bad_files_say_so(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 16, 16, 3)).astype(np.uint8)
    rgb[:] = rgb[:, :1, :1]  # flat faces survive JPEG
    depth = rng.uniform(0.5, 12.0, (6, 16, 16)).astype(np.float32)
    depth[2, 3, 4] = 0.0
    skybox.write_strip(skybox.small_path(tmp_path, "s", "v"), rgb)
    skybox.write_strip(skybox.depth_path(tmp_path, "s", "v"), depth)
    back = skybox.read_faces(tmp_path, "s", "v")
    assert back.shape == (6, 16, 16, 3)  # JPEG: compare face interiors
    assert np.abs(back[:, 4:12, 4:12].astype(int) - rgb[:, 4:12, 4:12]).max() <= 4
    d = skybox.read_depth(tmp_path, "s", "v")
    np.testing.assert_allclose(d, depth, atol=0.5 / skybox.DEPTH_UNITS_PER_METRE)
    assert d[2, 3, 4] == 0.0
    with pytest.raises(DataError, match="missing.*matterport_skybox_images"):
        skybox.read_faces(tmp_path, "s", "other")
    skybox.write_strip(skybox.small_path(tmp_path, "s", "w"), rgb[:5])
    with pytest.raises(DataError, match="six square faces"):
        skybox.read_faces(tmp_path, "s", "w")
    skybox.depth_path(tmp_path, "s", "x").write_bytes(b"not a png")
    with pytest.raises(DataError, match="not a readable image"):
        skybox.read_depth(tmp_path, "s", "x")


def test_synthetic_poses_have_matterports_camera_axes():
    from bevbert_jax.world import scenes

    heads = [0.0, math.radians(75.0)]
    conn = scenes.to_connectivity(["a", "b"], np.zeros((2, 3)) + [1.0, 2.0, 1.5], [(0, 1)],
                                  headings=heads)  # fmt: skip
    for h, vp in zip(heads, conn):
        fr = skybox.face_frames(skybox.pose_rotation(vp["pose"]))
        np.testing.assert_allclose(fr[3, 2], _look(h, 0.0), atol=1e-12)  # pose +z: heading h
        np.testing.assert_allclose(fr[1, 2], _look(h + math.pi, 0.0), atol=1e-12)
        np.testing.assert_allclose(fr[0, 2], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(geometry.position_from_pose(vp["pose"]), [1.0, 2.0, 1.5])
