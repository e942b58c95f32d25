"""Point-to-plane ICP of sparse model points onto a depth image, for a batch of objects at once.

The source of object ``b`` is a set of its surface points with normals in the camera frame ``[B, P, 3]``
(the points of its nearest viewpoint, :mod:`.sparse_viewpoints`); the target is the observed depth image
itself, with projective data association (each point is matched with the observed point on its own pixel,
as in KinectFusion), so no KD-tree is built and no normals are estimated from noisy depth. Each
iteration projects the moved points, reads the observed depth under them, keeps the pairs whose depth gap
is inside a gate shrinking over the iterations (occluders in front and background behind fall out), and
takes one Gauss-Newton step of the Huber-weighted point-to-plane error per object: all objects in one set
of batched array operations. Written here because no library does batched point-to-plane ICP
against a depth image with per-object gates (Open3D registers one point cloud pair at a time).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ..geometry.depth import depth_under_points
from ..geometry.transforms import twist_to_T

MIN_MATCHES = 30
MIN_ITERATIONS = 3             # before a negligible step may end an object's iterations
CONVERGED_RAD = 1e-3           # a step below this rotation (~0.06°) and ...
CONVERGED_M = 3e-4             # ... this translation (0.3 mm) is negligible
MAX_STEP_RAD = math.radians(10.0)   # largest rotation of one Gauss-Newton step
NORMAL_STEP_PX = 2             # pixel step of the observed surface normal's finite differences
DAMPING = 1e-6                 # Levenberg-Marquardt damping, relative to the mean eigenvalue of the normal equations
NORMAL_MIN_COS = 0.7            # a match whose observed surface normal is further than ~45° from the model normal is dropped


def _observed_normal_agrees(u: np.ndarray, v: np.ndarray, o: np.ndarray, n: np.ndarray, depth: np.ndarray,
                            K: np.ndarray) -> np.ndarray:
    """[B, N] bool: the observed surface at pixels (u, v) [B, N] (depth ``o``), its normal from the depth
    NORMAL_STEP_PX to the right and below, faces like the model normal ``n`` [B, N, 3] (cosine ≥
    NORMAL_MIN_COS); True where the neighbours have no depth (no evidence against).

    Written out per component (no stacked [B, N, 3] arrays): this runs at every ICP iteration."""
    H, W = depth.shape
    s = NORMAL_STEP_PX
    ur, vd = np.minimum(u + s, W - 1), np.minimum(v + s, H - 1)
    o_r, o_d = depth[v, ur].astype(np.float64), depth[vd, u].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y = (u - cx) / fx, (v - cy) / fy
    # a = (point below) − (point), b = (point to the right) − (point); m = a × b faces the camera.
    ax, ay, az = x * (o_d - o), ((vd - cy) * o_d - (v - cy) * o) / fy, o_d - o
    bx, by, bz = ((ur - cx) * o_r - (u - cx) * o) / fx, y * (o_r - o), o_r - o
    mx, my, mz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    dot = mx * n[..., 0] + my * n[..., 1] + mz * n[..., 2]
    norm2 = mx * mx + my * my + mz * mz
    known = (o_r > 0) & (o_d > 0) & (norm2 > 0)        # depth readers have set invalid values to 0 or NaN
    known &= np.isfinite(norm2)
    agrees = (dot > 0) & (dot * dot >= (NORMAL_MIN_COS * NORMAL_MIN_COS) * norm2)
    return ~known | agrees


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis of [..., 3] arrays (np.cross costs more in axis handling than in work)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), -1)


@dataclasses.dataclass
class BatchedAlignResult:
    """``T`` [B, 4, 4] float64 camera-frame motions found (new TCO = T @ TCO), ``n_matches`` [B] of each
    object's last iteration, ``iterations`` run (the batch stops when every object converged or ran out of
    matches)."""

    T: torch.Tensor
    n_matches: torch.Tensor
    iterations: int


def align_points_to_depth(points: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor, depth: torch.Tensor,
                          K: torch.Tensor, gate_start: torch.Tensor | float, gate_end: float,
                          n_iterations: int = 15, huber: float | None = None) -> BatchedAlignResult:
    """Point-to-plane ICP of B point sets onto one depth image (module docstring).

    Args:
        points: [B, P, 3] camera frame (metres), at the poses to refine; normals: [B, P, 3] unit;
            valid: [B, P] bool (padding and unused points False).
        depth: [H, W] observed depth (metres, 0 / NaN = missing); K: [3, 3].
        gate_start: largest |observed − point| depth gap (m) of a match at the first iteration, a float or
            [B]; it shrinks geometrically to ``gate_end`` at the last one.
        n_iterations: Gauss-Newton steps (fewer for an object whose step after the third is negligible).
        huber: Huber threshold of the residual (m); default gate / 3 at each iteration.

    Returns:
        :class:`BatchedAlignResult`; an object with fewer than ``MIN_MATCHES`` matches stops moving.
    """
    assert points.shape[-1] == 3 and normals.shape == points.shape and valid.shape == points.shape[:2], \
        f"points / normals must be [B, P, 3] and valid [B, P], got {points.shape}, {normals.shape}, {valid.shape}"
    # numpy: for a few thousand points the per-operation cost of torch would dominate.
    p0, n0 = points.double().numpy(), normals.double().numpy()
    use = valid.numpy()
    depth_np, K_np = depth.numpy(), K.double().numpy()
    B = p0.shape[0]
    start = np.broadcast_to(np.asarray(gate_start.numpy() if torch.is_tensor(gate_start) else gate_start,
                                       dtype=np.float64), (B,))
    end = max(float(gate_end), 1e-4)
    steps = max(1, int(n_iterations))
    frac = np.linspace(0, 1, steps) if steps > 1 else np.zeros(1)
    gates = start[None] * (end / start)[None] ** frac[:, None]                 # [iterations, B]
    T = np.tile(np.eye(4), (B, 1, 1))
    running = np.ones(B, bool)
    n_matches = np.zeros(B, np.int64)
    fx, fy, cx, cy = K_np[0, 0], K_np[1, 1], K_np[0, 2], K_np[1, 2]
    eye6 = np.eye(6)
    it = 0
    for it in range(1, steps + 1):
        gate = gates[it - 1]
        R, t = T[:, :3, :3], T[:, :3, 3]
        p = p0 @ R.transpose(0, 2, 1) + t[:, None]
        n = n0 @ R.transpose(0, 2, 1)
        o, u, v, _ = depth_under_points(p, depth_np, K_np)
        match = use & (o > 0) & (np.abs(o - p[..., 2]) < gate[:, None])
        match &= _observed_normal_agrees(u, v, o, n, depth_np, K_np)
        counts = match.sum(1)
        n_matches = np.where(running, counts, n_matches)
        running &= counts >= MIN_MATCHES
        if not running.any():
            break
        q = np.stack(((u - cx) * o / fx, (v - cy) * o / fy, o), -1)
        r = ((q - p) * n).sum(-1)
        delta = (gate / 3 if huber is None else np.full_like(gate, huber))[:, None]
        wgt = np.where(np.abs(r) <= delta, 1.0, delta / np.maximum(np.abs(r), 1e-12)) * match
        # Rotation about the matched points' centroid: well conditioned, unlike about the camera centre.
        c = (p * match[..., None]).sum(1) / np.maximum(counts, 1)[:, None]
        A = np.concatenate((_cross(p - c[:, None], n), n), -1)                   # [B, P, 6]
        Aw = A * wgt[..., None]
        AtA = Aw.transpose(0, 2, 1) @ A
        Atb = (Aw * r[..., None]).sum(1)
        damping = DAMPING * np.trace(AtA, axis1=1, axis2=2) / 6 + 1e-12        # weak directions do not run away
        system = AtA + (damping + ~running)[:, None, None] * eye6
        x = np.linalg.solve(system, Atb[..., None])[..., 0] * running[:, None]
        # At most one gate of translation and MAX_STEP_RAD of rotation per step.
        rot, move = np.sqrt((x[:, :3] ** 2).sum(1)), np.sqrt((x[:, 3:] ** 2).sum(1))
        scale = np.minimum(1.0, np.minimum(gate / np.maximum(move, 1e-12), MAX_STEP_RAD / np.maximum(rot, 1e-12)))
        x, rot, move = x * scale[:, None], rot * scale, move * scale
        step = twist_to_T(x)
        step[:, :3, 3] += c - (step[:, :3, :3] @ c[:, :, None])[:, :, 0]
        T = step @ T
        if it >= MIN_ITERATIONS:
            running &= ~((rot < CONVERGED_RAD) & (move < CONVERGED_M))
            if not running.any():
                break
    return BatchedAlignResult(T=torch.from_numpy(T), n_matches=torch.from_numpy(n_matches), iterations=it)
