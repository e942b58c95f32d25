"""Per-object render layers of one image, rendered in crops around each object's projection.

An object's silhouette lies inside the projection of its convex-hull vertices (the bound is exact for
points in front of the camera), so each object is rendered only in a window around that box, with the
principal point shifted by the window's integer origin, then pasted into a full-size layer. All the
objects of an image share one window size (the largest box, rounded up to 16 px) so they go to the
renderer as one batch. Pixel convention of the renderer: pixel (row i, column j) is covered when its
centre (j + 0.5, i + 0.5) is inside the projected triangle.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

NEAR = 0.1  # the renderer's near plane (metres)


def project(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Object points [N, 3] → pixel coordinates [N, 2] (continuous, OpenCV) and camera z [N]."""
    pc = points @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    uv = (pc[:, :2] / np.maximum(z[:, None], 1e-9)) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return uv, z


def projected_bbox(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> tuple[int, int, int, int] | None:
    """Inclusive pixel box (x0, y0, x1, y1) of the pixels whose centres the projection covers.

    None when a point is behind the near plane (then the box is unbounded; render the full image).
    """
    uv, z = project(points, T, K)
    if (z < NEAR).any():
        return None
    x0, y0 = np.ceil(uv.min(0) - 0.5).astype(int)
    x1, y1 = np.floor(uv.max(0) - 0.5).astype(int)
    return int(x0), int(y0), int(x1), int(y1)


class Crop(NamedTuple):
    """The rendered window of layer ``index``: image rows [y, y + h), columns [x, x + w)."""

    index: int
    x: int
    y: int
    rgb: np.ndarray      # [h, w, 3] float32 in [0, 1]


def render_layers(renderer, labels: list[str], hulls: list[np.ndarray], TCO: np.ndarray, K: np.ndarray,
                  resolution: tuple[int, int], round_to: int = 16) -> tuple[np.ndarray, list[Crop]]:
    """Render L objects: full-size depth layers [L, H, W] float32 (0 = empty) and the colour crops.

    Objects whose box misses the image are not rendered (empty layer, no crop).
    """
    height, width = resolution
    n = len(labels)
    depth = np.zeros((n, height, width), np.float32)
    crops: list[Crop] = []
    boxes = []
    for i in range(n):
        box = projected_bbox(hulls[i], TCO[i], K)
        if box is None:
            box = (0, 0, width - 1, height - 1)
        x0, y0, x1, y1 = max(box[0], 0), max(box[1], 0), min(box[2], width - 1), min(box[3], height - 1)
        boxes.append(None if x1 < x0 or y1 < y0 else (x0, y0, x1, y1))
    todo = [i for i in range(n) if boxes[i] is not None]
    if not todo:
        return depth, crops
    bw = max(boxes[i][2] - boxes[i][0] + 1 for i in todo)
    bh = max(boxes[i][3] - boxes[i][1] + 1 for i in todo)
    cw = min(width, -(-bw // round_to) * round_to)
    ch = min(height, -(-bh // round_to) * round_to)
    origins, Ks = [], []
    for i in todo:
        ox = min(boxes[i][0], width - cw)
        oy = min(boxes[i][1], height - ch)
        Kc = K.copy()
        Kc[0, 2] -= ox
        Kc[1, 2] -= oy
        origins.append((ox, oy))
        Ks.append(Kc)
    out = renderer.render([labels[i] for i in todo], torch.as_tensor(TCO[todo], dtype=torch.float32),
                          torch.as_tensor(np.stack(Ks), dtype=torch.float32), resolution=(ch, cw),
                          outputs=("rgb", "depth"))
    crops_rgb = out.rgb.permute(0, 2, 3, 1).numpy()
    crops_depth = out.depth[:, 0].numpy()
    for j, i in enumerate(todo):
        ox, oy = origins[j]
        depth[i, oy:oy + ch, ox:ox + cw] = crops_depth[j]
        crops.append(Crop(i, ox, oy, crops_rgb[j]))
    return depth, crops
