"""Depth images: which values are measurements, and what a depth image holds under camera-frame points.

Everywhere in the package a depth image is [H, W] metres in the camera frame of the colour image, and a
value that is 0, NaN, ±inf or negative is *no measurement* (what sensors and drivers write where they saw
nothing). The readers here turn every such value into 0, so that code above them tests ``o > 0`` only.
Pixel lookups are nearest-pixel: the centre of pixel column ``u`` is at coordinate ``u``.
"""
from __future__ import annotations

import numpy as np

from .pixels import camera_to_pixels, nearest_pixels


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """[H, W] (or any shape) float32 copy of a depth image with every invalid value set to 0."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))


def measured(values: np.ndarray) -> np.ndarray:
    """bool array: which depth ``values`` (any shape) are measurements (finite and > 0)."""
    return np.isfinite(values) & (values > 0)


def box_region(depth: np.ndarray, box) -> np.ndarray:
    """The part of a depth image [H, W] inside a box (x1, y1, x2, y2) pixels (pixel edges: floor / ceil),
    clipped to the image (a view, no copy)."""
    H, W = depth.shape[:2]
    x1, y1, x2, y2 = (float(b) for b in box)
    return depth[max(0, int(np.floor(y1))):min(H, int(np.ceil(y2))), max(0, int(np.floor(x1))):min(W, int(np.ceil(x2)))]


def valid_pixels_in_box(depth: np.ndarray, box) -> int:
    """Number of measured depth pixels of [H, W] ``depth`` inside a box (x1, y1, x2, y2)."""
    return int(measured(box_region(depth, box)).sum())


def sample_image(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel values of ``image`` [H, W] or [H, W, C] at float coordinates u, v [...]: (values [...]
    or [..., C], 0 outside the image; ``inside`` [...] bool)."""
    cols, rows, inside = nearest_pixels(u, v, image.shape[:2])
    values = image[rows, cols]
    values[~inside] = 0
    return values, inside


def sample_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_image` of a depth image [H, W]: (float64 values [...], every invalid value and every
    coordinate outside the image read as 0; ``inside`` [...] bool)."""
    values, inside = sample_image(depth, u, v)
    values = values.astype(np.float64)
    return np.where(measured(values), values, 0.0), inside


def depth_under_points(points: np.ndarray, depth: np.ndarray, K: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observed depth under camera-frame points [..., 3] (nearest pixel).

    Returns:
        (depth [...] float64 metres, 0 where the point is behind the camera (z ≤ 1 µm), outside the image
        or unmeasured; column u [...] and row v [...] int64, clipped to the image; ``inside`` [...] bool:
        in front of the camera and on the image).
    """
    front = points[..., 2] > 1e-6
    u, v = camera_to_pixels(points, K, z_min=1e-6)
    cols, rows, inside = nearest_pixels(u, v, depth.shape[:2])
    inside &= front
    o = depth[rows, cols].astype(np.float64)
    return np.where(inside & measured(o), o, 0.0), cols, rows, inside
