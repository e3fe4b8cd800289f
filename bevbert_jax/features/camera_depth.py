"""Depth skyboxes from Matterport's undistorted depth images and camera parameters: what the
simulator's ``scripts/depth_to_skybox.py`` makes (``_skybox_depth_small.png``), without the
simulator, OpenCV or its compiled hole filling.

Inputs (Matterport's download, ``{scans}/{scan}/``):

- ``undistorted_camera_parameters/{scan}.conf``: an ``intrinsics_matrix fx 0 cx 0 fy cy 0 0 1``
  line before each camera's ``scan {depth.png} {color.jpg} m00 .. m33`` lines, the 4 x 4 a
  camera-to-world transform; the colour image ``{vp}_i{c}_{a}.jpg`` names camera ``c`` (0..2)
  at yaw ``a`` (0..5) of panorama ``vp`` (the viewpoint id);
- ``undistorted_depth_images/{vp}_d{c}_{a}.png``: 16-bit depth along the camera's optical axis,
  4000 units a metre, 0 unknown.

The cameras' frame is x right, y up, looking along -z; pixel (column x, row y) looks along
``((x - cx) / fx, -(y - cy) / fy, -1)``. The skybox faces are set relative to camera
``i1_5``: its rotation with the x and y axes negated is the skybox pose
(:data:`I15_TO_POSE`), and the faces' pixels look where :data:`skybox.FACE_AXES` says, which is
what ``depth_to_skybox.py``'s per-face transforms give relative to ``i1_5`` on all six faces
(docs/features.md, "Depth from the undistorted images").

Each face pixel's ray is projected into every camera facing it and takes the depth of the
nearest pixel of the camera that sees it nearest its optical axis (not the simulator's
last-drawn camera), leaving out each image's one-pixel border as the simulator's erosion does;
planar depth becomes Euclidean (``/ cos`` of the angle off the optical axis). Holes are filled
by :func:`fill_holes`. The rig's cameras sit a few centimetres apart; as the simulator, the
rays leave one centre.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.features import skybox

CONF_DIR = "undistorted_camera_parameters"
DEPTH_DIR = "undistorted_depth_images"
REFERENCE = "i1_5"  # the camera the skybox faces are set from
I15_TO_POSE = np.diag([-1.0, -1.0, 1.0])  # camera i1_5's axes -> the skybox pose camera's


def conf_path(scans_dir, scan: str) -> Path:
    return Path(scans_dir) / scan / CONF_DIR / f"{scan}.conf"


def has_cameras(scans_dir, scan: str) -> bool:
    return conf_path(scans_dir, scan).is_file()


def read_cameras(scans_dir, scan: str) -> dict[str, dict[str, tuple]]:
    """``{vp: {"i{c}_{a}": (K [3, 3], camera-to-world [4, 4], depth file)}}`` of a scan's
    ``.conf``; DataError naming the file and line of anything malformed."""
    p = conf_path(scans_dir, scan)
    try:
        lines = p.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(
            f"{p} is missing: depth skyboxes are made from Matterport's "
            f"{CONF_DIR} and {DEPTH_DIR} (or give {{vp}}_skybox_depth_small.png)"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{p} is not readable ({e}); download it again") from None
    out: dict[str, dict[str, tuple]] = {}
    k = None
    for n, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0] not in ("intrinsics_matrix", "scan"):
            continue
        try:
            nums = [float(t) for t in tok[1:] if not t.endswith((".png", ".jpg"))]
        except ValueError:
            nums = []
        if tok[0] == "intrinsics_matrix":
            if len(nums) != 9:
                raise DataError(f"{p}:{n}: intrinsics_matrix takes 9 numbers, got {line!r}")
            k = np.array(nums, np.float64).reshape(3, 3)
            continue
        if k is None or len(tok) != 19 or len(nums) != 16:
            raise DataError(
                f"{p}:{n}: expected 'scan DEPTH.png COLOR.jpg' and 16 numbers after an "
                f"intrinsics_matrix line, got {line!r}"
            )
        color = Path(tok[2]).stem  # {vp}_i{c}_{a}
        vp, _, cam = color.rpartition("_i")
        if not vp:
            raise DataError(f"{p}:{n}: colour image {tok[2]!r} is not {{vp}}_i{{c}}_{{a}}.jpg")
        ctw = np.array(nums, np.float64).reshape(4, 4)
        out.setdefault(vp, {})[f"i{cam}"] = (k, ctw, Path(scans_dir) / scan / DEPTH_DIR / tok[1])
    return out


def _read_depth_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except FileNotFoundError:
        raise DataError(f"{path} is missing; download {DEPTH_DIR} again") from None
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"{path} is not a readable image ({e}); download it again") from None
    if a.ndim != 2 or a.dtype not in (np.uint16, np.int32):
        raise DataError(f"{path}: an undistorted depth image is a 16-bit grey PNG, got {a.dtype}")
    return a.astype(np.float32) / skybox.DEPTH_UNITS_PER_METRE


def face_rays(rotation, size: int) -> np.ndarray:
    """World directions [6, S, S, 3] of the face pixels' centres of a skybox whose pose camera
    has world rotation ``rotation``."""
    frames = skybox.face_frames(rotation)  # [6, 3 (right, down, look), 3 world]
    t = (np.arange(size) + 0.5) * (2.0 / size) - 1.0
    return (
        frames[:, None, None, 2]
        + t[None, None, :, None] * frames[:, None, None, 0]
        + t[None, :, None, None] * frames[:, None, None, 1]
    )


def project(rays: np.ndarray, cameras: dict[str, tuple], images: dict | None = None) -> np.ndarray:
    """Euclidean depth (metres, 0 unknown) along world ``rays`` [..., 3] from the cameras'
    depth images (module docstring); ``images`` caches the images read, by camera."""
    images = {} if images is None else images
    best = np.zeros(rays.shape[:-1], np.float32)
    out = np.zeros(rays.shape[:-1], np.float32)
    norm = np.linalg.norm(rays, axis=-1)  # a rotation keeps it
    for name in sorted(cameras):
        k, ctw, path = cameras[name]
        d = rays @ ctw[:3, :3].astype(np.float32)  # camera frame: R^T r
        fwd = -d[..., 2]
        cos = np.where(fwd > 0, fwd / norm, 0.0)
        if not (cos > best).any():
            continue
        if name not in images:
            images[name] = _read_depth_image(path)
        img = images[name]
        h, w = img.shape
        safe = np.where(fwd > 0, fwd, 1.0)
        col = np.round(k[0, 0] * d[..., 0] / safe + k[0, 2]).astype(np.int64)
        row = np.round(-k[1, 1] * d[..., 1] / safe + k[1, 2]).astype(np.int64)
        inside = (fwd > 0) & (col >= 1) & (col <= w - 2) & (row >= 1) & (row <= h - 2)
        z = np.where(inside, img[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)], 0.0)
        take = (z > 0) & (cos > best)
        out = np.where(take, z / np.where(take, cos, 1.0), out)
        best = np.where(take, cos, best)
    return out


def fill_holes(depth: np.ndarray, guide: np.ndarray | None = None, radii=(1, 2, 4, 8, 16)):
    """Fills the zeros of depth faces [6, S, S] (metres) in place of the simulator's
    cross-bilateral filter: over growing radii, each unknown pixel takes the weighted mean of
    the known pixels at the 8 taps ``radius`` away, weights a spatial Gaussian times (with a
    ``guide``, the faces' grey levels [6, S, S] 0..255) a Gaussian of the grey-level difference
    (sigma 12 levels). Known pixels are never changed; what no radius reaches stays 0."""
    out = np.asarray(depth, np.float64).copy()
    g = None if guide is None else np.asarray(guide, np.float64)
    h, w = out.shape[-2:]
    for r in radii:
        f, y, x = np.nonzero(out <= 0)
        if not len(f):
            break
        num = np.zeros(len(f))
        den = np.zeros(len(f))
        for dy in (-r, 0, r):
            for dx in (-r, 0, r):
                if dy == dx == 0:
                    continue
                yy, xx = y + dy, x + dx
                ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
                yy, xx = np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)
                val = np.where(ok, out[f, yy, xx], 0.0)
                wgt = (val > 0) * np.exp(-(dy * dy + dx * dx) / (2.0 * r * r))
                if g is not None:
                    wgt = wgt * np.exp(-((g[f, yy, xx] - g[f, y, x]) ** 2) / (2.0 * 12.0**2))
                num += wgt * val
                den += wgt
        fill = den > 1e-12
        out[f[fill], y[fill], x[fill]] = num[fill] / den[fill]
    return out


def _face_depth(rays: np.ndarray, cams: dict, images: dict) -> np.ndarray:
    """One face [S, S]: only the cameras that face it (their axis within 95 degrees of the
    face's; a 90-degree face's corner is 55 off its axis, a camera sees ~40 off its own)."""
    look = rays[rays.shape[0] // 2, rays.shape[1] // 2]
    look = look / np.linalg.norm(look)
    near = {n: c for n, c in cams.items() if float(-c[1][:3, 2] @ look) > -0.09}
    return project(rays, near, images)


def depth_faces(
    scans_dir: str | os.PathLike,
    scan: str,
    vp: str,
    size: int = skybox.SMALL_SIZE,
    cameras: dict | None = None,
    guide: np.ndarray | None = None,
    fill: bool = True,
) -> np.ndarray:
    """Depth faces [6, size, size] float32 (Euclidean metres, 0 unknown) of one viewpoint from
    its undistorted depth images; ``cameras`` a scan's :func:`read_cameras` (read when None),
    ``guide`` the RGB faces [6, S, S, 3] for the hole filling's grey levels."""
    cams = (cameras if cameras is not None else read_cameras(scans_dir, scan)).get(vp)
    where = conf_path(scans_dir, scan)
    if not cams or REFERENCE not in cams:
        raise DataError(f"{where} has no camera {vp}_{REFERENCE} (the skybox's reference)")
    rays = face_rays(cams[REFERENCE][1][:3, :3] @ I15_TO_POSE, size).astype(np.float32)
    images: dict = {}
    depth = np.stack([_face_depth(r, cams, images) for r in rays])
    if fill:
        grey = None
        if guide is not None and guide.shape[1] == size:
            grey = np.asarray(guide, np.float64) @ np.array([0.299, 0.587, 0.114])
        depth = fill_holes(depth, grey)
    return depth.astype(np.float32)
