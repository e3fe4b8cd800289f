"""The fixed geometric conventions, written once (numpy; see DESIGN.md "Fixed conventions").

Matterport world: z up, metres. Heading is measured clockwise from +y, so a view with heading
``h`` looks along ``(sin h, cos h, 0)``; elevation is positive upwards. A node's position is its
camera position. The panorama has 36 views, ``index = 12 * row + col`` with rows at elevations
-30, 0, +30 degrees and columns every 30 degrees of heading (column 0 looks along heading 0).
The 12 horizon views are indices 12..23.

Grid features are 14 x 14 per view (ViT-B/16 at 224 px, 90 degree field of view): focal length
7 grid cells, principal point 7, cell centres at +0.5, laid out ``[row, col]`` with row 0 at the
top of the image. Depth is planar (along the optical axis) in metres; camera axes are x right,
y down, z forward.

Egocentric metric maps put the agent in the centre cell, forward "up" (smaller row), right a
larger column.
"""

from __future__ import annotations

import functools
import math

import numpy as np

NUM_VIEWS = 36
NUM_HEADINGS = 12
NUM_ELEVATIONS = 3
HEADING_STEP = math.radians(30.0)
ELEVATIONS = np.radians([-30.0, 0.0, 30.0])  # row 0, 1, 2
HORIZON_ROW = 1
HORIZON_VIEWS = np.arange(12, 24)  # the views the metric map uses
GRID = 14  # grid cells per image side
FOCAL = 7.0  # in grid cells: 14 / (2 tan(45 deg))
PRINCIPAL = 7.0
HFOV = math.radians(90.0)


def wrap_angle(a):
    """Wraps angles (radians) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def heading_of(vec) -> np.ndarray:
    """Heading (radians, clockwise from +y, in [0, 2 pi)) of world-frame vectors [..., >=2]."""
    v = np.asarray(vec, dtype=np.float64)
    return np.mod(np.arctan2(v[..., 0], v[..., 1]), 2 * np.pi)


def elevation_of(vec) -> np.ndarray:
    """Elevation (radians, up positive) of world-frame vectors [..., 3]."""
    v = np.asarray(vec, dtype=np.float64)
    return np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))


def direction(heading, elevation=0.0) -> np.ndarray:
    """Unit world vector looking along (heading, elevation) [..., 3]."""
    h = np.asarray(heading, dtype=np.float64)
    e = np.asarray(elevation, dtype=np.float64)
    return np.stack(
        np.broadcast_arrays(np.sin(h) * np.cos(e), np.cos(h) * np.cos(e), np.sin(e)), axis=-1
    )


def view_heading(index) -> np.ndarray:
    """Absolute heading (radians) of panorama view ``index`` (0..35)."""
    return (np.asarray(index) % NUM_HEADINGS) * HEADING_STEP


MAP_VIEW_HEADINGS = view_heading(HORIZON_VIEWS)  # [12] absolute radians of the metric map's views


def view_elevation(index) -> np.ndarray:
    """Elevation (radians) of panorama view ``index`` (0..35)."""
    return ELEVATIONS[np.asarray(index) // NUM_HEADINGS]


def view_index(heading, elevation=0.0) -> np.ndarray:
    """Index (0..35) of the panorama view whose centre is nearest to (heading, elevation).

    Column = heading rounded to the nearest 30 degrees; row = the nearest of the three
    elevations (-30, 0, +30 degrees; ties at +-15 degrees go to the horizon row).
    """
    h = np.mod(np.asarray(heading, dtype=np.float64), 2 * np.pi)
    col = np.mod(np.floor(h / HEADING_STEP + 0.5), NUM_HEADINGS).astype(np.int64)
    e = np.asarray(elevation, dtype=np.float64)
    row = np.where(e < -np.radians(15.0) - 1e-9, 0, np.where(e > np.radians(15.0) + 1e-9, 2, 1))
    return (NUM_HEADINGS * row + col).astype(np.int64)


def angle_features(heading, elevation, dim: int = 4) -> np.ndarray:
    """The VLN angle feature: [sin h, cos h, sin e, cos e] repeated to ``dim`` (a multiple of 4)."""
    h = np.asarray(heading, dtype=np.float32)
    e = np.asarray(elevation, dtype=np.float32)
    base = np.stack(np.broadcast_arrays(np.sin(h), np.cos(h), np.sin(e), np.cos(e)), axis=-1)
    if dim % 4:
        raise ValueError(f"angle feature dim {dim} must be a multiple of 4")
    return np.tile(base, dim // 4).astype(np.float32)


def camera_rays(height: int, width: int, vfov: float) -> np.ndarray:
    """Camera-frame ray (x right, y down, z forward) with z = 1 through each pixel centre of an
    image [height, width, 3] with vertical field of view ``vfov`` radians (square pixels).

    Multiplying by planar depth gives the camera-frame point.
    """
    focal = (height / 2.0) / math.tan(vfov / 2.0)
    x = (np.arange(width) + 0.5 - width / 2.0) / focal
    y = (np.arange(height) + 0.5 - height / 2.0) / focal
    return np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((1, 1))), axis=-1)


def grid_rays(grid: int = GRID) -> np.ndarray:
    """:func:`camera_rays` of a grid view's cells [grid, grid, 3] (the 90-degree views)."""
    return camera_rays(grid, grid, HFOV)


def view_rays(height: int, width: int, vfov: float, views=None) -> np.ndarray:
    """World-frame ray (camera z = 1 scale) of every pixel of panorama ``views`` (default all
    36) [V, height, width, 3]: :func:`camera_rays` turned by each view's :func:`camera_axes`."""
    idx = np.arange(NUM_VIEWS) if views is None else np.asarray(views)
    right, down, fwd = camera_axes(view_heading(idx), view_elevation(idx))
    axes = np.stack([right, down, fwd], 1)  # [V, 3 camera axis, 3 world]
    return np.einsum("hwc,vcj->vhwj", camera_rays(height, width, vfov), axes)


def camera_axes(heading, elevation=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame (right, down, forward) unit axes of a camera at (heading, elevation)."""
    h = np.asarray(heading, dtype=np.float64)
    e = np.asarray(elevation, dtype=np.float64)
    fwd = direction(h, e)
    right = np.stack(np.broadcast_arrays(np.cos(h), -np.sin(h), np.zeros_like(h)), axis=-1)
    down = np.cross(fwd, right)  # fwd x right points down for a camera with x right, z forward
    return right, down, fwd


def position_from_pose(pose) -> np.ndarray:
    """Camera position (x, y, z) from a row-major 4x4 camera-to-world pose (16 numbers)."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.size != 16:
        raise ValueError(f"a pose must have 16 numbers, got {p.size}")
    return p[[3, 7, 11]]


def relative_location(src_pos, src_heading, dst_pos):
    """Heading (relative to ``src_heading``, wrapped), elevation and distance from src to dst.

    Returns (rel_heading [...], elevation [...], distance [...]) in radians / metres.
    """
    d = np.asarray(dst_pos, dtype=np.float64) - np.asarray(src_pos, dtype=np.float64)
    dist = np.linalg.norm(d, axis=-1)
    rel = wrap_angle(heading_of(d) - np.asarray(src_heading))
    rel = np.where(dist > 0, rel, 0.0)
    elev = np.where(dist > 0, elevation_of(d), 0.0)
    return rel, elev, dist


def cell_of(rel_forward, rel_right, map_scale: int, cell_size: float):
    """Egocentric cell (row, col) nearest to a point ``rel_forward`` m ahead, ``rel_right`` m right.

    Row ``c - round(forward / cell)``, column ``c + round(right / cell)`` with ``c`` the centre.
    Returned unclamped; callers decide whether to drop or clamp points outside the map.
    """
    c = map_scale // 2
    row = c - np.floor(np.asarray(rel_forward) / cell_size + 0.5).astype(np.int64)
    col = c + np.floor(np.asarray(rel_right) / cell_size + 0.5).astype(np.int64)
    return row, col


def egocentric(points, agent_position, agent_heading):
    """World points [..., 3] -> (forward, right, up) metres relative to the agent."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(agent_position, dtype=np.float64)
    h = float(agent_heading)
    fwd = d[..., 0] * math.sin(h) + d[..., 1] * math.cos(h)
    right = d[..., 0] * math.cos(h) - d[..., 1] * math.sin(h)
    return fwd, right, d[..., 2]


@functools.lru_cache(maxsize=16)
def polar_cell_features(map_scale: int) -> np.ndarray:
    """Egocentric polar position of every cell centre, ``[S * S, 3]`` float32, row-major.

    For the cell (row, col) with centre offsets ``fwd = S/2 - (row + 0.5)`` (forward = up =
    smaller row) and ``right = (col + 0.5) - S/2`` in cells, ``d = hypot(fwd, right)``:
    ``[right / d, fwd / d, d / (S / 2)]``, and ``[0, 0, 0]`` for the centre cell. In terms of
    the paper's ``[cos theta, sin theta, dis]``, theta is measured counter-clockwise from the
    agent's right; equivalently the first two entries are ``[sin h, cos h]`` of the cell's
    heading ``h`` clockwise from forward (Matterport convention, like the angle features).
    This is exactly the reference's ``bevpos_polar``, so official checkpoints see the inputs
    they were trained with.
    """
    s = int(map_scale)
    c = (np.arange(s, dtype=np.float64) + 0.5) - s / 2.0
    fwd = -c[:, None] * np.ones((1, s))
    right = np.ones((s, 1)) * c[None, :]
    d = np.hypot(fwd, right)
    safe = np.where(d > 0, d, 1.0)
    out = np.stack(
        [np.where(d > 0, right / safe, 0.0), np.where(d > 0, fwd / safe, 0.0), d / (s / 2.0)],
        axis=-1,
    )
    return out.reshape(s * s, 3).astype(np.float32)


def centre_index(map_scale: int) -> int:
    """Flat index of the agent's (centre) cell, ``(S * S) // 2`` (220 for ``S = 21``)."""
    return (map_scale * map_scale) // 2


def flat_index(rows, cols, map_scale: int):
    """Flat cell index ``row * S + col`` (works on numpy and jax arrays)."""
    return rows * map_scale + cols
