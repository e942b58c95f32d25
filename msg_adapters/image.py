"""sensor_msgs/Image <-> numpy arrays.

Colour images come out as [H, W, 3] uint8 RGB, depth images as [H, W] float32 metres. Rows may be padded
(`step` > width * bytes per pixel); multi-byte pixels follow `is_bigendian`. Every function returns arrays
that own their memory (never a view on the message buffer).
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from megapose_core.geometry.depth import valid_depth

# encoding -> (numpy dtype without byte order, channels)
_LAYOUTS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "16UC1": ("u2", 1),
    "32FC1": ("f4", 1),
}
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")


def _pixels(msg: Image, allowed: tuple[str, ...]) -> np.ndarray:
    """Image message -> [H, W, C] array in the message's own layout (a view on msg.data).

    Raises:
        ValueError: encoding not in `allowed`, zero size, `step` too small, or a data length other than
            step * height.
    """
    if msg.encoding not in allowed:
        raise ValueError(f"unsupported image encoding {msg.encoding!r} (supported: {', '.join(allowed)})")
    kind, channels = _LAYOUTS[msg.encoding]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    if h <= 0 or w <= 0:
        raise ValueError(f"empty image ({w}x{h})")
    if step < row_bytes:
        raise ValueError(f"image step {step} < width * bytes per pixel = {row_bytes} ({msg.encoding}, width {w})")
    n = len(msg.data)
    if n != step * h:
        raise ValueError(f"image data has {n} bytes, expected step * height = {step} * {h} = {step * h}")
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(h, step)[:, :row_bytes]
    return rows.copy().view(dtype).reshape(h, w, channels)  # copy: never alias the message buffer


def image_to_numpy(msg: Image) -> np.ndarray:
    """Colour or grey image -> [H, W, 3] uint8 RGB.

    Supports rgb8, bgr8, rgba8, bgra8 (alpha dropped) and mono8 (replicated to 3 channels).

    Raises:
        ValueError: unsupported encoding or sizes inconsistent with the data length.
    """
    px = _pixels(msg, COLOR_ENCODINGS)
    enc = msg.encoding
    if enc == "mono8":
        rgb = np.repeat(px, 3, axis=2)
    elif enc.startswith("bgr"):
        rgb = px[..., 2::-1]
    else:
        rgb = px[..., :3]
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def depth_to_numpy(msg: Image) -> np.ndarray:
    """Depth image -> [H, W] float32 metres, 0 where the depth is unknown.

    16UC1 is read as millimetres (0 = unknown); 32FC1 as metres, with NaN, +-inf and negative values set to 0.

    Raises:
        ValueError: unsupported encoding or sizes inconsistent with the data length.
    """
    px = _pixels(msg, DEPTH_ENCODINGS)[..., 0]
    if msg.encoding == "16UC1":
        return px.astype(np.float32) * np.float32(0.001)
    return valid_depth(px)


def numpy_to_image(array: np.ndarray, encoding: str, header: Header | None = None,
                   step: int | None = None) -> Image:
    """Array in the layout of `encoding` -> sensor_msgs/Image (little endian).

    Args:
        array: [H, W, C] or [H, W] (single channel) holding the pixels in the encoding's own channel order
            (no reordering: pass BGR data for bgr8). uint8 for *8 encodings, 16UC1 uint16 (mm), 32FC1
            float32 (m).
        encoding: one of rgb8, bgr8, rgba8, bgra8, mono8, 16UC1, 32FC1.
        header: copied into the message (default: an empty header).
        step: row length in bytes, >= width * bytes per pixel; extra bytes are zero padding.

    Raises:
        ValueError: unknown encoding, or an array whose shape does not fit it.
    """
    if encoding not in _LAYOUTS:
        raise ValueError(f"unsupported image encoding {encoding!r} (supported: {', '.join(_LAYOUTS)})")
    kind, channels = _LAYOUTS[encoding]
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] != channels:
        raise ValueError(f"{encoding} needs an [H, W, {channels}] array, got shape {np.shape(array)}")
    h, w = a.shape[:2]
    pixels = np.ascontiguousarray(a.astype(np.dtype(kind).newbyteorder("<"), copy=False))
    row_bytes = w * channels * pixels.dtype.itemsize
    step = row_bytes if step is None else int(step)
    if step < row_bytes:
        raise ValueError(f"step {step} < width * bytes per pixel = {row_bytes}")
    buf = np.zeros((h, step), dtype=np.uint8)
    buf[:, :row_bytes] = pixels.view(np.uint8).reshape(h, row_bytes)
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step = h, w, encoding, 0, step
    msg.data = buf.tobytes()
    return msg
