"""Perspective views and depth grids resampled from skybox faces, under ``jax.jit``.

A pixel's ray leaves the camera at (heading, elevation) of :mod:`bevbert_jax.geometry`
(x right, y down, z forward; pixel centres at +0.5, a vertical field of view ``vfov`` as the
simulator's ``setCameraVFOV``), is turned into the pose-camera frame of the skybox and meets the
cube face it points at most (:data:`skybox.FACE_AXES`). Colour is bilinear across seams: each
face is given a one-pixel border whose pixel centres lie on the face's plane extended past its
edge, read from the face each one's direction falls on (nearest pixel there), and the four taps
are read from the bordered face. Depth is read nearest, as the simulator's depth texture, and
turned from Euclidean distance to planar depth.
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
    return geometry.view_rays(spec.height, spec.width, math.radians(spec.vfov), spec.views).astype(
        np.float32
    )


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


def pad_faces(faces: jax.Array) -> jax.Array:
    """[6, S, S, C] -> [6, S + 2, S + 2, C]: each face with a one-pixel border read from its
    neighbours (the border pixel centres on the face's extended plane, looked up nearest), so
    that bilinear taps never leave a face."""
    size = faces.shape[1]
    axes = jnp.asarray(skybox.FACE_AXES, jnp.float32)
    t = (jnp.arange(-1, size + 1, dtype=jnp.float32) + 0.5) * (2.0 / size) - 1.0
    d = (
        axes[:, None, None, 2]
        + t[None, None, :, None] * axes[:, None, None, 0]
        + t[None, :, None, None] * axes[:, None, None, 1]
    )  # [6, S + 2, S + 2, 3] pose-frame directions
    flat = faces.reshape(-1, faces.shape[-1])
    return flat[_nearest(*_face_of(d), size)]


def _bilinear(padded: jax.Array, c: jax.Array) -> jax.Array:
    """Colour [..., C] at pose-frame directions c [..., 3] from :func:`pad_faces` output."""
    size = padded.shape[1] - 2
    flat = padded.reshape(-1, padded.shape[-1])
    face, u, v = _face_of(c)
    col = jnp.clip(_pixel(u, size), -0.5, size - 0.5) + 1.0  # in padded pixels
    row = jnp.clip(_pixel(v, size), -0.5, size - 0.5) + 1.0
    c0 = jnp.floor(col).astype(jnp.int32)
    r0 = jnp.floor(row).astype(jnp.int32)
    fc, fr = (col - c0)[..., None], (row - r0)[..., None]
    base = (face * (size + 2) + r0) * (size + 2) + c0
    w = size + 2
    return (1.0 - fr) * ((1.0 - fc) * flat[base] + fc * flat[base + 1]) + fr * (
        (1.0 - fc) * flat[base + w] + fc * flat[base + w + 1]
    )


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
    padded = pad_faces(faces.astype(jnp.float32))
    rays = jnp.asarray(view_rays(spec))
    rot = rotation.astype(jnp.float32)
    return jax.lax.map(lambda r: _bilinear(padded, _pose_frame(r, rot)), rays)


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
