"""SO(3) grids, auto-depth initial poses and the refiner multiview poses against the official outputs."""
import numpy as np
import pytest
import torch

from megapose_core.geometry.crops import crop_geometry
from megapose_core.hypotheses import load_so3_grid, poses_from_boxes_autodepth
from megapose_core.meshes import MeshDatabase
from megapose_core.views import front_3views_camera_poses, make_multiview_poses, multiview_crop_intrinsics


@pytest.mark.parametrize("n", [72, 576, 4608])
def test_so3_grids_match_official(golden, n):
    ref = golden("init")["SO3_grid_576"] if n == 576 else golden("so3_grids_raw")[f"SO3_grid_{n}"]
    grid = load_so3_grid(n).numpy()
    assert grid.shape == (n, 3, 3)
    assert np.abs(grid - ref).max() < 1e-5
    assert np.allclose(np.linalg.det(grid.astype(np.float64)), 1.0, atol=1e-5)


def test_so3_grid_aliases_and_errors():
    assert torch.equal(load_so3_grid(512), load_so3_grid(576))
    with pytest.raises(ValueError, match="no SO\\(3\\) grid"):
        load_so3_grid(100)


def test_autodepth_init_matches_official(golden):
    g = golden("init")
    B = len(g["boxes_batch"])
    TCO = poses_from_boxes_autodepth(torch.from_numpy(g["boxes_batch"]),
                                     torch.from_numpy(g["mesh_points"])[None].expand(B, -1, -1),
                                     torch.from_numpy(g["K"])[None].expand(B, 3, 3), torch.from_numpy(g["R_batch"]))
    ref = g["TCO_init"]
    assert np.max(np.abs(TCO.numpy() - ref) / (np.abs(ref) + 1e-6)) < 1e-5
    # The rows are box-major over the first 16 grid rotations.
    assert np.abs(g["R_batch"][:16] - g["SO3_grid_576"][g["rot_ids"]]).max() == 0


def test_autodepth_rejects_bad_boxes(golden):
    g = golden("init")
    pts = torch.from_numpy(g["mesh_points"])[None]
    K = torch.from_numpy(g["K"])[None]
    with pytest.raises(ValueError, match="degenerate"):
        poses_from_boxes_autodepth(torch.tensor([[10.0, 10.0, 5.0, 30.0]]), pts, K, torch.eye(3)[None])
    with pytest.raises(ValueError, match="singular"):
        poses_from_boxes_autodepth(torch.tensor([[10.0, 10.0, 50.0, 30.0]]), pts, torch.zeros(1, 3, 3), torch.eye(3)[None])


def test_multiview_poses_match_official(golden):
    g = golden("views")
    TCO, tCR = torch.from_numpy(g["TCO_input"]), torch.from_numpy(g["tCR"])
    assert np.abs(front_3views_camera_poses(tCR).numpy() - g["TC0_CV"]).max() < 1e-6
    TCV_O = make_multiview_poses(TCO, tCR)
    assert np.abs(TCV_O.numpy() - g["TCV_O"]).max() < 1e-5
    # View 0 is the input pose; views 2/3 are sqrt(2) r from the anchor and rotate its direction by 45°.
    assert np.allclose(TCV_O[:, 0].numpy(), g["TCO_input"], atol=1e-6)
    r = tCR.double().norm(dim=-1)
    centres = front_3views_camera_poses(tCR)[:, 2:, :3, 3]
    assert torch.allclose((centres - tCR.double()[:, None]).norm(dim=-1), r[:, None] * 2 ** 0.5, rtol=1e-6)


def test_multiview_nonfinite_pose_propagates(golden):
    g = golden("views")
    T = torch.from_numpy(g["nan_case_TCO_input"])
    assert np.allclose(make_multiview_poses(T, T[:, :3, 3]).numpy(), g["nan_case_TCV_O"], atol=1e-6, equal_nan=True)


def test_multiview_crop_intrinsics_match_official(golden, lmo_dir):
    g = golden("views")
    label = f"obj_{int(g['kv_obj_id']):06d}"
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
    B = len(g["TCO_input"])
    p200 = db.sample_points([label] * B, 200)
    assert np.array_equal(p200[0].numpy(), g["points_200"])
    K = torch.from_numpy(g["K"])[None].repeat(B, 1, 1)
    TCO = torch.from_numpy(g["TCO_input"])
    geo = crop_geometry(K, TCO, db.sample_points([label] * B, 2000), (480, 640))
    assert np.max(np.abs(geo.K_crop.numpy() - g["K_crop_view0_2000pts"]) / (np.abs(g["K_crop_view0_2000pts"]) + 1e-3)) < 1e-5
    KV = multiview_crop_intrinsics(K, torch.from_numpy(g["TCV_O"]), p200, geo.K_crop, (480, 640))
    assert np.max(np.abs(KV.numpy() - g["KV_crop"]) / (np.abs(g["KV_crop"]) + 1e-3)) < 1e-5
