"""Matterport skyboxes: where the files are, how to read them, and which way each face looks.

A panorama is six 90-degree cube faces, in the simulator's order: 0 up, 1..4 the horizontal
faces turning right (1 looks along the pose camera's -z, 2 its -x, 3 its +z, 4 its +x), 5 down.
The connectivity ``pose`` rotation maps the pose camera's axes (x, y, z; on Matterport's poses
y points at the floor) to the world, and face ``f`` of the skybox is a photo with axes
:data:`FACE_AXES` ``[f]`` in that camera frame: the up face's bottom edge and the down face's
top edge meet face 1, as the simulator's ``depth_to_skybox.py`` transforms say.

:data:`FACE_AXES` is the Matterport3D Simulator's rendering, followed step by step
(docs/features.md, "Which way a face looks"): ``NavGraph.cpp`` uploads strip slots 2, 4, 0, 5,
1, 3 as the cube map's +X, -X, +Y, -Y, +Z, -Z faces, top row first; OpenGL's cube-map table
gives each face pixel its cube direction ``v``; ``MatterSim.cpp`` draws the cube with model
matrix ``R_pose`` and a view in which heading ``h`` looks along world ``(sin h, cos h, 0)``,
so the texel at ``v`` shows world direction ``-R_pose v``.

Files (``{scan}/matterport_skybox_images/`` under the scans folder):
``{vp}_skybox{0..5}_sami.jpg`` (1024 x 1024 faces, Matterport's release), ``{vp}_skybox_small.jpg``
(the six faces side by side at 512 x 512, the simulator's ``downsize_skybox.py``; strip order
0..5) and ``{vp}_skybox_depth_small.png`` (16-bit, the same strip; the Euclidean distance from
the camera centre in Matterport's depth units, 4000 a metre, 0 where unknown).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevbert_jax import fileio
from bevbert_jax.errors import DataError

NUM_FACES = 6
SMALL_SIZE = 512  # the simulator's downsize_skybox.py: faces of _skybox_small.jpg
DEPTH_UNITS_PER_METRE = 4000.0  # Matterport depth: 0.25 mm units
SKYBOX_DIR = "matterport_skybox_images"

# (image right, image down, look) of each face in the pose-camera frame: minus the cube
# direction of the face's pixel (u, v) under OpenGL's cube-map table (module docstring)
FACE_AXES = np.array(
    [
        [[-1, 0, 0], [0, 0, -1], [0, -1, 0]],  # 0 up: the cube's +Y face
        [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],  # 1: +Z
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],  # 2: +X
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]],  # 3: -Z
        [[0, 0, -1], [0, 1, 0], [1, 0, 0]],  # 4: -X
        [[-1, 0, 0], [0, 0, 1], [0, 1, 0]],  # 5 down: -Y
    ],
    np.float64,
)


ROTATION_TOLERANCE = 1e-3  # real poses are orthonormal within 6e-6 (all 10,800)


def pose_rotation(pose, where: str = "a pose") -> np.ndarray:
    """The 3 x 3 camera-to-world rotation of a row-major 4 x 4 connectivity pose; DataError
    (naming ``where``) for a pose that is not 16 finite numbers or whose 3 x 3 block is not a
    rotation (orthonormal, determinant +1, within :data:`ROTATION_TOLERANCE`)."""
    try:
        p = np.asarray(pose, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DataError(f"{where}: a pose is 16 numbers (row-major 4 x 4), got {pose!r}") from None
    if p.size != 16 or not np.isfinite(p).all():
        raise DataError(
            f"{where}: a pose is 16 finite numbers (row-major 4 x 4), got {p.size}"
            + ("" if p.size != 16 else " with non-finite ones")
        )
    r = p.reshape(4, 4)[:3, :3].copy()
    off, det = float(np.abs(r @ r.T - np.eye(3)).max()), float(np.linalg.det(r))
    if off > ROTATION_TOLERANCE or det < 0:
        raise DataError(
            f"{where}: the pose's 3 x 3 block is not a rotation (R R^T is {off:.3g} from the "
            f"identity, determinant {det:.3g}); the connectivity file is damaged: download it "
            "again"
        )
    return r


def face_frames(rotation) -> np.ndarray:
    """World (right, down, look) unit axes of each face [..., 6, 3, 3] for rotations [..., 3, 3]."""
    return np.einsum("...wc,fac->...faw", np.asarray(rotation, np.float64), FACE_AXES)


def skybox_dir(scans_dir: str | os.PathLike, scan: str) -> Path:
    return Path(scans_dir) / scan / SKYBOX_DIR


def face_paths(scans_dir, scan: str, vp: str) -> list[Path]:
    """The six full-size ``_sami.jpg`` faces of one viewpoint."""
    d = skybox_dir(scans_dir, scan)
    return [d / f"{vp}_skybox{i}_sami.jpg" for i in range(NUM_FACES)]


def small_path(scans_dir, scan: str, vp: str) -> Path:
    return skybox_dir(scans_dir, scan) / f"{vp}_skybox_small.jpg"


def depth_path(scans_dir, scan: str, vp: str) -> Path:
    return skybox_dir(scans_dir, scan) / f"{vp}_skybox_depth_small.png"


def _open_image(path: Path):
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(path)
        im.load()
        return im
    except FileNotFoundError:
        raise DataError(f"{path} is missing; {_download_hint()}") from None
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"{path} is not a readable image ({e}); download it again") from None


def _download_hint() -> str:
    return (
        "the skyboxes come from Matterport's download (matterport_skybox_images: --skybox full "
        "reads its _sami.jpg faces), depth from its undistorted_depth_images and "
        "undistorted_camera_parameters, or the simulator's scripts (docs/features.md)"
    )


def split_strip(strip: np.ndarray, path) -> np.ndarray:
    """[S, 6 S, ...] side-by-side faces -> [6, S, S, ...]."""
    h, w = strip.shape[:2]
    if w != NUM_FACES * h:
        raise DataError(
            f"{path}: a skybox strip is six square faces side by side ({6 * h} x {h} for "
            f"this height), got {w} x {h}"
        )
    return np.stack([strip[:, i * h : (i + 1) * h] for i in range(NUM_FACES)], 0)


def downsize(faces: np.ndarray, size: int = SMALL_SIZE) -> np.ndarray:
    """[6, S, S, C] uint8 faces -> [6, size, size, C]: the mean of each k x k block (S = k x
    size), rounded half up, as OpenCV's area resize at an integer factor, which the simulator's
    ``downsize_skybox.py`` applies to the 1024-pixel ``_sami.jpg`` faces. Faces of ``size`` or
    less are returned as they are."""
    s = faces.shape[1]
    if s <= size:
        return faces
    if s % size:
        raise DataError(
            f"skybox faces of {s} pixels do not shrink to {size} by whole blocks; Matterport's "
            f"are 1024 (give faces whose side is a multiple of {size})"
        )
    k = s // size
    blocks = faces.reshape(faces.shape[0], size, k, size, k, *faces.shape[3:]).astype(np.int64)
    total = blocks.sum(axis=(2, 4))
    return ((total + (k * k) // 2) // (k * k)).astype(np.uint8)


SOURCES = ("auto", "small", "full")


def faces_source(scans_dir, scan: str, vp: str, source: str = "auto") -> str:
    """``"small"`` or ``"full"``: ``auto`` is the strip where the simulator's script made one,
    else Matterport's six faces."""
    if source != "auto":
        return source
    return "small" if small_path(scans_dir, scan, vp).is_file() else "full"


def read_faces(scans_dir, scan: str, vp: str, source: str = "auto") -> np.ndarray:
    """RGB faces of one viewpoint [6, S, S, 3] uint8.

    Args:
      source: ``"small"`` the simulator's ``_skybox_small.jpg`` strip (what it renders from),
        ``"full"`` the six ``_sami.jpg`` faces, shrunk to the strip's 512 pixels as the
        simulator's ``downsize_skybox.py`` does (:func:`downsize`): the same faces without
        the simulator's script; ``"auto"`` (:func:`faces_source`) the strip where it is there.
    """
    source = faces_source(scans_dir, scan, vp, source)
    if source == "small":
        p = small_path(scans_dir, scan, vp)
        return split_strip(np.asarray(_open_image(p).convert("RGB")), p)
    if source == "full":
        faces = [np.asarray(_open_image(p).convert("RGB")) for p in face_paths(scans_dir, scan, vp)]
        shapes = {f.shape for f in faces}
        if len(shapes) != 1 or faces[0].shape[0] != faces[0].shape[1]:
            raise DataError(
                f"{skybox_dir(scans_dir, scan)}: the six faces of {vp} must be square and of "
                f"one size, got {sorted(shapes)}"
            )
        return downsize(np.stack(faces, 0))
    raise DataError(f"skybox source must be one of {', '.join(SOURCES)}, got {source!r}")


def read_depth(scans_dir, scan: str, vp: str) -> np.ndarray:
    """Depth faces of one viewpoint [6, S, S] float32: Euclidean metres, 0 where unknown."""
    p = depth_path(scans_dir, scan, vp)
    a = np.asarray(_open_image(p))
    if a.ndim != 2 or a.dtype not in (np.uint16, np.int32, np.uint8):
        raise DataError(f"{p}: a depth skybox is a 16-bit grey PNG, got {a.dtype} {a.shape}")
    return split_strip(a.astype(np.float32) / DEPTH_UNITS_PER_METRE, p)


def write_strip(path: str | os.PathLike, faces: np.ndarray) -> None:
    """Writes [6, S, S, 3] uint8 faces as a ``_skybox_small.jpg``-style strip, or [6, S, S]
    metres as a 16-bit depth PNG (0.25 mm units; beyond 16.38 m and non-finite become 0)."""
    from PIL import Image

    f = np.asarray(faces)
    strip = np.concatenate(list(f), axis=1)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if f.ndim == 3:
        units = np.where(np.isfinite(strip), strip * DEPTH_UNITS_PER_METRE, 0)
        units = np.where((units > 0) & (units < 65535.5), np.round(units), 0).astype(np.uint16)
        im, kw = Image.fromarray(units), dict(format="PNG")
    else:
        im, kw = Image.fromarray(strip.astype(np.uint8), "RGB"), dict(format="JPEG", quality=95)
    fileio.atomic_write(path, lambda fh: im.save(fh, **kw))
