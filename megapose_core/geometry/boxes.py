"""2D boxes (x1, y1, x2, y2) in pixels: overlap, clipping, and the boxes of projected points.

numpy throughout: the boxes of a frame are a few to a few thousand, where torch's per-operation cost would
dominate. The centre of pixel column ``u`` is at coordinate ``u``; a box of pixels covers their edges
(BOP boxes: x1 = min u, x2 = max u + 1, :func:`masked_boxes`).
"""
from __future__ import annotations

import numpy as np

from .pixels import Z_MIN, camera_to_pixels


def box_iou(a, b) -> np.ndarray:
    """IoU [...] of boxes a [..., 4] and b [..., 4] (broadcast); 0 where the union is empty."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    union = box_area(a) + box_area(b) - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def box_area(boxes) -> np.ndarray:
    """Area [...] of boxes [..., 4] (0 for empty or inverted boxes)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    return np.clip(boxes[..., 2] - boxes[..., 0], 0, None) * np.clip(boxes[..., 3] - boxes[..., 1], 0, None)


def clip_boxes(boxes, hw: tuple[int, int]) -> np.ndarray:
    """Boxes [..., 4] clipped to an (H, W) image (the part that a visible silhouette can cover)."""
    H, W = hw
    out = np.array(boxes, dtype=np.float64)
    out[..., 0::2] = np.clip(out[..., 0::2], 0, W)
    out[..., 1::2] = np.clip(out[..., 1::2], 0, H)
    return out


def uv_boxes(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[B, 4] (min u, min v, max u, max v) of pixel coordinates u, v [B, N]."""
    return np.stack((u.min(-1), v.min(-1), u.max(-1), v.max(-1)), -1)


def camera_points_boxes(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[B, 4] boxes of camera-frame points [B, N, 3] projected with K [3, 3] (depth clamped to ``Z_MIN``,
    as the official ``project_points_robust``)."""
    return uv_boxes(*camera_to_pixels(points, np.asarray(K, dtype=np.float64), Z_MIN))


def object_points_boxes(points: np.ndarray, TCO: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[B, 4] boxes of object-frame points [B, N, 3] at poses TCO [B, 4, 4] seen with K [3, 3] (the rule of
    :func:`camera_points_boxes`)."""
    TCO = np.asarray(TCO, dtype=np.float64)
    cam = np.asarray(points, dtype=np.float64) @ TCO[:, :3, :3].transpose(0, 2, 1) + TCO[:, None, :3, 3]
    return camera_points_boxes(cam, K)


def masked_boxes(mask: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[B, 4] box, in pixel-edge coordinates, of the true samples of ``mask`` [B, N] at pixel-centre
    coordinates u, v [B, N] (or [N]): x1 = min u, x2 = max u + 1, as BOP boxes. An empty mask gives zeros."""
    u = np.broadcast_to(u, mask.shape)
    v = np.broadcast_to(v, mask.shape)
    big = np.float64(np.finfo(np.float32).max)
    x1 = np.where(mask, u, big).min(-1)
    y1 = np.where(mask, v, big).min(-1)
    x2 = np.where(mask, u, -big).max(-1) + 1
    y2 = np.where(mask, v, -big).max(-1) + 1
    boxes = np.stack((x1, y1, x2, y2), -1)
    return np.where(mask.any(-1)[..., None], boxes, 0.0)
