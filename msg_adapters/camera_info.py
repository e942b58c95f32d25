"""sensor_msgs/CameraInfo -> intrinsics."""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo

INTRINSICS_SOURCES = ("auto", "k", "p")


def camera_info_has_distortion(msg: CameraInfo) -> bool:
    """True when the distortion coefficients `d` are not all zero (the raw image is distorted)."""
    d = np.asarray(msg.d, dtype=np.float64)
    return bool(d.size and np.any(d != 0))


def intrinsics_source(msg: CameraInfo, source: str = "auto") -> str:
    """Which matrix of `msg` holds the intrinsics of the image it comes with: "k" or "p".

    "auto": "p" when `d` is non-zero (the distortion is then only undone in the rectified image, e.g.
    image_proc's `image_rect`, whose camera is the left 3x3 of the projection matrix `p`), else "k" (an
    undistorted camera: `k` and `p` describe the same image). "k" or "p" force that matrix.

    Raises:
        ValueError: an unknown `source`.
    """
    if source not in INTRINSICS_SOURCES:
        raise ValueError(f"intrinsics source must be one of {INTRINSICS_SOURCES}, got {source!r}")
    if source != "auto":
        return source
    return "p" if camera_info_has_distortion(msg) else "k"


def _matrix(msg: CameraInfo, source: str) -> np.ndarray:
    """The 3x3 intrinsics of field `source` ("k": k [9]; "p": the left 3x3 of p [12])."""
    values = np.asarray(msg.k if source == "k" else msg.p, dtype=np.float64)
    expected = 9 if source == "k" else 12
    if values.shape != (expected,):
        raise ValueError(f"camera_info {source} has {values.size} values, expected {expected}")
    return values.reshape(3, 3).copy() if source == "k" else values.reshape(3, 4)[:, :3].copy()


def camera_info_intrinsics(msg: CameraInfo, source: str = "auto") -> tuple[np.ndarray, tuple[int, int], str]:
    """CameraInfo -> (K [3, 3] float64 in pixels, (H, W) image size, the field it came from: "k" | "p").

    The field is chosen by `intrinsics_source(msg, source)`. MegaPose assumes an undistorted image: with a
    distorted camera (`d` non-zero) subscribe to the rectified image, whose intrinsics are `p`'s.
    Binning and a region of interest are not applied, so they are rejected.

    Raises:
        ValueError: unknown `source`; the matrix not finite, fx or fy <= 0 (e.g. an all-zero `p` of an
            uncalibrated camera), last row not (0, 0, 1); zero image size, binning > 1, or a partial
            region of interest.
    """
    used = intrinsics_source(msg, source)
    K = _matrix(msg, used)
    if not np.all(np.isfinite(K)):
        raise ValueError(f"camera_info {used} is not finite: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"camera_info {used} has focal lengths fx={K[0, 0]}, fy={K[1, 1]} "
                         "(need > 0; all zeros mean an uncalibrated camera)")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise ValueError(f"camera_info {used} last row is {K[2].tolist()}, expected [0, 0, 1]")
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f"camera_info image size is {w}x{h}")
    if msg.binning_x > 1 or msg.binning_y > 1:
        raise ValueError(f"camera_info binning {msg.binning_x}x{msg.binning_y} is not supported")
    roi = msg.roi
    if (roi.width or roi.height) and (roi.x_offset, roi.y_offset, roi.width, roi.height) != (0, 0, w, h):
        raise ValueError(f"camera_info region of interest {roi.width}x{roi.height}+{roi.x_offset}+{roi.y_offset} "
                         "is not supported")
    return K, (h, w), used


def camera_info_to_K(msg: CameraInfo) -> tuple[np.ndarray, tuple[int, int]]:
    """CameraInfo -> (K [3, 3] from the `k` field, (H, W)): the intrinsics of the image as published (raw).
    See `camera_info_intrinsics` for the checks and for rectified images (`p`).

    Raises:
        ValueError: see `camera_info_intrinsics`.
    """
    K, size, _ = camera_info_intrinsics(msg, "k")
    return K, size
