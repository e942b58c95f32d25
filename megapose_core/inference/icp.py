"""Depth refinement of a pose by ICP (official ``ICPRefiner`` behaviour, spec §4.6).

Steps: render the object's depth at full resolution; keep pixels where measured and rendered depth
exist and differ by at most 0.1 m; back-project the measured depth (0.2–5 m) as the target and the
rendered depth as the source; need at least 1000 points on each side; first move the pose by the
difference of the two centroids; then point-to-plane ICP (target normals from the measured depth);
the refinement is rejected when its residual is > 0.05 m or invalid.

The official code calls OpenCV's contrib ``ppf_match_3d_ICP`` (100 iterations, tolerance 0.05,
4 pyramid levels), which ``opencv-python-headless`` does not ship; this is a point-to-plane ICP with
the same inputs, gating and rejection, written with numpy and scipy's KD-tree.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..geometry.transforms import twist_to_T

MIN_POINTS = 1000
MAX_DEPTH_DIFF = 0.1       # m, mask rule
DEPTH_RANGE = (0.2, 5.0)   # m, target points
MAX_RESIDUAL = 0.05        # m, rejection
N_ITERATIONS = 100
N_LEVELS = 4
TOLERANCE = 0.05           # relative change of the residual that stops a level


@dataclasses.dataclass
class ICPResult:
    """Outcome of one refinement: ``TCO`` [4, 4] (the input when rejected), ``accepted``, ``residual`` (m),
    ``n_points`` (source, target), ``reason`` (None, or why the input pose was kept)."""

    TCO: np.ndarray
    accepted: bool
    residual: float
    n_points: tuple[int, int]
    reason: str | None = None


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Camera-frame points [N, 3] of the masked pixels of a depth map [H, W] (metres)."""
    v, u = np.nonzero(mask)
    z = depth[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack((x, y, z), axis=-1)


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W, 3] unit normals of a depth map (smoothed, from neighbouring back-projected points)."""
    import cv2
    filled = depth.astype(np.float32).copy()
    invalid = (filled <= 0).astype(np.uint8)
    if invalid.any():
        filled = cv2.inpaint(filled, invalid, 3, cv2.INPAINT_NS)
    filled = cv2.GaussianBlur(filled, (0, 0), 2.0)
    H, W = filled.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    pts = np.stack(((u - K[0, 2]) * filled / K[0, 0], (v - K[1, 2]) * filled / K[1, 1], filled), -1)
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    n = np.cross(du, dv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True).clip(1e-12)
    # Orient towards the camera.
    flip = (n * pts).sum(-1) > 0
    n[flip] *= -1
    return n


def _point_to_plane_step(src: np.ndarray, dst: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Small-angle least-squares rigid motion [4, 4] moving src onto the planes (dst, normals)."""
    A = np.concatenate((np.cross(src, normals), normals), axis=1)          # [N, 6]
    b = ((dst - src) * normals).sum(-1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return twist_to_T(x[None])[0]


def register(src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray) -> tuple[np.ndarray, float]:
    """Coarse-to-fine point-to-plane ICP: transform [4, 4] moving src [N, 3] onto dst [M, 3], residual (m)."""
    tree = cKDTree(dst)
    T = np.eye(4)
    residual = np.inf
    rng = np.random.RandomState(0)
    for level in reversed(range(N_LEVELS)):
        step = 2 ** level
        sub = src[rng.permutation(len(src))[:: step]] if step > 1 else src
        previous = np.inf
        for _ in range(N_ITERATIONS):
            moved = sub @ T[:3, :3].T + T[:3, 3]
            dist, idx = tree.query(moved)
            keep = dist < np.percentile(dist, 90) + 1e-9           # drop the worst matches (picky ICP)
            if keep.sum() < 6:
                break
            T = _point_to_plane_step(moved[keep], dst[idx[keep]], dst_normals[idx[keep]]) @ T
            residual = float(np.abs(((moved[keep] - dst[idx[keep]]) * dst_normals[idx[keep]]).sum(-1)).mean())
            if np.isfinite(previous) and abs(previous - residual) <= TOLERANCE * previous:
                break
            previous = residual
    return T, residual


def refine_pose_icp(TCO: np.ndarray, depth_measured: np.ndarray, depth_rendered: np.ndarray, K: np.ndarray
                    ) -> ICPResult:
    """One ICP refinement of an object pose.

    Args:
        TCO: [4, 4] pose (metres). depth_measured: [H, W] metres (0 = missing).
        depth_rendered: [H, W] metres of the object rendered at TCO with K. K: [3, 3].

    Returns:
        :class:`ICPResult`.
    """
    TCO = np.asarray(TCO, dtype=np.float64)
    mask = (depth_measured > 0) & (depth_rendered > 0) & (np.abs(depth_measured - depth_rendered) <= MAX_DEPTH_DIFF)
    target_mask = mask & (depth_measured > DEPTH_RANGE[0]) & (depth_measured < DEPTH_RANGE[1])
    n_src, n_dst = int(mask.sum()), int(target_mask.sum())
    if n_src < MIN_POINTS or n_dst < MIN_POINTS:
        return ICPResult(TCO, False, float("nan"), (n_src, n_dst), f"too few points ({n_src}, {n_dst} < {MIN_POINTS})")
    src = backproject(depth_rendered, K, mask)
    dst = backproject(depth_measured, K, target_mask)
    normals = depth_normals(depth_measured, K)[target_mask]
    shift = dst.mean(0) - src.mean(0)
    T_shift = np.eye(4)
    T_shift[:3, 3] = shift
    T_icp, residual = register(src + shift, dst, normals)
    if not np.isfinite(residual) or residual < 0 or residual > MAX_RESIDUAL:
        return ICPResult(TCO, False, residual, (n_src, n_dst), f"residual {residual:.4f} m rejected")
    return ICPResult(T_icp @ T_shift @ TCO, True, residual, (n_src, n_dst))


def refine_poses_icp(TCO: torch.Tensor, labels, depth: np.ndarray, K: np.ndarray, renderer) -> list[ICPResult]:
    """ICP for several objects of one image: TCO [B, 4, 4], depth [H, W] metres, K [3, 3]."""
    H, W = depth.shape
    rendered = renderer.render_depth(list(labels), TCO.float(), torch.as_tensor(K, dtype=torch.float32)[None]
                                     .expand(len(labels), 3, 3), (H, W))[:, 0].numpy()
    return [refine_pose_icp(TCO[i].double().numpy(), depth, rendered[i], np.asarray(K, np.float64))
            for i in range(len(labels))]
