"""Synthetic renderer: hand-computed depth and semantics, and depth that lifts onto surfaces."""

import math

import numpy as np
import pytest

from bevbert_jax import geometry, synthetic
from bevbert_jax.config import load as config_lib
from bevbert_jax.synthetic import house as L
from bevbert_jax.synthetic import layout
from bevbert_jax.synthetic import render as R
from bevbert_jax.world import classes

CEIL = 2.5
CAM = 1.5
HALF_T = L.WALL_T / 2


@pytest.fixture(scope="module")
def tiny_house():
    cfg = config_lib.load_config("synthetic")
    house = synthetic.build_house(cfg.world, 1)
    return house, R.Primitives(house)


def square_room():
    """A 4 m square room centred on the origin, a cabinet ahead and a plant to the east."""
    rooms = [L.Room(0, "bedroom", (-2.0, -2.0, 2.0, 2.0))]
    walls = layout.build_walls(rooms, [], CEIL)
    cabinet = L.Obj(0, "cabinet", 0, boxes=[(-0.5, 1.0, 0.0, 0.5, 1.4, 1.0)])
    plant = L.Obj(1, "plant", 0, cyl=(1.0, 0.0, 0.25, 0.0, 1.2))
    house = L.House(
        scan="hand",
        ceiling=CEIL,
        camera_height=CAM,
        rooms=rooms,
        doors=[],
        walls=walls,
        objects=[cabinet, plant],
    )
    return house, R.render_viewpoint(R.Primitives(house), (0.0, 0.0, CAM))


def cell(i):  # camera-frame coordinate of grid cell i (focal 7, centre 7, +0.5)
    return (i + 0.5 - 7.0) / 7.0


def test_depth_and_semantics_by_hand():
    _, obs = square_room()
    d, s = obs["depth"], obs["semantics"]
    wall, floor, ceiling = (classes.class_index(n) for n in ("wall", "floor", "ceiling"))
    # view 12 looks along +y (heading 0); west/east walls too far for the central cells
    # centre cell: planar depth is the distance to the wall's inner face, 2 - half thickness
    assert d[12, 7, 7] == pytest.approx(2.0 - HALF_T, abs=1e-4)
    assert s[12, 7, 7] == wall
    # top row: rising 6.5/7 per metre of depth, the ceiling (1 m above) comes first
    assert d[12, 0, 7] == pytest.approx((CEIL - CAM) / (6.5 / 7), abs=1e-4)
    assert s[12, 0, 7] == ceiling
    # bottom-left cell: the floor 1.5 m below (x = -1.5 m there: left of the cabinet)
    assert d[12, 13, 0] == pytest.approx(CAM / (6.5 / 7), abs=1e-4)
    assert s[12, 13, 0] == floor
    # row 11 hits the cabinet's front face (y = 1.0) at height 1.5 - 1.0 * 4.5/7 < 1.0
    assert d[12, 11, 7] == pytest.approx(1.0, abs=1e-4)
    assert s[12, 11, 7] == classes.class_index("cabinet")
    assert obs["inst"][12, 11, 7] == 0
    # the upward view (index 24, elevation +30 deg): ray y-component cos30 + sin30 * y_cam
    ry = math.cos(math.radians(30)) + math.sin(math.radians(30)) * cell(7)
    rz = math.sin(math.radians(30)) - math.cos(math.radians(30)) * cell(7)
    t_wall = (2.0 - HALF_T) / ry
    assert CAM + rz * t_wall < CEIL  # still the wall, below the ceiling
    assert d[24, 7, 7] == pytest.approx(t_wall, abs=1e-4)
    assert s[24, 7, 7] == wall
    # view 15 looks along +x at the plant (r 0.25 at x = 1): ray (1, -x_cam, -y_cam)
    x, y = cell(7), cell(10)
    a, b, c = 1 + x * x, -2.0, 1 - 0.25**2  # |(t, -x t) - (1, 0)|^2 = r^2
    t = (-b - math.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert CAM - y * t < 1.2
    assert d[15, 10, 7] == pytest.approx(t, abs=1e-4)
    assert s[15, 10, 7] == classes.class_index("plant")
    assert obs["inst"][15, 10, 7] == 1


def lift(depth, position):
    """World points [12, 14, 14, 3] of the 12 horizon views by the camera model."""
    rays = geometry.grid_rays()
    out = []
    for k, view in enumerate(geometry.HORIZON_VIEWS):
        right, down, fwd = geometry.camera_axes(geometry.view_heading(view), 0.0)
        cam = rays * depth[k][..., None]
        out.append(position + cam[..., :1] * right + cam[..., 1:2] * down + cam[..., 2:] * fwd)
    return np.stack(out)


def on_box_surface(p, boxes, tol=2e-3):
    """[M, P]: point p[m] lies on the boundary of box P (inside grown, outside shrunk)."""
    lo, hi = boxes[None, :, :3], boxes[None, :, 3:]
    q = p[:, None]
    inside_grown = ((q >= lo - tol) & (q <= hi + tol)).all(-1)
    inside_shrunk = ((q > lo + tol) & (q < hi - tol)).all(-1)
    return inside_grown & ~inside_shrunk


def test_lifted_depth_lands_on_the_surfaces_hit(tiny_house):
    house, prims = tiny_house
    for k in (0, len(house.vp_ids) // 2, len(house.vp_ids) - 1):
        pos = house.vp_pos[k]
        obs = R.render_viewpoint(prims, pos)
        h = geometry.HORIZON_VIEWS
        pts = lift(obs["depth"][h], pos).reshape(-1, 3)
        sem = obs["semantics"][h].reshape(-1)
        floor, ceiling = classes.class_index("floor"), classes.class_index("ceiling")
        assert np.allclose(pts[sem == floor, 2], 0.0, atol=1e-3)
        assert np.allclose(pts[sem == ceiling, 2], house.ceiling, atol=1e-3)
        rest = (sem != floor) & (sem != ceiling)
        p, c = pts[rest], sem[rest]
        inst = obs["inst"][h].reshape(-1)[rest]  # the object hit (-1: a wall)
        on_box = (
            on_box_surface(p, prims.boxes)
            & (prims.box_cls[None] == c[:, None])
            & (prims.box_inst[None] == inst[:, None])
        )
        cy = prims.cyls
        radial = np.hypot(p[:, None, 0] - cy[None, :, 0], p[:, None, 1] - cy[None, :, 1])
        on_cyl = (
            (np.abs(radial - cy[None, :, 2]) < 2e-3)
            & (p[:, None, 2] >= cy[None, :, 3] - 2e-3)
            & (p[:, None, 2] <= cy[None, :, 4] + 2e-3)
        ) | (
            (radial <= cy[None, :, 2] + 2e-3)
            & (
                (np.abs(p[:, None, 2] - cy[None, :, 3]) < 2e-3)
                | (np.abs(p[:, None, 2] - cy[None, :, 4]) < 2e-3)
            )
        )
        on_cyl &= (prims.cyl_cls[None] == c[:, None]) & (prims.cyl_inst[None] == inst[:, None])
        ok = on_box.any(1) | on_cyl.any(1)
        assert ok.all(), f"{(~ok).sum()} lifted points are on no surface of their class"


def test_visible_objects_boxes():
    house, obs = square_room()
    vis = R.visible_objects(obs, house)
    assert set(vis) == {"0", "1"}
    cab = vis["0"]
    assert cab["name"] == "cabinet"
    assert 12 in cab["visible_pos"] and len(cab["bbox2d"]) == len(cab["visible_pos"])
    x, y, w, h = cab["bbox2d"][cab["visible_pos"].index(12)]
    # rows/cols that see the cabinet in view 12, by hand from the mask
    rows, cols = np.nonzero(obs["inst"][12] == 0)
    assert (x, y) == (cols.min() * 16, rows.min() * 16)
    assert (w, h) == ((cols.max() - cols.min() + 1) * 16, (rows.max() - rows.min() + 1) * 16)


def test_features_same_spot_similar_from_two_viewpoints():
    house, _ = square_room()
    prims = R.Primitives(house)
    enc = R.VisualEncoder(0, 32, 24, noise=0.05)
    a = R.render_viewpoint(prims, (0.0, 0.0, CAM))
    b = R.render_viewpoint(prims, (-0.6, -0.3, CAM))
    fa = enc.cell_features(a, 0, prims.room_type, np.random.default_rng(0))
    fb = enc.cell_features(b, 0, prims.room_type, np.random.default_rng(1))
    cab_a = fa[a["inst"] == 0]
    cab_b = fb[b["inst"] == 0]
    wall_b = fb[b["semantics"] == classes.class_index("wall")]

    def cos(u, v):
        return float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    same = cos(cab_a.mean(0), cab_b.mean(0))
    other = cos(cab_a.mean(0), wall_b.mean(0))
    assert same > 0.9 and other < 0.5
    grid, view = enc.encode(a, 0, prims.room_type, np.random.default_rng(0))
    assert grid.shape == (12, 14, 14, 32) and view.shape == (36, 24)
