"""Depth skyboxes from undistorted depth images and camera parameters, in Matterport's layout,
made here for a box room whose depth is known in closed form.

The expected faces follow the simulator's depth_to_skybox.py chain, written here on its own:
face f's camera-to-world rotation is camera i1_5's times that script's per-face transform, in
the cameras' frame (x right, y up, looking along -z); the module under test goes through
skybox.FACE_AXES and the skybox pose instead, so the two derivations are checked against each
other on all six faces.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from bevbert_jax.errors import DataError
from bevbert_jax.features import camera_depth, skybox

SCAN, VP = "boxScan0001", "a" * 32
ROOM = (np.array([-3.0, -2.5, 0.0]), np.array([4.0, 3.0, 2.8]))
CENTRE = np.array([1.2, -0.7, 1.5])
W, H = 160, 128
FX, FY, CX, CY = 80.0, 83.4, 80.2, 63.1  # hfov 90, vfov ~75 degrees; centre off by a little
PITCH = (50.0, 0.0, -50.0)  # cameras 0..2
YAW0 = 17.0
# depth_to_skybox.py's transforms of faces 0..5 relative to camera i1_5
FACE_T = [
    np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]),
    np.eye(3),
    np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]]),
    np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]),
]


def box_distance(origin, dirs):
    """Distance from ``origin`` inside the room to its walls along ``dirs`` [..., 3]."""
    d = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    t = np.maximum((ROOM[0] - origin) / d, (ROOM[1] - origin) / d)
    return t.min(-1) * np.linalg.norm(dirs, axis=-1)


def camera_rotation(c: int, a: int) -> np.ndarray:
    """Camera-to-world rotation: level camera looking along world +y (x right, y up, -z look),
    pitched up by PITCH[c], turned right by YAW0 + 60 a degrees."""
    base = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    p = math.radians(PITCH[c])
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    y = -math.radians(YAW0 + 60 * a)  # clockwise seen from above
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ base @ rx


def write_scan(scans, holes=False):
    """The conf, the 18 depth images (planar metres in 0.25 mm units) and grey RGB faces."""
    conf = camera_depth.conf_path(scans, SCAN)
    conf.parent.mkdir(parents=True)
    ddir = scans / SCAN / camera_depth.DEPTH_DIR
    ddir.mkdir(parents=True)
    lines = ["dataset matterport", "n_images 18"]
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    cam_dirs = np.stack([(xs - CX) / FX, -(ys - CY) / FY, -np.ones_like(xs, float)], -1)
    for c in range(3):
        lines.append(f"intrinsics_matrix {FX} 0 {CX} 0 {FY} {CY} 0 0 1")
        for a in range(6):
            r = camera_rotation(c, a)
            t = np.eye(4)
            t[:3, :3], t[:3, 3] = r, CENTRE
            dist = box_distance(CENTRE, cam_dirs @ r.T)
            planar = dist / np.linalg.norm(cam_dirs, axis=-1)  # along the optical axis
            units = np.round(planar * skybox.DEPTH_UNITS_PER_METRE).astype(np.uint16)
            if holes and (c, a) == (1, 0):
                units[:, :] = 0  # a camera that returned nothing
            Image.fromarray(units).save(ddir / f"{VP}_d{c}_{a}.png")
            nums = " ".join(f"{v:.9f}" for v in t.reshape(-1))
            lines.append(f"scan {VP}_d{c}_{a}.png {VP}_i{c}_{a}.jpg {nums}")
    conf.write_text("\n".join(lines) + "\n")
    return conf


def expected_faces(size: int) -> np.ndarray:
    r15 = camera_rotation(1, 5)
    t = (np.arange(size) + 0.5) * (2.0 / size) - 1.0
    a, b = np.meshgrid(t, t)
    d = np.stack([a, -b, -np.ones_like(a)], -1)  # pixel (u right, v down) in a face camera
    return np.stack([box_distance(CENTRE, d @ (r15 @ FACE_T[f]).T) for f in range(6)])


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    write_scan(d)
    return d


def _rel(got, want):
    return np.abs(got - want) / want


def test_faces_hold_the_rooms_euclidean_depth(scans):
    got = camera_depth.depth_faces(scans, SCAN, VP, size=48, fill=False)
    want = expected_faces(48)
    known = got > 0
    assert known.mean() > 0.99  # only the poles' caps are out of every camera's view
    err = _rel(got[known], want[known])
    assert np.median(err) < 0.004 and np.quantile(err, 0.99) < 0.03
    filled = camera_depth.depth_faces(scans, SCAN, VP, size=48)
    assert (filled > 0).all() and np.array_equal(filled[known], got[known])
    assert np.median(_rel(filled[~known], want[~known])) < 0.03
    # negative controls: the faces in another order, or the pose without i1_5's axis flip
    assert np.median(_rel(got[[1, 2, 3, 4, 0, 5]][known], want[known])) > 0.05
    assert np.median(_rel(got[[3, 4, 1, 2], :, ::-1][known[1:5]], want[1:5][known[1:5]])) > 0.05


def test_the_pose_convention_is_what_makes_the_two_chains_agree(scans, monkeypatch):
    monkeypatch.setattr(camera_depth, "I15_TO_POSE", np.eye(3))
    got = camera_depth.depth_faces(scans, SCAN, VP, size=32, fill=False)
    want = expected_faces(32)
    assert np.median(_rel(got[got > 0], want[got > 0])) > 0.05


def test_a_camera_without_depth_is_covered_by_its_neighbours_and_the_fill(tmp_path):
    write_scan(tmp_path, holes=True)
    got = camera_depth.depth_faces(tmp_path, SCAN, VP, size=32)
    want = expected_faces(32)
    assert (got > 0).all() and np.median(_rel(got, want)) < 0.01


def test_fill_holes_keeps_known_pixels_and_follows_the_guide():
    depth = np.full((6, 24, 24), 2.0)
    depth[:, :, 12:] = 5.0
    grey = np.where(np.arange(24) < 12, 50.0, 200.0)[None, None, :].repeat(24, 1).repeat(6, 0)
    holed = depth.copy()
    holed[:, 8:16, 8:16] = 0.0
    out = camera_depth.fill_holes(holed, grey)
    assert np.array_equal(out[holed > 0], holed[holed > 0])
    assert np.abs(out - depth).max() < 1e-9  # each side filled from its own side only
    blind = camera_depth.fill_holes(holed)  # without the guide the step is blurred
    assert np.abs(blind - depth).max() > 0.5
    assert (camera_depth.fill_holes(np.zeros((6, 4, 4))) == 0).all()  # nothing to fill from


def test_the_extracted_depth_from_images_matches_the_depth_skybox(scans, tmp_path):
    """extract-features' reader takes the images where no depth skybox is (the same faces as
    a _skybox_depth_small.png written from them)."""
    from bevbert_jax.features import extract

    faces = np.full((6, 40, 40, 3), 128, np.uint8)
    made = extract._depth(scans, SCAN, VP, faces)
    assert made.shape == (6, 40, 40)
    np.testing.assert_allclose(
        made, camera_depth.depth_faces(scans, SCAN, VP, size=40, guide=faces), rtol=0, atol=0
    )
    png = tmp_path / "s"
    skybox.write_strip(skybox.depth_path(png, SCAN, VP), made)
    back = extract._depth(png, SCAN, VP, faces)  # a skybox file is read as it is
    assert np.abs(back - made).max() <= 0.5 / skybox.DEPTH_UNITS_PER_METRE + 1e-6


@pytest.mark.parametrize(
    "edit, why",
    [
        (
            lambda t: t.replace("intrinsics_matrix 80.0 0", "intrinsics_matrix 80.0"),
            ":3: intrinsics",
        ),
        (lambda t: t.replace(".png", "").replace(f"{VP}_i0_0", "x", 1), ":4: expected"),
        (lambda t: t.replace(f"{VP}_i1_5.jpg", f"{VP}_i1_9.jpg"), "has no camera"),
    ],
)
def test_bad_camera_files_are_one_line(tmp_path, edit, why):
    conf = write_scan(tmp_path)
    conf.write_text(edit(conf.read_text()))
    with pytest.raises(DataError, match=why) as e:
        camera_depth.depth_faces(tmp_path, SCAN, VP, size=8)
    assert str(conf) in str(e.value) and "\n" not in str(e.value)


def test_missing_and_unreadable_inputs_name_the_file(tmp_path):
    with pytest.raises(DataError, match="undistorted_camera_parameters.*is missing"):
        camera_depth.depth_faces(tmp_path, SCAN, VP, size=8)
    write_scan(tmp_path)
    img = tmp_path / SCAN / camera_depth.DEPTH_DIR / f"{VP}_d1_5.png"
    img.write_bytes(b"not a png")
    with pytest.raises(DataError, match=f"{img} is not a readable image"):
        camera_depth.depth_faces(tmp_path, SCAN, VP, size=8)
    img.unlink()
    with pytest.raises(DataError, match=f"{img} is missing"):
        camera_depth.depth_faces(tmp_path, SCAN, VP, size=8)
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(img)
    with pytest.raises(DataError, match="16-bit grey PNG"):
        camera_depth.depth_faces(tmp_path, SCAN, VP, size=8)
