"""SO(3) grids, auto-depth initial poses and the refiner multiview poses against the official outputs."""
import numpy as np
import pytest
import torch

from float32_bounds import (K_crop_tol, autodepth_tol, crop_box_tol, gamma, multiview_poses_tol, projection_tol,
                            view_cameras_tol)
from megapose_core.geometry.crops import crop_geometry
from megapose_core.hypotheses import load_so3_grid, poses_from_boxes_autodepth
from megapose_core.meshes import MeshDatabase
from megapose_core.views import front_3views_camera_poses, make_multiview_poses, multiview_crop_intrinsics


@pytest.mark.parametrize("n", [72, 576, 4608])
def test_so3_grids_match_official(golden, n):
    ref = golden("init")["SO3_grid_576"] if n == 576 else golden("so3_grids_raw")[f"SO3_grid_{n}"]
    grid = load_so3_grid(n).numpy()
    assert grid.shape == (n, 3, 3)
    # Entries are a product, a sum and a scaling of the quaternion (γ_4 at magnitude Σ q_i² ≈ 1, in each
    # code). The quaternions are not re-normalised, and the two codes write the diagonal with formulas
    # that agree for unit quaternions only (1 − 2(y² + z²) against w² + x² − y² − z²): they differ by
    # 1 − |q|² as well.
    q = golden("so3_grids_raw")[f"data_{n}_xyzw"].astype(np.float64)
    norm2 = (q ** 2).sum(1)
    tol = gamma(4) + np.abs(1 - norm2)[:, None, None]
    assert (np.abs(grid - ref) <= tol).all()
    # det is 1 up to the same departures: a 6-term sum of triple products of entries, each within tol of
    # a rotation's.
    assert (np.abs(np.linalg.det(grid.astype(np.float64)) - 1) <= 18 * tol[:, 0, 0]).all()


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
    assert np.array_equal(TCO[:, :3, :3].numpy(), ref[:, :3, :3])   # the grid rotations, copied
    tol = autodepth_tol(g["boxes_batch"], g["mesh_points"], g["K"], g["R_batch"])
    assert (np.abs(TCO[:, :3, 3].numpy() - ref[:, :3, 3]) <= tol).all()
    # The rows are box-major over the first 16 grid rotations.
    n_rot = len(g["rot_ids"])
    assert np.abs(g["R_batch"][:n_rot] - g["SO3_grid_576"][g["rot_ids"]]).max() == 0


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
    TC0_CV = front_3views_camera_poses(tCR).numpy()
    assert (np.abs(TC0_CV - g["TC0_CV"]) <= view_cameras_tol(g["TC0_CV"])).all()
    TCV_O = make_multiview_poses(TCO, tCR)
    assert (np.abs(TCV_O.numpy() - g["TCV_O"]) <= multiview_poses_tol(g["TC0_CV"], g["TCO_input"])).all()
    # View 0 is the input pose; views 2/3 are sqrt(2) r from the anchor and rotate its direction by 45°.
    assert np.array_equal(TCV_O[:, 0].numpy(), g["TCO_input"])
    r = tCR.double().norm(dim=-1)
    centres = front_3views_camera_poses(tCR)[:, 2:, :3, 3]
    assert torch.allclose((centres - tCR.double()[:, None]).norm(dim=-1), r[:, None] * 2 ** 0.5, rtol=1e-12)


def test_multiview_nonfinite_pose_propagates(golden):
    g = golden("views")
    T = torch.from_numpy(g["nan_case_TCO_input"])
    ours = make_multiview_poses(T, T[:, :3, 3]).numpy()
    ref = g["nan_case_TCV_O"]
    assert np.array_equal(np.isnan(ours), np.isnan(ref))
    finite = np.isfinite(ref)
    TC0_CV = front_3views_camera_poses(T[:, :3, 3]).numpy()
    TC0_CV = np.where(np.isfinite(TC0_CV), TC0_CV, 0)
    tol = multiview_poses_tol(TC0_CV, np.where(np.isfinite(g["nan_case_TCO_input"]), g["nan_case_TCO_input"], 0))
    assert (np.abs(ours - ref)[finite] <= tol[finite]).all()


def _crop_tolerances(K, TCO, points, boxes_crop):
    """(uv, crop box, K_crop) float32 bounds of crops of poses TCO [B, 4, 4] from points [B, N, 3]."""
    uv = projection_tol(points, TCO, K)
    box = crop_box_tol(uv, boxes_crop)
    return uv, box, K_crop_tol(K, boxes_crop, box)


def test_multiview_crop_intrinsics_match_official(golden, lmo_dir):
    g = golden("views")
    label = f"obj_{int(g['kv_obj_id']):06d}"
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
    B, V = g["TCV_O"].shape[:2]
    p200 = db.sample_points([label] * B, 200)
    assert np.array_equal(p200[0].numpy(), g["points_200"])
    K = torch.from_numpy(g["K"])[None].repeat(B, 1, 1)
    TCO = torch.from_numpy(g["TCO_input"])
    p2000 = db.sample_points([label] * B, 2000)
    geo = crop_geometry(K, TCO, p2000, (480, 640))
    # The bounds scale with the crop boxes' magnitudes, ours standing in for the official ones.
    *_, k0_tol = _crop_tolerances(g["K"], g["TCO_input"], p2000.numpy(), geo.boxes_crop.double().numpy())
    assert (np.abs(geo.K_crop.numpy() - g["K_crop_view0_2000pts"]) <= k0_tol).all()
    KV = multiview_crop_intrinsics(K, torch.from_numpy(g["TCV_O"]), p200, geo.K_crop, (480, 640))
    flat = torch.from_numpy(g["TCV_O"]).reshape(B * V, 4, 4)
    views = crop_geometry(K.repeat_interleave(V, 0), flat, p200.repeat_interleave(V, 0), (480, 640),
                          tCR=flat[:, :3, 3])
    *_, kv_tol = _crop_tolerances(g["K"], flat.numpy(), g["points_200"], views.boxes_crop.double().numpy())
    kv_tol = kv_tol.reshape(B, V, 3, 3)
    kv_tol[:, 0] = k0_tol
    assert (np.abs(KV.numpy() - g["KV_crop"]) <= kv_tol).all()
