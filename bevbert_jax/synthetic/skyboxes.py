"""Skyboxes of the synthetic world, in Matterport's layout (:mod:`bevbert_jax.features.skybox`).

Each face pixel is one ray cast through its centre (:func:`render.cast`): the depth face holds
its Euclidean distance, the colour face a colour per surface kind (wall, floor, ceiling, each
furniture kind) from a fixed palette, shaded by distance and by a 0.25 m checker of the hit
point, so an image encoder sees edges, texture and perspective. Faces follow the viewpoint's
connectivity pose, so ``extract-features`` reads them as it reads Matterport's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.features import skybox
from bevbert_jax.synthetic import render
from bevbert_jax.synthetic.generate import load_floorplan

PALETTE = np.random.default_rng(0x5C1B0).integers(40, 256, (len(render.KIND_INDEX), 3))


def face_rays(rotation, size: int) -> np.ndarray:
    """World ray through each face pixel centre [6, S, S, 3] (look + u right + v down)."""
    fr = skybox.face_frames(rotation)  # [6, 3, 3]
    t = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    return (
        fr[:, None, None, 2]
        + t[None, None, :, None] * fr[:, None, None, 0]
        + t[None, :, None, None] * fr[:, None, None, 1]
    )


def skybox_faces(prims: render.Primitives, position, rotation, size: int):
    """(rgb [6, S, S, 3] uint8, Euclidean depth [6, S, S] float32 metres) of one viewpoint."""
    rays = face_rays(rotation, size).reshape(-1, 3)
    t, _, kind, _ = render.cast(prims, position, rays)
    dist = t * np.linalg.norm(rays, axis=-1)
    pts = np.asarray(position, np.float64) + t[:, None] * rays
    checker = np.floor(pts / 0.25).astype(np.int64).sum(-1) % 2
    shade = (0.85 + 0.15 * checker) / (1.0 + 0.06 * dist)
    rgb = np.clip(PALETTE[kind] * shade[:, None], 0, 255).round().astype(np.uint8)
    return rgb.reshape(6, size, size, 3), dist.reshape(6, size, size).astype(np.float32)


def write_skyboxes(
    world_dir: str | os.PathLike,
    scans_dir: str | os.PathLike,
    scans: Sequence[str] | None = None,
    size: int = 256,
    progress: bool = True,
) -> dict[str, int]:
    """Writes ``{vp}_skybox_small.jpg`` and ``{vp}_skybox_depth_small.png`` of every viewpoint.

    Viewpoints whose two files exist are kept as they are (a stopped run resumes).

    Returns:
      ``{"written": n, "kept": m}``.
    """
    from tqdm import tqdm

    from bevbert_jax.world import scenes

    world_dir, scans_dir = Path(world_dir), Path(scans_dir)
    conn = world_dir / "connectivity"
    if scans is None:
        listed = conn / "scans.txt"
        if not listed.is_file():
            raise DataError(f"{listed} is missing: {world_dir} is not a synthetic world")
        scans = [s.strip() for s in listed.read_text().splitlines() if s.strip()]
    if size < 8:
        raise DataError(f"a skybox face needs at least 8 pixels a side, got {size}")
    jobs = []
    for scan in scans:
        house = load_floorplan(world_dir, scan)
        entries = json.loads(scenes.connectivity_path(conn, scan).read_text())
        poses = {v["image_id"]: v["pose"] for v in entries}
        lost = [vp for vp in house.vp_ids if vp not in poses]
        if lost:
            raise DataError(
                f"{scenes.connectivity_path(conn, scan)} lacks viewpoint {lost[0]} of the floor "
                f"plan: {world_dir} is damaged; make the world again (make-world)"
            )
        for k, vp in enumerate(house.vp_ids):
            jobs.append((scan, house, k, vp, poses[vp]))
    counts = {"written": 0, "kept": 0}
    prims = {}
    for scan, house, k, vp, pose in tqdm(
        jobs, desc="skyboxes", unit="viewpoint", disable=not progress
    ):
        rgb_p, depth_p = (
            skybox.small_path(scans_dir, scan, vp),
            skybox.depth_path(scans_dir, scan, vp),
        )
        if rgb_p.is_file() and depth_p.is_file():
            counts["kept"] += 1
            continue
        if scan not in prims:
            prims = {scan: render.Primitives(house)}
        rgb, depth = skybox_faces(prims[scan], house.vp_pos[k], skybox.pose_rotation(pose), size)
        skybox.write_strip(depth_p, depth)
        skybox.write_strip(rgb_p, rgb)
        counts["written"] += 1
    return counts
