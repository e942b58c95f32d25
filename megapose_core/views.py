"""Refiner views: the ``TCO+front_3views`` multiview poses and each view's crop intrinsics.

Official facts (spec §4.3.2; golden ``views.npz``): camera 0 is the input camera; a helper camera at
camera 0's centre looks at the anchor with camera 0's up vector; view 1 ("front") is that helper, views
2 / 3 ("right" / "left") sit at ±r along the helper's x axis (r = |anchor|), all looking at the anchor
with the same up vector (Panda3D ``lookAt``: forward f, right = normalize(f × up), up' = right × f).
Written here directly in camera-0 OpenCV axes, with no scene graph.
"""
from __future__ import annotations

import torch

from .geometry.crops import CROP_HW, crop_geometry
from .geometry.transforms import invert_T, make_T

# Offsets of the extra views in the helper camera's (right, forward, up) axes, in units of |anchor|.
FRONT_3VIEWS_OFFSETS = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0))
# Camera rotation of an extra view when the pose is not finite: what the official fallback (identity
# camera pose, zero anchor, Panda3D lookAt of a zero vector) produces.
_NONFINITE_VIEW_R = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))


def _look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """Camera rotations (OpenCV axes as columns) at ``eye`` looking at ``target``: [B, 3] → [B, 3, 3]."""
    forward = target - eye
    forward = forward / forward.norm(dim=-1, keepdim=True)
    right = torch.cross(forward, up, dim=-1)
    right = right / right.norm(dim=-1, keepdim=True)
    up_cam = torch.cross(right, forward, dim=-1)
    # OpenCV camera: x = right, y = down = −up, z = forward.
    return torch.stack((right, -up_cam, forward), dim=-1)


def front_3views_camera_poses(tCR: torch.Tensor) -> torch.Tensor:
    """Poses TC0_CV of the 4 refiner view cameras in camera 0 (OpenCV axes): [identity, front, right, left].

    Args:
        tCR: [B, 3] anchor in camera 0.

    Returns:
        [B, 4, 4, 4] float64 (computed in double precision, like the reference within ~1e-7).
    """
    B = tCR.shape[0]
    anchor = tCR.double()
    finite = torch.isfinite(anchor).all(-1)
    safe_anchor = torch.where(finite[:, None], anchor, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64).expand(B, 3)  # camera-0 up (Panda +z)
    origin = torch.zeros_like(safe_anchor)
    helper_R = _look_at(origin, safe_anchor, up)           # columns: right, down, forward
    radius = safe_anchor.norm(dim=-1, keepdim=True)
    poses = [torch.eye(4, dtype=torch.float64).expand(B, 4, 4)]
    for right, forward, upward in FRONT_3VIEWS_OFFSETS:
        offset = (helper_R[:, :, 0] * right + helper_R[:, :, 2] * forward - helper_R[:, :, 1] * upward)
        eye = origin + offset * radius
        poses.append(make_T(_look_at(eye, safe_anchor, up), eye))
    TC0_CV = torch.stack(poses, dim=1)
    if not finite.all():
        fallback = make_T(torch.tensor(_NONFINITE_VIEW_R, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
        TC0_CV[~finite, 1:] = fallback
    return TC0_CV


def make_multiview_poses(TCO: torch.Tensor, tCR: torch.Tensor) -> torch.Tensor:
    """Object poses in the 4 refiner views (official ``make_TCO_multiview``, ``TCO+front_3views``).

    TCV_O = inv(TC0_CV) @ TCO, with TC0_CV cast to the dtype of TCO first (as officially).

    Args:
        TCO: [B, 4, 4] pose in camera 0; tCR: [B, 3] anchor.

    Returns:
        [B, 4, 4, 4]: view-major poses; view 0 is TCO itself. Non-finite inputs give non-finite views.
    """
    TC0_CV = front_3views_camera_poses(tCR).to(TCO.dtype)
    return invert_T(TC0_CV) @ TCO[:, None]


def multiview_crop_intrinsics(K: torch.Tensor, TCV_O: torch.Tensor, points_200: torch.Tensor,
                              K_crop_view0: torch.Tensor, image_hw: tuple[int, int],
                              crop_hw: tuple[int, int] = CROP_HW) -> torch.Tensor:
    """Per-view render intrinsics (official ``compute_crops_multiview`` + view 0 override).

    Each view gets the crop rule of :func:`crop_geometry` with the image K, its own pose, 200 mesh points
    and the anchor re-projected in that view; view 0 then takes the 2000-point K_crop of the input crop.

    Args:
        K: [B, 3, 3] image intrinsics; TCV_O: [B, V, 4, 4]; points_200: [B, 200, 3];
        K_crop_view0: [B, 3, 3].

    Returns:
        [B, V, 3, 3].
    """
    B, V = TCV_O.shape[:2]
    flat = TCV_O.reshape(B * V, 4, 4)
    geo = crop_geometry(K.repeat_interleave(V, 0), flat, points_200.repeat_interleave(V, 0), image_hw,
                        tCR=flat[:, :3, 3], crop_hw=crop_hw)
    KV = geo.K_crop.reshape(B, V, 3, 3).clone()
    KV[:, 0] = K_crop_view0
    return KV
