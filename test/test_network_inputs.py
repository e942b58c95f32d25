"""One full official refiner iteration (RGB-D refiner layout) up to the network input and the pose update.

Crops, poses and intrinsics are compared with the golden arrays numerically, within float32 bounds
computed from the golden inputs (``float32_bounds``); the renders (GL-driver dependent) by convention and
statistics: silhouettes, colours, normals encoding and normalised depth. Every input (image, object,
poses) comes from the golden file.
"""
import json

import cv2
import numpy as np
import pytest
import torch

from float32_bounds import (K_crop_tol, crop_box_tol, gamma, multiview_poses_tol, pose_update_tol, projection_tol,
                            roi_align_tol, rotation_tol)
from megapose_core.geometry.crops import DEPTH_VALID_MIN, crop_geometry, roi_align
from megapose_core.geometry.transforms import apply_refiner_output
from megapose_core.inference.network_inputs import (COARSE_LAYOUT, REFINER_RGB_LAYOUT, REFINER_RGBD_LAYOUT,
                                                    build_network_inputs, normalize_depth)
from megapose_core.meshes import MeshDatabase
from megapose_core.rendering import Renderer
from megapose_core.views import front_3views_camera_poses


@pytest.fixture(scope="module")
def setup(golden, lmo_dir):
    g = golden("refiner_iteration")
    label = f"obj_{int(g['obj_id']):06d}"
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
    scene = lmo_dir / "test" / "000002"   # the golden README: LM-O scene 000002
    image_id = int(g["image_id"])
    rgb = cv2.imread(str(scene / "rgb" / f"{image_id:06d}.png"))[:, :, ::-1].copy()
    depth_scale = json.loads((scene / "scene_camera.json").read_text())[str(image_id)].get("depth_scale", 1.0)
    depth = (cv2.imread(str(scene / "depth" / f"{image_id:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
             * depth_scale / 1000)
    image = torch.cat((torch.from_numpy(rgb).permute(2, 0, 1).float() / 255, torch.from_numpy(depth)[None]))[None]
    renderer = Renderer(db)
    K = torch.from_numpy(g["K"])[None].repeat(2, 1, 1)
    inputs = build_network_inputs(image, K, torch.from_numpy(g["TCO_raw"]), [label] * 2, db, renderer,
                                  REFINER_RGBD_LAYOUT)
    return g, db, renderer, image, K, label, inputs


def iteration_tolerances(g, db, label):
    """Float32 bounds of the iteration's geometry, from the golden inputs (``float32_bounds``)."""
    B = len(g["TCO_input"])
    p2000 = db.sample_points([label] * B, 2000).numpy()
    p200 = db.sample_points([label] * B, 200).numpy()
    uv = projection_tol(p2000, g["TCO_input"], g["K"])
    box = crop_box_tol(uv, g["boxes_crop"].astype(np.float64))
    k0 = K_crop_tol(g["K"], g["boxes_crop"].astype(np.float64), box)
    TC0_CV = front_3views_camera_poses(torch.from_numpy(g["tCR"])).numpy()
    views_tol = multiview_poses_tol(TC0_CV, g["TCO_input"])
    V = views_tol.shape[1]
    flat = torch.from_numpy(g["TCV_O_input"]).reshape(B * V, 4, 4)
    K = torch.from_numpy(g["K"])[None].repeat(B * V, 1, 1)
    views = crop_geometry(K, flat, torch.from_numpy(p200).repeat_interleave(V, 0), (480, 640), tCR=flat[:, :3, 3])
    uv_v = projection_tol(np.repeat(p200, V, 0), flat.numpy(), g["K"], pose_tol=views_tol.reshape(B * V, 4, 4))
    box_v = crop_box_tol(uv_v, views.boxes_crop.double().numpy())
    kv = K_crop_tol(g["K"], views.boxes_crop.double().numpy(), box_v).reshape(B, V, 3, 3)
    kv[:, 0] = k0
    return {"uv": uv, "box": box, "K_crop": k0, "TCV_O": views_tol, "KV_crop": kv}


def test_geometry_of_the_iteration(setup):
    g, db, _, _, _, label, inputs = setup
    tol = iteration_tolerances(g, db, label)
    assert np.abs(inputs.TCO.numpy() - g["TCO_input"]).max() <= rotation_tol()
    assert np.array_equal(inputs.tCR.numpy(), g["tCR"])               # the anchor is the pose's translation
    assert (np.abs(inputs.TCV_O.numpy() - g["TCV_O_input"]) <= tol["TCV_O"]).all()
    assert (np.abs(inputs.K_crop.numpy() - g["K_crop"]) <= tol["K_crop"]).all()
    assert (np.abs(inputs.KV_crop.numpy() - g["KV_crop"]) <= tol["KV_crop"]).all()
    assert (np.abs(inputs.boxes_rend.numpy() - g["boxes_rend"]) <= tol["uv"][:, None]).all()
    assert (np.abs(inputs.boxes_crop.numpy() - g["boxes_crop"]) <= tol["box"][:, None]).all()


def test_observation_crop_with_normalised_depth(setup):
    g, db, _, image, _, label, inputs = setup
    tol = iteration_tolerances(g, db, label)
    assert inputs.images_crop.shape == g["images_crop"].shape
    rgb, depth = image[0, :3].numpy(), image[0, 3].numpy()
    ours, ref = inputs.images_crop.numpy(), g["images_crop"]
    assert np.abs(ours[:, :3] - ref[:, :3]).max() <= roi_align_tol(rgb, g["boxes_crop"], tol["box"])
    # Depth, normalised as clamp(d / tCR_z, 0, 2) − 1: compared where both codes take the same side of the
    # validity threshold (a pixel whose interpolated validity lies within the bound of it may fall either way).
    boxes = torch.from_numpy(g["boxes_crop"])
    valid = roi_align(torch.from_numpy((depth > 0).astype(np.float32))[None, None], boxes)[:, 0].numpy()
    decided = np.abs(valid - DEPTH_VALID_MIN) > roi_align_tol((depth > 0).astype(np.float32), g["boxes_crop"],
                                                               tol["box"])
    depth_tol = roi_align_tol(depth, g["boxes_crop"], tol["box"]) / g["tCR"][:, 2] + gamma(2) * 2
    diff = np.abs(ours[:, 3] - ref[:, 3])
    assert (diff[decided] <= np.broadcast_to(depth_tol[:, None, None], diff.shape)[decided]).all()
    # Missing depth maps to -1 with tCR_scale_clamp_center.
    assert (ours[:, 3][(ref[:, 3] == -1) & decided] == -1).all()


def test_renders_by_convention_and_statistics(setup):
    g, *_, inputs = setup
    ours, ref = inputs.renders.numpy(), g["renders"]
    assert ours.shape == ref.shape == (2, 28, 240, 320)
    for v in range(4):
        mask_ours, mask_ref = ours[:, 7 * v + 6] > -1, ref[:, 7 * v + 6] > -1
        iou = (mask_ours & mask_ref).sum() / (mask_ours | mask_ref).sum()
        assert iou > 0.97, f"view {v}: silhouette IoU {iou:.3f}"
        both = mask_ours & mask_ref
        rgb_err = np.abs(ours[:, 7 * v:7 * v + 3] - ref[:, 7 * v:7 * v + 3]).transpose(1, 0, 2, 3)[:, both] * 255
        normal_err = np.abs(ours[:, 7 * v + 3:7 * v + 6] - ref[:, 7 * v + 3:7 * v + 6]).transpose(1, 0, 2, 3)[:, both] * 255
        depth_err = np.abs(ours[:, 7 * v + 6] - ref[:, 7 * v + 6])[both]
        assert np.median(rgb_err) <= 1.0, f"view {v}: RGB differs"
        assert np.median(normal_err) <= 2.0 and np.percentile(normal_err, 75) <= 6.0, f"view {v}: normals differ"
        assert np.median(depth_err) < 2e-3, f"view {v}: normalised depth differs"
        # Background: black RGB, black normals, depth -1.
        off = ~mask_ours & ~mask_ref
        assert (ours[:, 7 * v:7 * v + 6].transpose(1, 0, 2, 3)[:, off] == 0).all()


def test_network_input_layout_and_pose_update(setup):
    g, db, _, _, _, label, inputs = setup
    assert inputs.x.shape == (2, 32, 240, 320)
    assert torch.equal(inputs.x[:, :4], inputs.images_crop) and torch.equal(inputs.x[:, 4:], inputs.renders)
    B = len(g["TCO_input"])
    net_out = torch.from_numpy(g["net_out"]).repeat(B, 1)
    TCO_out = apply_refiner_output(inputs.TCO, inputs.K_crop, net_out, inputs.tCR)
    tol = pose_update_tol(g["TCO_input"], g["K_crop"], net_out.numpy(), g["tCR"])
    # Our K_crop differs from the official one within its bound: x' = (vx / fx + x / z)·z' moves by
    # |vx|·Δfx / fx²·|z'|.
    k_tol = iteration_tolerances(g, db, label)["K_crop"]
    z_new = np.abs(net_out[:, 8].numpy() * g["tCR"][:, 2])
    for axis in (0, 1):
        tol[:, axis, 3] += (np.abs(net_out[:, 6 + axis].numpy()) * k_tol[:, axis, axis]
                            / g["K_crop"][:, axis, axis] ** 2 * z_new)
    assert (np.abs(TCO_out.numpy() - g["TCO_output"]) <= tol).all()


def assert_same_render(a, b):
    """Equal but on a handful of pixels (the view's place in the GL atlas changes the rasteriser's
    rounding on a few silhouette-edge and normals-seam pixels)."""
    diff = (a - b).abs()
    assert (diff > 1 / 255 + 1e-6).float().mean() < 1e-4 and (diff > 0).float().mean() < 1e-3


def test_coarse_and_rgb_refiner_layouts(setup):
    """Coarse (9 channels) renders view 0 of the refiner; the RGB refiner drops the depth channels."""
    g, db, renderer, image, K, label, inputs = setup
    assert bool(g["coarse_equals_refiner_view0"])
    coarse = build_network_inputs(image, K, torch.from_numpy(g["TCO_raw"]), [label] * 2, db, renderer, COARSE_LAYOUT)
    assert coarse.x.shape == (2, 9, 240, 320) and COARSE_LAYOUT.n_channels == 9
    assert torch.allclose(coarse.x[:, :3], inputs.images_crop[:, :3])
    assert_same_render(coarse.renders, inputs.renders[:, :6])
    rgb = build_network_inputs(image[:, :3], K, torch.from_numpy(g["TCO_raw"]), [label] * 2, db, renderer,
                               REFINER_RGB_LAYOUT)
    assert rgb.x.shape == (2, 27, 240, 320) and REFINER_RGB_LAYOUT.n_channels == 27
    keep = [c for v in range(4) for c in range(7 * v, 7 * v + 6)]
    assert_same_render(rgb.renders, inputs.renders[:, keep])
    with pytest.raises(ValueError, match="needs depth"):
        build_network_inputs(image[:, :3], K, torch.from_numpy(g["TCO_raw"]), [label] * 2, db, renderer,
                             REFINER_RGBD_LAYOUT)


def test_depth_normalizations():
    d = torch.tensor([[[[0.0, 0.5, 1.0, 3.0]]]])
    z = torch.tensor([1.0])
    assert torch.equal(normalize_depth(d, z, "tCR_scale"), d)
    assert torch.equal(normalize_depth(d, z, "tCR_scale_clamp_center"), torch.tensor([[[[-1.0, -0.5, 0.0, 1.0]]]]))
    assert torch.equal(normalize_depth(d, z, "tCR_center_clamp"), torch.tensor([[[[-1.0, -0.5, 0.0, 2.0]]]]))
    with pytest.raises(ValueError, match="unknown depth normalization"):
        normalize_depth(d, z, "bogus")


@pytest.mark.parametrize("dtype,channels_last", [(torch.float32, False), (torch.bfloat16, True)])
def test_direct_render_writes_equal_the_copied_parts(setup, dtype, channels_last):
    """One object (renders written straight into x) equals the first object of a batch of two refiner inputs
    (copied parts), in float32 NCHW and in the CPU fast format (bfloat16 NHWC), which only rounds.

    Only the first object: llvmpipe rasterises a view a little differently (a few edge pixels by a few
    levels) at another height of the render atlas, and the second object's views sit lower in it."""
    g, db, renderer, image, K, label, inputs = setup
    TCO = torch.from_numpy(g["TCO_raw"])
    for layout, obs in ((REFINER_RGB_LAYOUT, image[:, :3]), (COARSE_LAYOUT, image[:, :3]),
                        (REFINER_RGBD_LAYOUT, image)):
        batch = build_network_inputs(obs, K, TCO, [label] * 2, db, renderer, layout)        # float32, copied
        for b in range(1):
            one = build_network_inputs(obs, K[b:b + 1], TCO[b:b + 1], [label], db, renderer, layout,
                                       x_dtype=dtype, channels_last=channels_last)
            assert one.x.dtype == dtype and one.x.is_contiguous(
                memory_format=torch.channels_last if channels_last else torch.contiguous_format)
            n_obs = 3 + layout.input_depth
            # Renders: exactly the copied ones (after the same rounding). The crop may differ by float32
            # summation order (roi_align's row band depends on the boxes of a batch): 1 bf16 step at most.
            assert torch.equal(one.x[:, n_obs:].float(), batch.x[b:b + 1, n_obs:].to(dtype).float()), layout
            tol = 1e-6 if dtype == torch.float32 else 8e-3
            assert torch.allclose(one.x[:, :n_obs].float(), batch.x[b:b + 1, :n_obs], rtol=tol, atol=1e-6), layout
