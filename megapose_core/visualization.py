"""Pictures people look at: pose overlays (mesh contour over the image, rendered object blended in),
like the official ``contour_overlay`` / ``mesh_overlay`` visualisations."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch

PALETTE = [(0, 255, 0), (255, 64, 64), (64, 160, 255), (255, 200, 0), (255, 0, 255), (0, 255, 255),
           (255, 128, 0), (160, 96, 255)]


def render_full(renderer, labels: Sequence[str], TCO: np.ndarray, K: np.ndarray, hw: tuple[int, int]):
    """Full-resolution renders of several objects composited by depth.

    Returns:
        rgb [H, W, 3] uint8, depth [H, W] metres, index [H, W] int (object index, -1 = background).
    """
    H, W = hw
    B = len(labels)
    if B == 0:
        return np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), np.full((H, W), -1)
    out = renderer.render(list(labels), torch.as_tensor(np.asarray(TCO), dtype=torch.float32).reshape(B, 4, 4),
                          torch.as_tensor(np.asarray(K), dtype=torch.float32).reshape(1, 3, 3).expand(B, 3, 3),
                          (H, W), outputs=("rgb", "depth"))
    depth = out.depth[:, 0].numpy()
    depth_inf = np.where(depth > 0, depth, np.inf)
    nearest = depth_inf.argmin(0)
    covered = np.isfinite(depth_inf.min(0))
    index = np.where(covered, nearest, -1)
    rgb = (out.rgb.numpy().transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
    composite = np.take_along_axis(rgb, nearest[None, :, :, None].repeat(3, -1), 0)[0]
    composite[~covered] = 0
    return composite, np.where(covered, depth_inf.min(0), 0).astype(np.float32), index


def contour_overlay(image: np.ndarray, index: np.ndarray, thickness: int = 2) -> np.ndarray:
    """The RGB image with each object's silhouette contour drawn in its palette colour."""
    out = image.copy()
    for i in range(int(index.max()) + 1 if index.size else 0):
        mask = (index == i).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, PALETTE[i % len(PALETTE)], thickness)
    return out


def mesh_overlay(image: np.ndarray, render_rgb: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Official style: outside the objects 0.6·image + 0.4·255, inside 0.8·render + 0.2·255."""
    faded = (0.6 * image + 0.4 * 255).astype(np.uint8)
    inside = (0.8 * render_rgb + 0.2 * 255).astype(np.uint8)
    return np.where((index >= 0)[..., None], inside, faded)


def pose_overlay_panel(image: np.ndarray, renderer, labels: Sequence[str], TCO: np.ndarray, K: np.ndarray,
                       boxes: Sequence | None = None, captions: Sequence[str] | None = None) -> np.ndarray:
    """[H, 3W, 3] panel: image with boxes | contour overlay | mesh overlay (RGB uint8)."""
    H, W = image.shape[:2]
    render_rgb, _, index = render_full(renderer, labels, TCO, K, (H, W))
    left = image.copy()
    for i, box in enumerate(boxes or []):
        if box is None:
            continue
        x1, y1, x2, y2 = [int(round(v)) for v in box]
        cv2.rectangle(left, (x1, y1), (x2, y2), PALETTE[i % len(PALETTE)], 2)
    middle = contour_overlay(image, index)
    for i, text in enumerate(captions or []):
        cv2.putText(middle, text, (8, 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.55, PALETTE[i % len(PALETTE)], 2,
                    cv2.LINE_AA)
    return np.concatenate((left, middle, mesh_overlay(image, render_rgb, index)), axis=1)
