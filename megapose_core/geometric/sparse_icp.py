"""Point-to-plane ICP of sparse model points onto a depth image, for a batch of objects at once.

The source of object ``b`` is a set of its surface points with normals in the camera frame ``[B, P, 3]``
(the points of its nearest viewpoint, :mod:`.sparse_viewpoints`); the target is the observed depth image
itself, with projective data association (each point is matched with the observed point on its own pixel,
as in KinectFusion), so no KD-tree is built and no normals are estimated from noisy depth. Each
iteration projects the moved points, reads the observed depth under them, keeps the pairs whose depth gap
is inside a gate shrinking over the iterations (occluders in front and background behind fall out), and
takes one Gauss-Newton step of the Huber-weighted point-to-plane error per object: all objects in one set
of the compiled loop of :func:`.kernels.align_points` (a few hundred points per object: numpy's per-call
cost, not the arithmetic, is what a batch of small arrays spends its time on). Written here because no library does batched point-to-plane ICP
against a depth image with per-object gates (Open3D registers one point cloud pair at a time).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from . import kernels

MIN_MATCHES = 30
MIN_ITERATIONS = 3             # before a negligible step may end an object's iterations
CONVERGED_RAD = 1e-3           # a step below this rotation (~0.06°) and ...
CONVERGED_M = 3e-4             # ... this translation (0.3 mm) is negligible
MAX_STEP_RAD = math.radians(10.0)   # largest rotation of one Gauss-Newton step
NORMAL_STEP_PX = 2             # pixel step of the observed surface normal's finite differences
DAMPING = 1e-6                 # Levenberg-Marquardt damping, relative to the mean eigenvalue of the normal equations
NORMAL_MIN_COS = 0.7            # a match whose observed surface normal is further than ~45° from the model normal is dropped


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
    p0 = np.ascontiguousarray(points.numpy(), dtype=np.float64)
    n0 = np.ascontiguousarray(normals.numpy(), dtype=np.float64)
    B = p0.shape[0]
    start = np.broadcast_to(np.asarray(gate_start.numpy() if torch.is_tensor(gate_start) else gate_start,
                                       dtype=np.float64), (B,))
    end = max(float(gate_end), 1e-4)
    steps = max(1, int(n_iterations))
    frac = np.linspace(0, 1, steps) if steps > 1 else np.zeros(1)
    gates = np.ascontiguousarray(start[None] * (end / start)[None] ** frac[:, None])        # [iterations, B]
    T = np.zeros((B, 4, 4))
    n_matches = np.zeros(B, np.int64)
    last = np.zeros(B, np.int64)
    kernels.align_points(p0, n0, np.ascontiguousarray(valid.numpy()), np.ascontiguousarray(depth.numpy(), dtype=np.float32),
                         np.ascontiguousarray(K.double().numpy().reshape(3, 3)), gates,
                         -1.0 if huber is None else float(huber), MIN_MATCHES, MIN_ITERATIONS, CONVERGED_RAD,
                         CONVERGED_M, MAX_STEP_RAD, NORMAL_STEP_PX, NORMAL_MIN_COS, DAMPING, T, n_matches, last)
    return BatchedAlignResult(T=torch.from_numpy(T), n_matches=torch.from_numpy(n_matches),
                              iterations=int(last.max()) if B else 0)
