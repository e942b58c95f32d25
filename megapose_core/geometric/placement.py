"""Where the geometric model's coarse hypotheses start: every rotation of the SO(3) grid placed in a 2D box
and at the depth the sensor sees there (step 1 of the full estimate, ``docs/geometric_model.md``).

1. MegaPose's auto-depth rule (:func:`~megapose_core.hypotheses.poses_from_boxes_autodepth`) from the box;
2. moved along the ray of the box centre so that the front of the rotated mesh (20th percentile of its
   points' depth) sits at the median observed depth of the box's central part (auto-depth alone when the
   box has too little valid depth there);
3. shifted parallel to the image so that the box of the projected mesh fits the box: centre on centre, or,
   where the box ends at the image border (a truncated object), the edge on the other side on that edge.
"""
from __future__ import annotations

import numpy as np
import torch

from ..geometry.boxes import object_points_boxes
from ..geometry.depth import measured
from ..hypotheses import poses_from_boxes_autodepth

CENTRAL_PART = 0.35        # half-size of the box's central part, as a fraction of the box size
FRONT_QUANTILE = 0.2       # "front" of the rotated mesh: this quantile of its points' depth
MIN_Z = 0.05               # metres: nearest placement


def central_depth(depth: np.ndarray, box, min_pixels: int) -> float | None:
    """Median observed depth (metres) of the central part of ``box`` (x1, y1, x2, y2) in [H, W] ``depth``,
    None with fewer than ``min_pixels`` measurements there."""
    x1, y1, x2, y2 = (float(b) for b in box)
    H, W = depth.shape
    cx, cy, hw, hh = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) * CENTRAL_PART, (y2 - y1) * CENTRAL_PART
    region = depth[max(0, int(cy - hh)):min(H, int(np.ceil(cy + hh)) + 1),
                   max(0, int(cx - hw)):min(W, int(np.ceil(cx + hw)) + 1)]
    values = region[measured(region)]
    return float(np.median(values)) if values.size >= min_pixels else None


def place_at_depth(TCO: torch.Tensor, points: np.ndarray, z_ref: float) -> torch.Tensor:
    """Poses [M, 4, 4] moved along their ray so that the front of the mesh (object points [N, 3]) lies at
    depth ``z_ref`` (metres)."""
    z_rel = points @ TCO[:, 2, :3].numpy().T                                     # [N, M]
    front = torch.from_numpy(np.quantile(z_rel, FRONT_QUANTILE, axis=0))          # [M] (numpy: no full sort)
    new_z = (z_ref - front).clamp_min(MIN_Z)
    out = TCO.clone()
    out[:, :3, 3] = TCO[:, :3, 3] * (new_z / TCO[:, 2, 3])[:, None]
    return out


def align_to_box(TCO: torch.Tensor, points: np.ndarray, box: np.ndarray, K: np.ndarray,
                 hw: tuple[int, int]) -> torch.Tensor:
    """Poses [M, 4, 4] shifted parallel to the image so that the box of their projected object points
    [N, 3] fits ``box`` [4] (module docstring, step 3)."""
    H, W = hw
    M = TCO.shape[0]
    projected = object_points_boxes(np.broadcast_to(points, (M, *points.shape)), TCO.numpy(), K)   # [M, 4]
    shifts = []
    for lo, hi, size in ((0, 2, W), (1, 3, H)):
        at_lo, at_hi = bool(box[lo] <= 1), bool(box[hi] >= size - 1)
        if at_lo and not at_hi:
            shifts.append(box[hi] - projected[:, hi])
        elif at_hi and not at_lo:
            shifts.append(box[lo] - projected[:, lo])
        else:
            shifts.append((box[lo] + box[hi]) / 2 - (projected[:, lo] + projected[:, hi]) / 2)
    out = TCO.clone()
    z = TCO[:, 2, 3]
    out[:, 0, 3] += torch.from_numpy(shifts[0]).to(out.dtype) * z / float(K[0, 0])
    out[:, 1, 3] += torch.from_numpy(shifts[1]).to(out.dtype) * z / float(K[1, 1])
    return out


def place_hypotheses(grid: torch.Tensor, points: torch.Tensor, box, depth: np.ndarray, K: np.ndarray,
                     min_box_depth_pixels: int) -> torch.Tensor:
    """[M, 4, 4] float32 poses of every rotation of ``grid`` [M, 3, 3] in ``box`` (module docstring).

    Args:
        points: [N, 3] object points of the mesh (metres; the official 2000 sample points).
        box: (x1, y1, x2, y2) pixels. depth: [H, W] metres. K: [3, 3].
        min_box_depth_pixels: fewer measurements in the box's central part: auto-depth only.
    """
    M = grid.shape[0]
    K_t = torch.as_tensor(K, dtype=torch.float32)
    box_t = torch.tensor([float(b) for b in box])
    TCO = poses_from_boxes_autodepth(box_t[None].expand(M, 4), points[None].expand(M, -1, -1),
                                     K_t[None].expand(M, 3, 3), grid)
    pts = points.numpy().astype(np.float64)
    z_ref = central_depth(depth, box, min_box_depth_pixels)
    if z_ref is not None:
        TCO = place_at_depth(TCO, pts, z_ref)
    return align_to_box(TCO, pts, box_t.numpy().astype(np.float64), np.asarray(K, np.float64), depth.shape)
