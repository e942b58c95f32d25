"""Rotation representations: 6D (Zhou et al. CVPR'19), unit quaternions (XYZW), rotation vectors.

All functions take arbitrary leading batch dimensions and keep the input dtype and device.
"""
from __future__ import annotations

import torch

_EPS = 1e-8


def _normalize(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] → unit vectors; norms below 1e-8 are clamped (as the official RotationContinuity code)."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def ortho6d_to_rotmat(ortho6d: torch.Tensor) -> torch.Tensor:
    """6D rotation (a, b) → rotation matrix, the Gram–Schmidt of MegaPose's refiner head.

    x = a / |a|, z = normalize(x × b), y = z × x, and R = [x y z] as COLUMNS
    (official ``compute_rotation_matrix_from_ortho6d``).

    Args:
        ortho6d: [..., 6] with a = [..., 0:3], b = [..., 3:6] (not necessarily unit or orthogonal).

    Returns:
        [..., 3, 3] rotation matrices.
    """
    assert ortho6d.shape[-1] == 6, f"expected [..., 6], got {tuple(ortho6d.shape)}"
    x = _normalize(ortho6d[..., 0:3])
    z = _normalize(torch.cross(x, ortho6d[..., 3:6], dim=-1))
    y = torch.cross(z, x, dim=-1)
    return torch.stack((x, y, z), dim=-1)


def rotmat_to_ortho6d(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] → [..., 6]: the first two columns (inverse of :func:`ortho6d_to_rotmat` on SO(3))."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def quat_to_rotmat(quat: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (XYZW) → rotation matrix. No normalisation is applied (like roma's
    ``unitquat_to_rotmat``, which the official SO(3) grid loader uses).

    Args:
        quat: [..., 4] in (x, y, z, w) order.

    Returns:
        [..., 3, 3].
    """
    assert quat.shape[-1] == 4, f"expected [..., 4] XYZW quaternions, got {tuple(quat.shape)}"
    x, y, z, w = quat.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    xw, yw, zw = x * w, y * w, z * w
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw),
        2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw),
        2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy),
    )
    return torch.stack(rows, dim=-1).reshape(quat.shape[:-1] + (3, 3))


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix → unit quaternion (XYZW) with w >= 0.

    Uses the branch of the largest of (w, x, y, z) (Shepperd's method), stable near 180°.

    Args:
        R: [..., 3, 3] rotation matrices.

    Returns:
        [..., 4] in (x, y, z, w) order.
    """
    assert R.shape[-2:] == (3, 3), f"expected [..., 3, 3], got {tuple(R.shape)}"
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # 4 * component^2 for each of w, x, y, z.
    sq = torch.stack((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                      1 - m00 - m11 + m22), dim=-1).clamp_min(0)
    best = sq.argmax(dim=-1)
    r = torch.sqrt(sq.gather(-1, best[:, None]))[:, 0]  # 2 * |component|
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s21, s02, s10 = m[:, 2, 1] + m[:, 1, 2], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 0] + m[:, 0, 1]
    half = 0.5 * r
    inv = 0.5 / r.clamp_min(_EPS)
    cand = torch.stack((
        torch.stack((d21 * inv, d02 * inv, d10 * inv, half), -1),   # w largest
        torch.stack((half, s10 * inv, s02 * inv, d21 * inv), -1),   # x largest
        torch.stack((s10 * inv, half, s21 * inv, d02 * inv), -1),   # y largest
        torch.stack((s02 * inv, s21 * inv, half, d10 * inv), -1),   # z largest
    ), dim=1)
    q = cand[torch.arange(len(m)), best]
    q = q * torch.where(q[:, 3:4] < 0, -1.0, 1.0).to(q.dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    return q.reshape(R.shape[:-2] + (4,))


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vector (axis × angle, radians) → rotation matrix (Rodrigues).

    Args:
        rotvec: [..., 3].

    Returns:
        [..., 3, 3].
    """
    assert rotvec.shape[-1] == 3, f"expected [..., 3], got {tuple(rotvec.shape)}"
    angle = rotvec.norm(dim=-1, keepdim=True)[..., None]  # [..., 1, 1]
    axis = rotvec / rotvec.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), -1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(skew)
    return eye + torch.sin(angle) * skew + (1 - torch.cos(angle)) * (skew @ skew)


def rotation_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between rotations: [..., 3, 3] × [..., 3, 3] → [...]."""
    trace = (R_a.transpose(-1, -2) @ R_b).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.arccos(((trace - 1) / 2).clamp(-1.0, 1.0))
