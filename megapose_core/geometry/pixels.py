"""Camera-frame points -> pixels, in numpy (torch-free: the node's tracker and message code use it too).

The centre of pixel column ``u`` is at coordinate ``u``; K is a [3, 3] pinhole matrix (OpenCV axes).
"""
from __future__ import annotations

import numpy as np

Z_MIN = 0.1  # metres; official project_points_robust clamps the depth to this before dividing


def camera_to_pixels(points: np.ndarray, K: np.ndarray, z_min: float = Z_MIN) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates u, v [...] (float) of camera-frame points [..., 3] seen with K [3, 3]: K p divided by
    its third coordinate clamped to ``z_min`` (the official ``project_points_robust`` rule: a point behind or
    next to the camera lands far outside the image instead of dividing by ~0)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    s = np.maximum(z, z_min)
    return (K[0, 0] * x + K[0, 2] * z) / s, (K[1, 1] * y + K[1, 2] * z) / s


def nearest_pixels(u: np.ndarray, v: np.ndarray, hw: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest pixel of float coordinates u, v [...] in an (H, W) image: (column [...] int64, row [...] int64,
    both clipped to the image, ``inside`` [...] bool: the coordinate lies on the image)."""
    H, W = hw
    inside = (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    cols = np.clip(np.floor(u + 0.5), 0, W - 1).astype(np.int64)
    rows = np.clip(np.floor(v + 0.5), 0, H - 1).astype(np.int64)
    return cols, rows, inside
