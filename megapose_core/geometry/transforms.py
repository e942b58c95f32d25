"""Rigid transforms as [..., 4, 4] matrices (torch; :func:`twist_to_T` numpy) and the MegaPose pose update."""
from __future__ import annotations

import numpy as np
import torch

from .rotations import ortho6d_to_rotmat


def normalize_T(T: torch.Tensor) -> torch.Tensor:
    """Re-orthonormalise the rotation block of a (near-)rigid transform, as the official ``normalize_T``.

    The rotation is rebuilt from its first two columns with the 6D Gram–Schmidt of
    :func:`ortho6d_to_rotmat`; the translation is kept and the bottom row becomes (0, 0, 0, 1).

    Args:
        T: [..., 4, 4].

    Returns:
        [..., 4, 4] rigid transforms (new tensor).
    """
    assert T.shape[-2:] == (4, 4), f"expected [..., 4, 4], got {tuple(T.shape)}"
    R = ortho6d_to_rotmat(torch.cat((T[..., :3, 0], T[..., :3, 1]), dim=-1))
    return make_T(R, T[..., :3, 3])


def normalize_T_numpy(T: np.ndarray) -> np.ndarray:
    """:func:`normalize_T` in numpy, float64 [..., 4, 4] → [..., 4, 4] (new array): for a few poses, the cost
    of torch's per-operation overhead is most of the work."""
    T = np.asarray(T, dtype=np.float64)
    unit = lambda v: v / np.maximum(np.sqrt((v * v).sum(-1, keepdims=True)), 1e-8)  # noqa: E731  (rotations._EPS)

    def cross(a, b):   # np.cross costs ~35 µs of axis handling for one pose
        return np.stack((a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                         a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]), -1)
    x = unit(T[..., :3, 0])
    z = unit(cross(x, T[..., :3, 1]))
    out = np.zeros_like(T)
    out[..., :3, 0], out[..., :3, 1], out[..., :3, 2] = x, cross(z, x), z
    out[..., :3, 3] = T[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def make_T(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation and [..., 3] translation → [..., 4, 4] transform."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def invert_T(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms: [..., 4, 4] → [..., 4, 4] (R^T, -R^T t)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_T(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply [B, 4, 4] transforms to [B, N, 3] points → [B, N, 3]."""
    assert T.shape[-2:] == (4, 4) and points.shape[-1] == 3
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def pose_update_with_reference_point(TCO: torch.Tensor, K_crop: torch.Tensor, vxvyvz: torch.Tensor,
                                     dR: torch.Tensor, tCR: torch.Tensor) -> torch.Tensor:
    """The MegaPose/CosyPose refiner update (official ``pose_update_with_reference_point``).

    With the reference point (anchor) tCR = (x, y, z) in the camera frame:
    z' = vz · z (multiplicative), x'/z' = vx / fx + x / z, y'/z' = vy / fy + y / z, using fx, fy of the
    crop intrinsics of view 0; R' = dR · R and t' = dR · (t − tCR) + tCR'.

    Args:
        TCO: [B, 4, 4] current poses.
        K_crop: [B, 3, 3] crop intrinsics (only fx, fy are used).
        vxvyvz: [B, 3] network translation output (vx, vy in crop pixels, vz a depth ratio).
        dR: [B, 3, 3] rotation update (from the 6D output).
        tCR: [B, 3] anchor in the camera frame.

    Returns:
        [B, 4, 4] updated poses (not re-normalised).
    """
    B = TCO.shape[0]
    assert TCO.shape == (B, 4, 4) and K_crop.shape == (B, 3, 3) and dR.shape == (B, 3, 3)
    assert vxvyvz.shape == (B, 3) and tCR.shape == (B, 3), "vxvyvz and tCR must be [B, 3]"
    z_src = tCR[:, 2:3]
    z_tgt = vxvyvz[:, 2:3] * z_src
    fxfy = torch.stack((K_crop[:, 0, 0], K_crop[:, 1, 1]), dim=-1)
    xy_tgt = (vxvyvz[:, :2] / fxfy + tCR[:, :2] / z_src) * z_tgt
    tCR_out = torch.cat((xy_tgt, z_tgt), dim=-1)
    t_out = (dR @ (TCO[:, :3, 3] - tCR)[..., None])[..., 0] + tCR_out
    return make_T(dR @ TCO[:, :3, :3], t_out)


def apply_refiner_output(TCO: torch.Tensor, K_crop: torch.Tensor, net_out: torch.Tensor,
                         tCR: torch.Tensor) -> torch.Tensor:
    """Pose update from the 9-number refiner output: [0:6] 6D rotation, [6:9] (vx, vy, vz).

    Args:
        TCO: [B, 4, 4]; K_crop: [B, 3, 3]; net_out: [B, 9]; tCR: [B, 3].

    Returns:
        [B, 4, 4].
    """
    assert net_out.shape[-1] == 9, f"refiner output must be [B, 9], got {tuple(net_out.shape)}"
    return pose_update_with_reference_point(TCO, K_crop, net_out[:, 6:9], ortho6d_to_rotmat(net_out[:, 0:6]), tCR)


def twist_to_T(x: np.ndarray) -> np.ndarray:
    """[B, 4, 4] float64 rigid motions (numpy) of twists x [B, 6] (wx, wy, wz, tx, ty, tz): the rotation by
    the rotation vector w (Rodrigues), then the translation t (not the SE(3) exponential: for the small
    Gauss-Newton steps of an ICP the two agree)."""
    x = np.asarray(x, dtype=np.float64)
    w = x[:, :3]
    theta = np.sqrt((w * w).sum(1))
    k = w / np.maximum(theta, 1e-12)[:, None]                                   # unit axis (0 for no turn)
    s, c = np.sin(theta)[:, None, None], (1 - np.cos(theta))[:, None, None]
    Kx = np.zeros((len(x), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx -= Kx.transpose(0, 2, 1)
    T = np.zeros((len(x), 4, 4))
    T[:, :3, :3] = np.eye(3) + s * Kx + c * (Kx @ Kx)
    T[:, :3, 3] = x[:, 3:]
    T[:, 3, 3] = 1
    return T
