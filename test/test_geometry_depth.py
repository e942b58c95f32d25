"""Depth images and pixel lookups (``megapose_core.geometry.depth`` and ``.pixels``): invalid values read as
missing, nearest-pixel lookups under points, points behind the camera and outside the image."""
import numpy as np

from megapose_core.geometry.depth import (depth_under_points, sample_depth, valid_depth, valid_pixels_in_box)
from megapose_core.geometry.pixels import camera_to_pixels, nearest_pixels


def test_invalid_depth_values_are_no_measurement():
    depth = np.array([[1.0, 0.0, np.nan], [np.inf, -2.0, 0.5]], np.float32)
    assert valid_depth(depth).tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 0.5]]
    assert valid_depth(depth).dtype == np.float32
    assert valid_pixels_in_box(depth, (0, 0, 3, 2)) == 2 and valid_pixels_in_box(depth, (1, 0, 2, 2)) == 0
    values, inside = sample_depth(depth, np.array([0.0, 2.0, 1.0, 5.0]), np.array([0.0, 0.0, 1.0, 0.0]))
    assert values.tolist() == [1.0, 0.0, 0.0, 0.0] and inside.tolist() == [True, True, True, False]


def test_depth_under_points_reads_the_pixel_under_each_point():
    depth = np.zeros((4, 5), np.float32)
    depth[2, 3] = 1.5
    depth[1, 1] = np.nan
    K = np.array([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    # A point on pixel (u=3, v=2); one on a NaN pixel; one behind the camera; one outside the image.
    pts = np.array([[[0.1 * 1.4, 0.0, 1.4], [-0.1, -0.1, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]]])
    o, u, v, inside = depth_under_points(pts, depth, K)
    assert o.tolist() == [[1.5, 0.0, 0.0, 0.0]]
    assert (u[0, 0], v[0, 0]) == (3, 2) and inside.tolist() == [[True, True, False, False]]


def test_pixels_of_points_and_nearest_pixel_rounding():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    u, v = camera_to_pixels(np.array([[0.1, -0.2, 1.0], [0.0, 0.0, -1.0]]), K)
    assert (u[0], v[0]) == (60.0, 20.0)
    assert u[1] == -500.0 and v[1] == -400.0      # behind the camera: far outside, not a division by ~0
    cols, rows, inside = nearest_pixels(np.array([-0.6, -0.4, 9.4, 9.6]), np.zeros(4), (5, 10))
    assert cols.tolist() == [0, 0, 9, 9] and inside.tolist() == [False, True, True, False]
