"""Coarse pose hypotheses: the official SO(3) grids and initial poses from a 2D box (auto-depth)."""
from __future__ import annotations

import functools
from importlib import resources

import numpy as np
import torch

from .geometry.camera import check_boxes, check_K
from .geometry.rotations import quat_to_rotmat
from .geometry.transforms import make_T, transform_points

SO3_GRID_SIZES = (72, 576, 4608)
DEFAULT_SO3_GRID_SIZE = 576  # official PoseEstimator default


@functools.lru_cache(maxsize=None)
def _grid_quaternions(n: int) -> np.ndarray:
    with resources.files("megapose_core.data").joinpath("so3_grids.npz").open("rb") as f:
        return np.load(f)[f"quat_xyzw_{n}"]


def load_so3_grid(n: int = DEFAULT_SO3_GRID_SIZE) -> torch.Tensor:
    """The official SO(3) grid of n rotations, used directly as hypotheses R_CO.

    As the official ``load_SO3_grid``: the file quaternions (x, y, z, w) are cast to float32 and turned
    into matrices without re-normalisation (their norms deviate from 1 by up to ~7e-7).
    512 is accepted as an alias of 576 (the official data_512.qua is byte-identical to data_576.qua).

    Returns:
        [n, 3, 3] float32.
    """
    n = 576 if n == 512 else n
    if n not in SO3_GRID_SIZES:
        raise ValueError(f"no SO(3) grid of {n} rotations; available: {SO3_GRID_SIZES} (and 512 = 576)")
    return quat_to_rotmat(torch.from_numpy(_grid_quaternions(n)).float())


def poses_from_boxes_autodepth(boxes: torch.Tensor, points: torch.Tensor, K: torch.Tensor,
                               R: torch.Tensor) -> torch.Tensor:
    """Initial poses from 2D boxes and rotations (official ``TCO_init_from_boxes_autodepth_with_R``).

    The object, rotated by R, is placed on the ray through the box centre c at z_guess = 1 m; from the
    x / y extents (Δx, Δy) of its points in the camera frame and the box size (bw = x2 − x1 + 1,
    bh = y2 − y1 + 1): z = (fx·Δx / bw + fy·Δy / bh) / 2, t = ((c − (cx, cy)) · z / (fx, fy), z).

    Args:
        boxes: [B, 4] (x1, y1, x2, y2) pixels.
        points: [B, N, 3] all (padded) mesh vertices in metres.
        K: [B, 3, 3].
        R: [B, 3, 3] hypothesis rotations.

    Returns:
        [B, 4, 4] float32 poses TCO.

    Raises:
        ValueError: degenerate or non-finite boxes, invalid K.
    """
    check_boxes(boxes)
    check_K(K)
    fxfy = torch.stack((K[:, 0, 0], K[:, 1, 1]), -1)
    cxcy = torch.stack((K[:, 0, 2], K[:, 1, 2]), -1)
    centers = (boxes[:, 0:2] + boxes[:, 2:4]) / 2
    z_guess = 1.0
    t_guess = torch.cat(((centers - cxcy) * z_guess / fxfy, torch.full_like(centers[:, :1], z_guess)), -1)
    pts = transform_points(make_T(R, t_guess), points)
    extent = pts[..., :2].max(dim=1).values - pts[..., :2].min(dim=1).values    # [B, 2]
    box_size = boxes[:, 2:4] - boxes[:, 0:2] + 1
    z = ((fxfy * extent / box_size).sum(-1, keepdim=True)) / 2
    t = torch.cat(((centers - cxcy) * z / fxfy, z), -1)
    return make_T(R, t)
