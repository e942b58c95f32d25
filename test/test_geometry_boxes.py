"""2D boxes (``megapose_core.geometry.boxes``): IoU against hand-computed overlaps, boxes of masks and of
projected points against a direct projection, clipping."""
import numpy as np
import pytest
import torch

from megapose_core.geometry.boxes import (box_area, box_iou, camera_points_boxes, clip_boxes, masked_boxes,
                                          object_points_boxes)
from megapose_core.geometry.camera import project_points


def test_box_iou_of_known_overlaps_broadcasts_and_handles_empty_boxes():
    a = np.array([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 0.0, 0.0], [20.0, 20.0, 30.0, 30.0]])
    assert box_iou(a, [5.0, 0.0, 15.0, 10.0]).tolist() == pytest.approx([50 / 150, 0.0, 0.0])
    assert float(box_iou((0, 0, 4, 4), (0, 0, 4, 4))) == 1.0
    assert float(box_iou((0, 0, 4, 4), (1, 1, 3, 3))) == pytest.approx(4 / 16)
    assert box_area([[2, 2, 1, 5]]).tolist() == [0.0]       # inverted: empty


def test_masked_boxes_are_bop_boxes_of_the_true_samples():
    mask = np.array([[True, True, False], [False, False, False]])
    u = np.array([[3.0, 7.0, 100.0], [1.0, 2.0, 3.0]])
    v = np.array([[5.0, 5.0, 100.0], [1.0, 2.0, 3.0]])
    boxes = masked_boxes(mask, u, v)
    assert boxes[0].tolist() == [3, 5, 8, 6]       # x2 = max u + 1, y2 = max v + 1
    assert boxes[1].tolist() == [0, 0, 0, 0]       # an empty mask
    assert masked_boxes(mask, u[0], v[0]).tolist() == boxes.tolist()   # shared coordinates [N]


def test_clip_boxes_keeps_the_part_inside_the_image():
    assert clip_boxes([[-5.0, 10.0, 700.0, 500.0]], (480, 640)).tolist() == [[0.0, 10.0, 640.0, 480.0]]


def test_projected_point_boxes_match_the_official_projection():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.05, 0.05, (3, 50, 3))
    TCO = np.tile(np.eye(4), (3, 1, 1))
    TCO[:, :3, 3] = [[0.0, 0.0, 0.5], [0.1, -0.05, 0.8], [0.0, 0.0, 0.02]]   # the last one closer than Z_MIN
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    uv = project_points(torch.from_numpy(points), torch.from_numpy(K)[None].expand(3, 3, 3),
                        torch.from_numpy(TCO)).numpy()
    want = np.concatenate((uv.min(1), uv.max(1)), -1)
    assert np.allclose(object_points_boxes(points, TCO, K), want, atol=1e-9)
    cam = points @ TCO[:, :3, :3].transpose(0, 2, 1) + TCO[:, None, :3, 3]
    assert np.allclose(camera_points_boxes(cam, K), want, atol=1e-9)
