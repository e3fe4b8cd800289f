"""Perspective views and depth grids resampled from skybox faces, under ``jax.jit``.

A pixel's ray leaves the camera at (heading, elevation) of :mod:`bevbert_jax.geometry`
(x right, y down, z forward; pixel centres at +0.5, a vertical field of view ``vfov`` as the
simulator's ``setCameraVFOV``), is turned into the pose-camera frame of the skybox and meets the
cube face it points at most (:data:`skybox.FACE_AXES`). Colour is bilinear across seams: each
of the four taps is a pixel centre on the face's plane extended past its edge, and a tap beyond
the edge is read from the face its direction falls on (nearest pixel there). Depth is read
nearest, as the simulator's depth texture, and turned from Euclidean distance to planar depth.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax import geometry
from bevbert_jax.features import skybox


class ViewSpec(NamedTuple):
    """Which views to render and how: image size, vertical field of view (degrees), view indices."""

    height: int
    width: int
    vfov: float
    views: tuple[int, ...]


# the 36 views of the view features (DUET / HAMT's simulator settings) and the 12 horizon views of
# the grid features and depth (BEVBert's grid_mp3d_clip.py, grid_depth.py)
PANO_VIEWS = ViewSpec(480, 640, 60.0, tuple(range(geometry.NUM_VIEWS)))
GRID_VIEWS = ViewSpec(224, 224, 90.0, tuple(int(v) for v in geometry.HORIZON_VIEWS))


@functools.lru_cache(maxsize=8)
def view_rays(spec: ViewSpec) -> np.ndarray:
    """World-frame ray of every pixel [V, H, W, 3], scaled so the camera z component is 1."""
    f = (spec.height / 2.0) / math.tan(math.radians(spec.vfov) / 2.0)
    x = (np.arange(spec.width) + 0.5 - spec.width / 2.0) / f
    y = (np.arange(spec.height) + 0.5 - spec.height / 2.0) / f
    cam = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((1, 1))), -1)  # [H, W, 3]
    idx = np.asarray(spec.views)
    right, down, fwd = geometry.camera_axes(
        geometry.view_heading(idx), geometry.view_elevation(idx)
    )
    axes = np.stack([right, down, fwd], 1)  # [V, 3 camera axis, 3 world]
    return np.einsum("hwc,vcj->vhwj", cam, axes).astype(np.float32)


def _face_of(c: jax.Array):
    """Face index and in-face (u, v) in [-1, 1] of pose-frame directions c [..., 3]."""
    axes = jnp.asarray(skybox.FACE_AXES, c.dtype)  # [6, 3 (right, down, look), 3]
    proj = jnp.einsum("...k,fak->...fa", c, axes)  # [..., 6, 3]
    face = jnp.argmax(proj[..., 2], axis=-1)
    sel = jnp.take_along_axis(proj, face[..., None, None], axis=-2)[..., 0, :]
    return face, sel[..., 0] / sel[..., 2], sel[..., 1] / sel[..., 2]


def _pixel(u: jax.Array, size: int) -> jax.Array:
    """Continuous pixel coordinate of face coordinate u (pixel centres at integers)."""
    return (u + 1.0) * (size / 2.0) - 0.5


def _nearest(face, u, v, size: int) -> jax.Array:
    col = jnp.clip(jnp.round(_pixel(u, size)), 0, size - 1).astype(jnp.int32)
    row = jnp.clip(jnp.round(_pixel(v, size)), 0, size - 1).astype(jnp.int32)
    return (face * size + row) * size + col


def _bilinear(flat: jax.Array, c: jax.Array, size: int) -> jax.Array:
    """Colour [..., C] at pose-frame directions c [..., 3] from faces flattened [6 S S, C]."""
    axes = jnp.asarray(skybox.FACE_AXES, c.dtype)
    face, u, v = _face_of(c)
    col, row = _pixel(u, size), _pixel(v, size)
    c0, r0 = jnp.floor(col), jnp.floor(row)
    fc, fr = (col - c0)[..., None], (row - r0)[..., None]
    frame = axes[face]  # [..., 3, 3]
    out = 0.0
    for dr, wr in ((0, 1.0 - fr), (1, fr)):
        for dc, wc in ((0, 1.0 - fc), (1, fc)):
            ut = (c0 + dc + 0.5) * (2.0 / size) - 1.0
            vt = (r0 + dr + 0.5) * (2.0 / size) - 1.0
            d = (
                frame[..., 2, :]
                + ut[..., None] * frame[..., 0, :]
                + vt[..., None] * frame[..., 1, :]
            )
            out = out + wr * wc * flat[_nearest(*_face_of(d), size)]
    return out


def _pose_frame(rays: jax.Array, rotation: jax.Array) -> jax.Array:
    return jnp.einsum("...j,jc->...c", rays, rotation)  # R^T w for camera-to-world R


@functools.partial(jax.jit, static_argnames=("spec",))
def render_rgb(faces: jax.Array, rotation: jax.Array, spec: ViewSpec) -> jax.Array:
    """Views of one viewpoint.

    Args:
      faces: [6, S, S, C] skybox faces (any dtype; read as float32).
      rotation: [3, 3] the pose's camera-to-world rotation (:func:`skybox.pose_rotation`).
      spec: what to render.

    Returns:
      [V, H, W, C] float32, in the faces' units (0..255 for JPEG faces).
    """
    size = faces.shape[1]
    flat = faces.reshape(-1, faces.shape[-1]).astype(jnp.float32)
    rays = jnp.asarray(view_rays(spec))
    rot = rotation.astype(jnp.float32)
    return jax.lax.map(lambda r: _bilinear(flat, _pose_frame(r, rot), size), rays)


@functools.partial(jax.jit, static_argnames=("spec",))
def render_depth(depth_faces: jax.Array, rotation: jax.Array, spec: ViewSpec) -> jax.Array:
    """Planar depth [V, H, W] (metres, 0 where unknown) from Euclidean depth faces [6, S, S]."""
    size = depth_faces.shape[1]
    flat = depth_faces.reshape(-1).astype(jnp.float32)
    rays = jnp.asarray(view_rays(spec))
    rot = rotation.astype(jnp.float32)

    def one(r):
        euclid = flat[_nearest(*_face_of(_pose_frame(r, rot)), size)]
        return euclid / jnp.linalg.norm(r, axis=-1)

    return jax.lax.map(one, rays)


def pool_depth(depth: jax.Array, grid: int = geometry.GRID) -> jax.Array:
    """Mean of the non-zero pixels of each of grid x grid blocks [..., H, W] -> [..., grid, grid]
    (0 where a block has none), as the authors' masked average pooling."""
    *lead, h, w = depth.shape
    if h % grid or w % grid:
        raise ValueError(f"depth {h} x {w} does not split into {grid} x {grid} blocks")
    blocks = depth.reshape(*lead, grid, h // grid, grid, w // grid)
    total = blocks.sum(axis=(-3, -1))
    count = (blocks != 0).sum(axis=(-3, -1))
    return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)
