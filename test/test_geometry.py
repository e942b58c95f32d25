"""Rotations, transforms and the pose update against the official MegaPose outputs (golden arrays)."""
import math

import numpy as np
import pytest
import torch

from float32_bounds import pose_update_tol, rotation_tol
from megapose_core.geometry.rotations import (ortho6d_to_rotmat, quat_to_rotmat, rotation_angle,
                                              rotmat_to_ortho6d, rotmat_to_quat, rotvec_to_rotmat)
from megapose_core.geometry.transforms import (apply_refiner_output, invert_T, make_T, normalize_T, normalize_T_numpy,
                                               pose_update_with_reference_point, transform_points, twist_to_T)


def test_ortho6d_matches_official(golden):
    g = golden("rotations")
    R32 = ortho6d_to_rotmat(torch.from_numpy(g["ortho6d_in"])).numpy()
    R64 = ortho6d_to_rotmat(torch.from_numpy(g["ortho6d_in"]).double()).numpy()
    assert np.abs(R32 - g["R_out"]).max() <= rotation_tol()
    assert np.abs(R64 - g["R_out_f64"]).max() < 1e-12
    # Columns are orthonormal and right-handed.
    assert np.allclose(R64 @ R64.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R64), 1.0)


def test_normalize_T_matches_official(golden):
    g = golden("rotations")
    T = normalize_T(torch.from_numpy(g["T_in"])).numpy()
    assert np.abs(T[..., :3, :3] - g["T_normalized"][..., :3, :3]).max() <= rotation_tol()
    assert np.array_equal(T[..., :3, 3], g["T_normalized"][..., :3, 3])   # the translation is copied
    assert np.abs(normalize_T(torch.from_numpy(g["T_in"]).double()).numpy() - g["T_normalized_f64"]).max() < 1e-12
    # The numpy version (the tracking step's): the same official float64 result.
    T64 = normalize_T_numpy(g["T_in"].astype(np.float64))
    assert np.abs(T64 - g["T_normalized_f64"]).max() < 1e-12 and T64.dtype == np.float64


def test_pose_update_matches_official(golden):
    g = golden("pose_update")
    TCO_in = normalize_T(torch.from_numpy(g["TCO_raw"]))
    assert np.abs(TCO_in.numpy() - g["TCO_in"]).max() <= rotation_tol()
    net_out = torch.from_numpy(g["net_out"])
    dR = ortho6d_to_rotmat(net_out[:, :6])
    assert np.abs(dR.numpy() - g["dR"]).max() <= rotation_tol()
    out = apply_refiner_output(TCO_in, torch.from_numpy(g["K_crop"]), net_out, torch.from_numpy(g["tCR"]))
    tol = pose_update_tol(g["TCO_in"], g["K_crop"], g["net_out"], g["tCR"])
    assert (np.abs(out.numpy() - g["TCO_out"]) <= tol).all()
    # An identity output (the script's row 0) leaves the pose as it was, up to the same bound.
    identity = np.flatnonzero(np.all(g["net_out"] == [1, 0, 0, 0, 1, 0, 0, 0, 1], axis=1))
    assert (np.abs(out[identity].numpy() - g["TCO_in"][identity]) <= tol[identity]).all()


def test_pose_update_semantics():
    """vz multiplies depth, vx/vy move the anchor by pixels / focal length, rotation first."""
    TCO = make_T(torch.eye(3)[None], torch.tensor([[0.1, -0.05, 0.8]]))
    K = torch.tensor([[[500.0, 0, 160], [0, 400.0, 120], [0, 0, 1]]])
    identity6d = torch.tensor([[1.0, 0, 0, 0, 1, 0]])
    out = pose_update_with_reference_point(TCO, K, torch.tensor([[10.0, -4.0, 1.5]]), ortho6d_to_rotmat(identity6d),
                                           TCO[:, :3, 3])
    z = 0.8 * 1.5
    assert out[0, 2, 3].item() == pytest.approx(z)
    assert out[0, 0, 3].item() == pytest.approx((10.0 / 500 + 0.1 / 0.8) * z)
    assert out[0, 1, 3].item() == pytest.approx((-4.0 / 400 - 0.05 / 0.8) * z)


def test_quaternion_round_trip_and_edge_cases():
    torch.manual_seed(0)
    q = torch.randn(500, 4, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = q * torch.sign(q[:, 3:4])
    R = quat_to_rotmat(q)
    assert torch.allclose(rotmat_to_quat(R), q, atol=1e-10)
    # 180 degree rotations and the identity.
    for axis in torch.eye(3, dtype=torch.float64):
        R180 = rotvec_to_rotmat(axis * math.pi)
        assert torch.allclose(quat_to_rotmat(rotmat_to_quat(R180)), R180, atol=1e-10)
    assert torch.allclose(rotmat_to_quat(torch.eye(3, dtype=torch.float64)), torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    # Against scipy, an independent reference.
    from scipy.spatial.transform import Rotation
    assert np.allclose(R.numpy(), Rotation.from_quat(q.numpy()).as_matrix(), atol=1e-12)
    rv = torch.randn(50, 3, dtype=torch.float64)
    assert np.allclose(rotvec_to_rotmat(rv).numpy(), Rotation.from_rotvec(rv.numpy()).as_matrix(), atol=1e-12)


def test_rotation_helpers():
    R = rotvec_to_rotmat(torch.tensor([[0.0, 0.0, 0.3]], dtype=torch.float64))
    assert rotation_angle(torch.eye(3, dtype=torch.float64)[None], R).item() == pytest.approx(0.3)
    assert torch.allclose(ortho6d_to_rotmat(rotmat_to_ortho6d(R)), R)
    T = make_T(R, torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64))
    assert torch.allclose(invert_T(T) @ T, torch.eye(4, dtype=torch.float64))
    pts = torch.randn(1, 10, 3, dtype=torch.float64)
    back = transform_points(invert_T(T), transform_points(T, pts))
    assert torch.allclose(back, pts)


def test_twist_to_T_is_the_rotation_vector_exponential():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(0)
    x = np.concatenate((rng.normal(size=(20, 3)) * 0.5, rng.normal(size=(20, 3))), 1)
    x[0, :3] = 0                                                        # identity rotation
    x[1, :3] = [1e-9, 0, 0]                                             # tiny angle
    x[2, :3] = [np.pi - 1e-6, 0, 0]                                     # close to 180°
    T = twist_to_T(x)
    assert np.allclose(T[:, :3, :3], Rotation.from_rotvec(x[:, :3]).as_matrix(), atol=1e-12)
    assert np.allclose(T[:, :3, 3], x[:, 3:]) and np.allclose(T[:, 3], [0, 0, 0, 1])
