"""sensor_msgs/CameraInfo -> intrinsics."""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo


def camera_info_to_K(msg: CameraInfo) -> tuple[np.ndarray, tuple[int, int]]:
    """CameraInfo -> (K [3, 3] float64 in pixels, (H, W) image size).

    K is the row-major `k` field (intrinsics of the image as published). MegaPose assumes an undistorted
    image: use the rectified stream (`image_rect`), whose intrinsics are the same K when `d` is all zeros.
    Binning and a region of interest are not applied, so they are rejected.

    Raises:
        ValueError: K not finite, fx or fy <= 0, last row not (0, 0, 1), zero image size, binning > 1, or a
            partial region of interest.
    """
    K = np.asarray(msg.k, dtype=np.float64)
    if K.shape != (9,):
        raise ValueError(f"camera_info k has {K.size} values, expected 9")
    K = K.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise ValueError(f"camera_info K is not finite: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"camera_info K has focal lengths fx={K[0, 0]}, fy={K[1, 1]} "
                         "(need > 0; an all-zero K means an uncalibrated camera)")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise ValueError(f"camera_info K last row is {K[2].tolist()}, expected [0, 0, 1]")
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f"camera_info image size is {w}x{h}")
    if msg.binning_x > 1 or msg.binning_y > 1:
        raise ValueError(f"camera_info binning {msg.binning_x}x{msg.binning_y} is not supported")
    roi = msg.roi
    if (roi.width or roi.height) and (roi.x_offset, roi.y_offset, roi.width, roi.height) != (0, 0, w, h):
        raise ValueError(f"camera_info region of interest {roi.width}x{roi.height}+{roi.x_offset}+{roi.y_offset} "
                         "is not supported")
    return K, (h, w)


def camera_info_has_distortion(msg: CameraInfo) -> bool:
    """True when the distortion coefficients `d` are not all zero (the image would need rectification)."""
    d = np.asarray(msg.d, dtype=np.float64)
    return bool(d.size and np.any(d != 0))
