"""Debug overlay: the estimated objects drawn on the input image (pure numpy + OpenCV)."""
from __future__ import annotations

import colorsys
import zlib
from typing import Iterable

import cv2
import numpy as np

# The 8 corners of a box, signs (sx, sy, sz) in {-1, 1}^3 with sz changing fastest; edges join corners one sign apart.
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]


def _color(label: str) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb((zlib.crc32(label.encode()) % 360) / 360.0, 0.8, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def draw_overlay(rgb: np.ndarray, K: np.ndarray,
                 objects: Iterable[tuple[str, np.ndarray, np.ndarray, float | None]]) -> np.ndarray:
    """Copy of rgb [H, W, 3] uint8 with each object's 3D box (12 edges) and object axes drawn.

    Args:
        K: [3, 3] intrinsics (pixels).
        objects: (label, TCO [4, 4] metres camera <- object, extents [3] metres, score or None); the box
            is centred on the object origin. Objects with a corner behind the camera are skipped.
    """
    out = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    K = np.asarray(K, dtype=np.float64)
    for label, TCO, extents, score in objects:
        T = np.asarray(TCO, dtype=np.float64)
        half = np.asarray(extents, dtype=np.float64).reshape(3) / 2
        axes = np.array([[0, 0, 0], [half.max(), 0, 0], [0, half.max(), 0], [0, 0, half.max()]])
        pts = np.concatenate([_CORNER_SIGNS * half, axes]) @ T[:3, :3].T + T[:3, 3]
        if np.any(pts[:, 2] <= 1e-3):
            continue
        uv = pts @ K.T
        uv = np.round(uv[:, :2] / uv[:, 2:]).astype(np.int64).clip(-100_000, 100_000)
        color = _color(label)
        for i, j in _EDGES:
            cv2.line(out, tuple(map(int, uv[i])), tuple(map(int, uv[j])), color, 2, cv2.LINE_AA)
        for k, axis_color in zip((9, 10, 11), ((255, 0, 0), (0, 255, 0), (0, 0, 255))):
            cv2.line(out, tuple(map(int, uv[8])), tuple(map(int, uv[k])), axis_color, 2, cv2.LINE_AA)
        text = label if score is None else f"{label} {score:.2f}"
        x, y = uv[:8].min(axis=0)
        cv2.putText(out, text, (int(x), max(int(y) - 4, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
    return out
