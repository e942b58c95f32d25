"""Crop boxes, crop intrinsics and RoI-align crops against the official MegaPose outputs.

Every input (image, object, poses, K) comes from the golden file's own records, and every tolerance is a
float32 bound computed from those inputs (``float32_bounds``), so the tests hold on any golden set made
by the same official-code script.
"""
import json

import cv2
import numpy as np
import pytest
import torch

from float32_bounds import K_crop_tol, crop_box_tol, projection_tol, roi_align_tol, rotation_tol
from megapose_core.geometry.camera import K_crop_resize, check_boxes, check_K, check_poses
from megapose_core.geometry.crops import DEPTH_VALID_MIN, crop_boxes, crop_geometry, crop_rgbd, roi_align
from megapose_core.geometry.transforms import normalize_T
from megapose_core.meshes import MeshDatabase

SCENE = "test/000002"   # the golden README: LM-O scene 000002
IMAGE_HW = (480, 640)


def lmo_rgb(lmo_dir, image_id: int) -> torch.Tensor:
    """[3, H, W] RGB in [0, 1] of an LM-O image of the golden scene (its depth is not read: it need not exist)."""
    rgb = cv2.imread(str(lmo_dir / SCENE / "rgb" / f"{image_id:06d}.png"))[:, :, ::-1].copy()
    return torch.from_numpy(rgb).permute(2, 0, 1).float() / 255


def lmo_image(lmo_dir, image_id: int):
    """([3, H, W] RGB in [0, 1], [H, W] depth metres) of an LM-O image of the golden scene."""
    scene = lmo_dir / SCENE
    rgb = lmo_rgb(lmo_dir, image_id)
    depth_scale = json.loads((scene / "scene_camera.json").read_text())[str(image_id)].get("depth_scale", 1.0)
    depth = cv2.imread(str(scene / "depth" / f"{image_id:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    return rgb, torch.from_numpy(depth * depth_scale / 1000)


def leaves_image(boxes: np.ndarray) -> np.ndarray:
    """[B] bool: the box is not inside the image."""
    H, W = IMAGE_HW
    return (boxes[:, 0] < 0) | (boxes[:, 1] < 0) | (boxes[:, 2] > W) | (boxes[:, 3] > H)


def check_crop_geometry(geo, K, TCO_ref, points, ref_center_uv, ref_boxes_rend, ref_boxes_crop, ref_K_crop):
    """Our crop geometry against the official one, within the float32 bounds of these inputs."""
    uv_tol = projection_tol(points, TCO_ref, K)
    box_tol = crop_box_tol(uv_tol, ref_boxes_crop.astype(np.float64))
    k_tol = K_crop_tol(K, ref_boxes_crop.astype(np.float64), box_tol)
    assert (np.abs(geo.center_uv.numpy() - ref_center_uv) <= uv_tol[:, None]).all()
    assert (np.abs(geo.boxes_rend.numpy() - ref_boxes_rend) <= uv_tol[:, None]).all()
    assert (np.abs(geo.boxes_crop.numpy() - ref_boxes_crop) <= box_tol[:, None]).all()
    assert (np.abs(geo.K_crop.numpy() - ref_K_crop) <= k_tol).all()
    return box_tol


@pytest.mark.parametrize("prefix", ["rgb", "rgbd"])
def test_crop_geometry_all_10_poses(golden, lmo_dir, prefix):
    """GT, perturbed, out-of-image, close and far poses: boxes, centres and K_crop."""
    g = golden("crops")
    label = f"obj_{int(g[prefix + '_obj_id']):06d}"
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
    points = db.sample_points([label], 2000)
    assert np.array_equal(points[0].numpy(), g[prefix + "_points_2000"])
    TCO = normalize_T(torch.from_numpy(g[prefix + "_TCO_raw"]))
    assert np.abs(TCO.numpy() - g[prefix + "_TCO_input"]).max() <= rotation_tol()
    n = len(TCO)
    K = torch.from_numpy(g[prefix + "_K"])[None].repeat(n, 1, 1)
    geo = crop_geometry(K, TCO, points.repeat(n, 1, 1), IMAGE_HW)
    check_crop_geometry(geo, g[prefix + "_K"].astype(np.float64), g[prefix + "_TCO_input"], g[prefix + "_points_2000"],
                        g[prefix + "_center_uv"], g[prefix + "_boxes_rend"], g[prefix + "_boxes_crop"],
                        g[prefix + "_K_crop"])
    # Crop boxes that leave the image (the script places some poses so) are neither rounded nor clamped:
    # ours leave it exactly where the official ones do.
    assert np.array_equal(leaves_image(geo.boxes_crop.numpy()), leaves_image(g[prefix + "_boxes_crop"]))


def test_rgb_crops_match_roi_align(golden, lmo_dir):
    g = golden("crops")
    rgb = lmo_rgb(lmo_dir, int(g["rgb_image_id"]))
    boxes = g["rgb_boxes_crop"]
    crops = crop_rgbd(rgb[None], torch.from_numpy(boxes))
    assert crops.shape == (len(boxes), 3, 240, 320)
    assert np.abs(crops.numpy() - g["rgb_rgb_crop"]).max() <= roi_align_tol(rgb.numpy(), boxes)


def test_depth_crops_and_validity_rule(golden, lmo_dir):
    g = golden("crops")
    rgb, depth = lmo_image(lmo_dir, int(g["rgbd_image_id"]))
    n_pixels = depth.numel()
    # A fraction of pixel counts: exact up to the float32 division (one rounding) of the official code.
    assert float((depth > 0).float().mean()) == pytest.approx(float(g["rgbd_depth_image_m_nonzero_frac"]),
                                                              abs=1 / n_pixels)
    rgbd = torch.cat((rgb, depth[None]), 0)[None]
    boxes = g["rgbd_boxes_crop"]
    crops = crop_rgbd(rgbd, torch.from_numpy(boxes))
    # The RGB channels of the RGB-D crop: against the RGB-D record's own crop where the golden set has one;
    # else against the RGB record's crop only where that record crops the same image with the same boxes.
    # In every case the depth channel must leave them as the RGB-only crop has them.
    assert np.array_equal(crops[:, :3].numpy(), crop_rgbd(rgb[None], torch.from_numpy(boxes)).numpy())
    same_as_rgb_record = (int(g["rgb_image_id"]) == int(g["rgbd_image_id"])
                          and np.array_equal(g["rgb_boxes_crop"], boxes))
    reference = g.get("rgbd_rgb_crop", g["rgb_rgb_crop"] if same_as_rgb_record else None)
    if reference is not None:
        assert np.abs(crops[:, :3].numpy() - reference).max() <= roi_align_tol(rgb.numpy(), boxes)
    valid = roi_align((depth > 0).float()[None, None], torch.from_numpy(boxes))[:, 0].numpy()
    valid_tol = roi_align_tol((depth > 0).float().numpy(), boxes)
    assert np.abs(valid - g["rgbd_depth_valid_roi"]).max() <= valid_tol
    # Depth is compared where both codes take the same side of the validity threshold; a pixel whose
    # validity lies within the bound of it may fall either way.
    decided = np.abs(g["rgbd_depth_valid_roi"] - DEPTH_VALID_MIN) > valid_tol
    depth_tol = roi_align_tol(depth.numpy(), boxes)
    assert (np.abs(crops[:, 3].numpy() - g["rgbd_depth_crop"])[decided] <= depth_tol).all()
    # Pixels with interpolated validity < 0.99 carry no depth.
    assert (crops[:, 3].numpy()[valid < DEPTH_VALID_MIN] == 0).all()


def test_roi_align_per_image_indices():
    """Boxes crop the image their index names; an all-outside box gives zeros."""
    images = torch.stack((torch.zeros(3, 48, 64), torch.ones(3, 48, 64)))
    boxes = torch.tensor([[5.0, 5.0, 30.0, 25.0], [5.0, 5.0, 30.0, 25.0], [100.0, 100.0, 130.0, 120.0]])
    crops = roi_align(images, boxes, (12, 16), image_ids=torch.tensor([1, 0, 1]))
    assert torch.allclose(crops[0], torch.ones_like(crops[0]))
    assert torch.allclose(crops[1], torch.zeros_like(crops[1]))
    assert torch.allclose(crops[2], torch.zeros_like(crops[2]))


def test_multi_object_crop_boxes(golden, lmo_dir):
    """With all the image's objects in the database the padded 2000-point samples change the boxes."""
    g = golden("crops")
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[f"obj_{i:06d}" for i in g["mo_db_obj_ids"]])
    labels = [f"obj_{i:06d}" for i in g["mo_obj_ids"]]
    points = db.sample_points(labels, 2000)
    assert np.array_equal(points.numpy(), g["mo_points_2000"])
    K_image = g["rgb_K"] if int(g["mo_image_id"]) == int(g["rgb_image_id"]) else None
    assert K_image is not None, "the multi-object block is of another image than the rgb block (no K recorded)"
    K = torch.from_numpy(K_image)[None].repeat(len(labels), 1, 1)
    geo = crop_geometry(K, torch.from_numpy(g["mo_TCO_input"]), points, IMAGE_HW)
    uv_tol = projection_tol(g["mo_points_2000"], g["mo_TCO_input"], K_image)
    box_tol = crop_box_tol(uv_tol, g["mo_boxes_crop"].astype(np.float64))
    assert (np.abs(geo.boxes_rend.numpy() - g["mo_boxes_rend"]) <= uv_tol[:, None]).all()
    assert (np.abs(geo.boxes_crop.numpy() - g["mo_boxes_crop"]) <= box_tol[:, None]).all()
    assert (np.abs(geo.K_crop.numpy() - g["mo_K_crop"]) <= K_crop_tol(K_image, g["mo_boxes_crop"], box_tol)).all()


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


def test_image_geometry_problems():
    """Frames that cannot hold objects: a tiny image, a K of another image size."""
    from megapose_core.geometry.camera import MIN_IMAGE_SIDE, image_geometry_problem
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    assert image_geometry_problem(K, (480, 640)) is None
    assert "smaller than the smallest useful crop" in image_geometry_problem(K, (2, 2))
    assert "smaller" in image_geometry_problem(K, (MIN_IMAGE_SIDE - 1, 640))
    assert "principal point" in image_geometry_problem(K, (240, 320))
    assert image_geometry_problem(np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]), (240, 320)) is None
