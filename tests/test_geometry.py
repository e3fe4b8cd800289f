"""The fixed conventions, checked on hand-computed cases."""

import math

import numpy as np

from bevbert_jax import geometry as g


def test_heading_clockwise_from_plus_y():
    assert math.isclose(g.heading_of([0.0, 1.0]), 0.0)
    assert math.isclose(g.heading_of([1.0, 0.0]), math.pi / 2)  # east is 90 deg clockwise
    assert math.isclose(g.heading_of([0.0, -1.0]), math.pi)
    assert math.isclose(g.heading_of([-1.0, 0.0]), 3 * math.pi / 2)
    np.testing.assert_allclose(g.direction(math.pi / 2), [1, 0, 0], atol=1e-12)


def test_view_index_rows_and_columns():
    assert g.view_index(0.0, 0.0) == 12
    assert g.view_index(math.radians(30), 0.0) == 13
    assert g.view_index(math.radians(44), 0.0) == 13
    assert g.view_index(math.radians(46), 0.0) == 14
    assert g.view_index(math.radians(350), 0.0) == 12  # wraps to column 0
    assert g.view_index(math.radians(90), math.radians(-30)) == 3
    assert g.view_index(math.radians(90), math.radians(30)) == 27
    for i in range(36):
        assert g.view_index(g.view_heading(i), g.view_elevation(i)) == i


def test_grid_rays_centre_and_edges():
    r = g.grid_rays()
    assert r.shape == (14, 14, 3)
    # cell (0, 0) is top-left: left (x<0) and up (y<0); the edge of a 90 deg image is at +-1
    np.testing.assert_allclose(r[0, 0], [-6.5 / 7, -6.5 / 7, 1.0])
    np.testing.assert_allclose(r[7, 7], [0.5 / 7, 0.5 / 7, 1.0])


def test_camera_axes_right_handed_down():
    right, down, fwd = g.camera_axes(0.0)
    np.testing.assert_allclose(fwd, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(right, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(down, [0, 0, -1], atol=1e-12)
    right, down, fwd = g.camera_axes(math.pi / 2)  # looking east: right is south
    np.testing.assert_allclose(right, [0, -1, 0], atol=1e-12)


def test_relative_location():
    rel, elev, dist = g.relative_location([0, 0, 0], math.pi / 2, [0, 2, 0])
    assert math.isclose(rel, -math.pi / 2)  # north is 90 deg to the left when facing east
    assert math.isclose(dist, 2.0) and math.isclose(elev, 0.0)


def test_cell_of_forward_is_up():
    row, col = g.cell_of(1.0, 0.0, 21, 0.5)
    assert (row, col) == (8, 10)  # 1 m ahead: two cells above the centre (10, 10)
    row, col = g.cell_of(0.0, 0.5, 21, 0.5)
    assert (row, col) == (10, 11)
    fwd, right, up = g.egocentric([[1.0, 0.0, 0.2]], [0, 0, 0], math.pi / 2)
    assert math.isclose(fwd[0], 1.0) and abs(right[0]) < 1e-12 and math.isclose(up[0], 0.2)


def test_pose_position():
    pose = np.eye(4)
    pose[:3, 3] = [1.5, -2.0, 0.7]
    np.testing.assert_allclose(g.position_from_pose(pose.reshape(-1)), [1.5, -2.0, 0.7])
