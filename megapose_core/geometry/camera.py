"""Pinhole cameras: validation, projection, boxes of projected points, crop intrinsics."""
from __future__ import annotations

import torch

from .pixels import Z_MIN


def check_K(K: torch.Tensor, name: str = "K") -> None:
    """Raise ValueError unless K is [B, 3, 3] (or [3, 3]), finite, with fx, fy > 0."""
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must be [..., 3, 3], got shape {tuple(K.shape)}")
    if not torch.isfinite(K).all():
        raise ValueError(f"{name} has non-finite values: {K.reshape(-1, 9)[~torch.isfinite(K.reshape(-1, 9)).all(-1)][:1].tolist()}")
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    if (fx <= 0).any() or (fy <= 0).any():
        raise ValueError(f"{name} is singular or invalid: fx and fy must be > 0 (got fx={fx.min().item():g}, "
                         f"fy={fy.min().item():g})")


def check_poses(TCO: torch.Tensor, name: str = "TCO", in_front: bool = True) -> None:
    """Raise ValueError unless TCO is [..., 4, 4], finite, and (optionally) in front of the camera (tz > 0)."""
    if TCO.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be [..., 4, 4], got shape {tuple(TCO.shape)}")
    if not torch.isfinite(TCO).all():
        raise ValueError(f"{name} has non-finite values")
    if in_front and (TCO[..., 2, 3] <= 0).any():
        bad = torch.nonzero(TCO.reshape(-1, 4, 4)[:, 2, 3] <= 0)[:, 0].tolist()
        raise ValueError(f"{name}: pose(s) {bad[:5]} are behind the camera (t_z <= 0)")


def check_boxes(boxes: torch.Tensor, name: str = "boxes") -> None:
    """Raise ValueError unless boxes are [B, 4] finite (x1, y1, x2, y2) with x2 > x1 and y2 > y1."""
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise ValueError(f"{name} must be [B, 4] (x1, y1, x2, y2), got shape {tuple(boxes.shape)}")
    if not torch.isfinite(boxes).all():
        raise ValueError(f"{name} has non-finite values")
    degenerate = (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
    if degenerate.any():
        i = int(torch.nonzero(degenerate)[0, 0])
        raise ValueError(f"{name}[{i}] = {boxes[i].tolist()} is degenerate (needs x2 > x1 and y2 > y1)")


def project_points(points: torch.Tensor, K: torch.Tensor, TCO: torch.Tensor, z_min: float = Z_MIN
                   ) -> torch.Tensor:
    """Project object points to pixels with the depth clamped to >= z_min (official ``project_points_robust``).

    Args:
        points: [B, N, 3] object-frame points (metres).
        K: [B, 3, 3]; TCO: [B, 4, 4].

    Returns:
        [B, N, 2] pixel coordinates (u, v).
    """
    P = K @ TCO[:, :3, :]                                    # [B, 3, 4]
    suv = points @ P[:, :, :3].transpose(1, 2) + P[:, None, :, 3]
    z = suv[..., 2:3].clamp_min(z_min)
    return suv[..., :2] / z


def boxes_from_uv(uv: torch.Tensor) -> torch.Tensor:
    """[B, N, 2] pixel coordinates → [B, 4] (x1, y1, x2, y2) bounding boxes."""
    return torch.cat((uv.min(dim=1).values, uv.max(dim=1).values), dim=-1)


def K_crop_resize(K: torch.Tensor, boxes: torch.Tensor, crop_hw: tuple[int, int] = (240, 320)
                  ) -> torch.Tensor:
    """Intrinsics of a box of the image resampled to ``crop_hw`` (official ``get_K_crop_resize``).

    With cw = x2 − x1, ch = y2 − y1, (cj, ci) the box centre, sx = W / cw, sy = H / ch:
    fx' = sx fx, fy' = sy fy, cx' = (W − 1)/2 + sx (cx − cj), cy' = (H − 1)/2 + sy (cy − ci).
    Skew is not handled (as officially). The output size is taken as (min, max) of crop_hw, like the
    official code, so both (240, 320) and (320, 240) mean a 240-high, 320-wide crop.

    Args:
        K: [B, 3, 3]; boxes: [B, 4] float crop boxes.

    Returns:
        [B, 3, 3] float32.
    """
    K = K.float()
    boxes = boxes.float()
    out_w, out_h = float(max(crop_hw)), float(min(crop_hw))
    cw, ch = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    cj, ci = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    sx, sy = out_w / cw, out_h / ch
    new_K = K.clone()
    new_K[:, 0, 0] = sx * K[:, 0, 0]
    new_K[:, 1, 1] = sy * K[:, 1, 1]
    new_K[:, 0, 2] = (out_w - 1) / 2 + sx * (K[:, 0, 2] - cj)
    new_K[:, 1, 2] = (out_h - 1) / 2 + sy * (K[:, 1, 2] - ci)
    return new_K


MIN_IMAGE_SIDE = 32   # px: below this no crop of an object holds anything the pipeline can use


def image_geometry_problem(K, hw: tuple[int, int]) -> str | None:
    """Why an (H, W) image with intrinsics K [3, 3] cannot hold the objects of a scene, or None.

    A frame gets no pose (for new or tracked objects) when its image is smaller than ``MIN_IMAGE_SIDE``
    on a side, or when K's principal point lies outside it: K then belongs to another image size (a
    resized or cropped stream with the original camera_info).
    """
    import numpy as np
    H, W = (int(v) for v in hw)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if min(H, W) < MIN_IMAGE_SIDE:
        return f"image {W}x{H} is smaller than the smallest useful crop ({MIN_IMAGE_SIDE} px a side)"
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx < W and 0 <= cy < H):
        return (f"K's principal point ({cx:.1f}, {cy:.1f}) lies outside the {W}x{H} image: the intrinsics "
                "belong to another image size")
    return None
