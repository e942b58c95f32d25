"""ICP depth refinement on the real LM-O depth of image 3: a perturbed GT pose is pulled back."""
import json

import cv2
import numpy as np
import pytest
import torch

from megapose_core.inference.icp import MIN_POINTS, refine_pose_icp, refine_poses_icp
from megapose_core.meshes import MeshDatabase
from megapose_core.rendering import Renderer


@pytest.fixture(scope="module")
def scene(lmo_dir):
    depth = cv2.imread(str(lmo_dir / "test/000002/depth/000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    K = np.array(json.loads((lmo_dir / "test/000002/scene_camera.json").read_text())["3"]["cam_K"]).reshape(3, 3)
    gt = json.loads((lmo_dir / "test/000002/scene_gt.json").read_text())["3"]
    g = next(x for x in gt if x["obj_id"] == 5)   # obj 5 (watering can) is well visible in image 3
    T = np.eye(4)
    T[:3, :3] = np.array(g["cam_R_m2c"]).reshape(3, 3)
    T[:3, 3] = np.array(g["cam_t_m2c"]) / 1000
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=["obj_000005"])
    return depth, K, T, Renderer(db)


def test_icp_pulls_a_shifted_pose_back(scene):
    depth, K, T_gt, renderer = scene
    T0 = T_gt.copy()
    T0[:3, 3] += [0.008, -0.006, 0.012]
    out = refine_poses_icp(torch.tensor(T0[None], dtype=torch.float32), ["obj_000005"], depth, K, renderer)[0]
    assert out.accepted, out.reason
    before = np.linalg.norm(T0[:3, 3] - T_gt[:3, 3])
    after = np.linalg.norm(out.TCO[:3, 3] - T_gt[:3, 3])
    # The real Kinect depth itself is ~4-5 mm off the GT pose (median), so "back" means within ~8 mm.
    assert after < 0.5 * before and after < 0.008, (before, after)
    assert 0 <= out.residual <= 0.05 and min(out.n_points) >= MIN_POINTS


def test_icp_rejects_when_too_few_points(scene):
    depth, K, T_gt, renderer = scene
    far = T_gt.copy()
    far[:3, 3] = [2.0, 2.0, 3.0]           # object outside the image: nothing to match
    out = refine_poses_icp(torch.tensor(far[None], dtype=torch.float32), ["obj_000005"], depth, K, renderer)[0]
    assert not out.accepted and "too few points" in out.reason
    assert np.allclose(out.TCO, far, atol=1e-6)
    empty = refine_pose_icp(T_gt, np.zeros_like(depth), depth, K)
    assert not empty.accepted
