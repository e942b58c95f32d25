"""Crop boxes, crop intrinsics and RoI-align crops against the official MegaPose outputs."""
import cv2
import numpy as np
import pytest
import torch

from megapose_core.geometry.camera import K_crop_resize, check_boxes, check_K, check_poses
from megapose_core.geometry.crops import crop_boxes, crop_geometry, crop_rgbd, roi_align
from megapose_core.geometry.transforms import normalize_T
from megapose_core.meshes import MeshDatabase


def rel_err(a, b, floor=1e-3):
    return float(np.max(np.abs(np.asarray(a) - b) / (np.abs(b) + floor)))


@pytest.fixture(scope="module")
def image_3(lmo_dir):
    rgb = cv2.imread(str(lmo_dir / "test/000002/rgb/000003.png"))[:, :, ::-1].copy()
    depth = cv2.imread(str(lmo_dir / "test/000002/depth/000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    return torch.from_numpy(rgb).permute(2, 0, 1).float() / 255, torch.from_numpy(depth)


@pytest.mark.parametrize("prefix", ["rgb", "rgbd"])
def test_crop_geometry_all_10_poses(golden, lmo_dir, prefix):
    """GT, perturbed, out-of-image (7), close (8) and far (9) poses: boxes, centres and K_crop."""
    g = golden("crops")
    label = f"obj_{int(g[prefix + '_obj_id']):06d}"
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
    points = db.sample_points([label], 2000)
    assert np.array_equal(points[0].numpy(), g[prefix + "_points_2000"])
    TCO = normalize_T(torch.from_numpy(g[prefix + "_TCO_raw"]))
    assert np.abs(TCO.numpy() - g[prefix + "_TCO_input"]).max() < 1e-6
    K = torch.from_numpy(g[prefix + "_K"])[None].repeat(10, 1, 1)
    geo = crop_geometry(K, TCO, points.repeat(10, 1, 1), (480, 640))
    assert rel_err(geo.center_uv.numpy(), g[prefix + "_center_uv"]) < 1e-5
    assert rel_err(geo.boxes_rend.numpy(), g[prefix + "_boxes_rend"]) < 1e-5
    assert rel_err(geo.boxes_crop.numpy(), g[prefix + "_boxes_crop"]) < 1e-5
    assert rel_err(geo.K_crop.numpy(), g[prefix + "_K_crop"]) < 1e-5
    # Crop 7 leaves the image: boxes are neither rounded nor clamped.
    x1, y1, x2, y2 = geo.boxes_crop[7].tolist()
    assert x1 < 0 or y1 < 0 or x2 > 640 or y2 > 480


def test_rgb_crops_match_roi_align(golden, image_3):
    g = golden("crops")
    rgb, _ = image_3
    crops = crop_rgbd(rgb[None], torch.from_numpy(g["rgb_boxes_crop"]))
    assert crops.shape == (10, 3, 240, 320)
    assert np.abs(crops.numpy() - g["rgb_rgb_crop"]).max() < 1e-4


def test_depth_crops_and_validity_rule(golden, image_3):
    g = golden("crops")
    rgb, depth = image_3
    assert float((depth > 0).float().mean()) == pytest.approx(float(g["rgbd_depth_image_m_nonzero_frac"]), abs=1e-6)
    rgbd = torch.cat((rgb, depth[None]), 0)[None]
    boxes = torch.from_numpy(g["rgbd_boxes_crop"])
    crops = crop_rgbd(rgbd, boxes)
    assert np.abs(crops[:, :3].numpy() - g["rgb_rgb_crop"]).max() < 1e-4
    assert np.abs(crops[:, 3].numpy() - g["rgbd_depth_crop"]).max() < 1e-4
    valid = roi_align((depth > 0).float()[None, None], boxes)[:, 0]
    assert np.abs(valid.numpy() - g["rgbd_depth_valid_roi"]).max() < 1e-4
    # Pixels with interpolated validity < 0.99 carry no depth.
    assert (crops[:, 3][valid < 0.99] == 0).all()


def test_roi_align_per_image_indices():
    """Boxes crop the image their index names; an all-outside box gives zeros."""
    images = torch.stack((torch.zeros(3, 48, 64), torch.ones(3, 48, 64)))
    boxes = torch.tensor([[5.0, 5.0, 30.0, 25.0], [5.0, 5.0, 30.0, 25.0], [100.0, 100.0, 130.0, 120.0]])
    crops = roi_align(images, boxes, (12, 16), image_ids=torch.tensor([1, 0, 1]))
    assert torch.allclose(crops[0], torch.ones_like(crops[0]))
    assert torch.allclose(crops[1], torch.zeros_like(crops[1]))
    assert torch.allclose(crops[2], torch.zeros_like(crops[2]))


def test_multi_object_crop_boxes(golden, lmo_dir):
    """With all 8 LM-O objects in the database the padded 2000-point samples change the boxes."""
    g = golden("crops")
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[f"obj_{i:06d}" for i in g["mo_db_obj_ids"]])
    labels = [f"obj_{i:06d}" for i in g["mo_obj_ids"]]
    points = db.sample_points(labels, 2000)
    assert np.array_equal(points.numpy(), g["mo_points_2000"])
    K = torch.from_numpy(g["rgb_K"])[None].repeat(len(labels), 1, 1)
    geo = crop_geometry(K, torch.from_numpy(g["mo_TCO_input"]), points, (480, 640))
    assert rel_err(geo.boxes_rend.numpy(), g["mo_boxes_rend"]) < 1e-5
    assert rel_err(geo.boxes_crop.numpy(), g["mo_boxes_crop"]) < 1e-5
    assert rel_err(geo.K_crop.numpy(), g["mo_K_crop"]) < 1e-5


def test_crop_box_rule_aspect():
    """Crop boxes keep the image aspect ratio and the 1.4 margin around the farthest edge."""
    boxes = crop_boxes(torch.tensor([[100.0, 100.0]]), torch.tensor([[90.0, 60.0, 120.0, 110.0]]), (480, 640))
    w, h = (boxes[0, 2] - boxes[0, 0]).item(), (boxes[0, 3] - boxes[0, 1]).item()
    assert w / h == pytest.approx(4 / 3)
    assert h == pytest.approx(2 * 1.4 * 40)


def test_K_crop_maps_box_corners_to_crop_corners():
    K = torch.tensor([[[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]])
    box = torch.tensor([[100.0, 50.0, 260.0, 170.0]])
    Kc = K_crop_resize(K, box)
    # A ray through the box centre lands at the crop centre ((W-1)/2, (H-1)/2).
    X = torch.linalg.solve(K[0], torch.tensor([180.0, 110.0, 1.0]))
    uv = Kc[0] @ X
    assert uv[0] / uv[2] == pytest.approx(159.5) and uv[1] / uv[2] == pytest.approx(119.5)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="non-finite"):
        check_K(torch.tensor([[[float("nan"), 0, 1], [0, 1, 1], [0, 0, 1]]]))
    with pytest.raises(ValueError, match="singular"):
        check_K(torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match=r"\[..., 3, 3\]"):
        check_K(torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="degenerate"):
        check_boxes(torch.tensor([[10.0, 10.0, 10.0, 20.0]]))
    with pytest.raises(ValueError, match="non-finite"):
        check_boxes(torch.tensor([[10.0, float("inf"), 30.0, 20.0]]))
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -0.5
    with pytest.raises(ValueError, match="behind the camera"):
        check_poses(T)
    T[0, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        check_poses(T)
