"""Point-to-plane ICP of a rendered object surface onto an observed depth image, with projective data
association (each surface point is matched with the observed point on its own pixel, as in KinectFusion).

The source is the object rendered at the current pose (points and normals from the rendered depth, so
the normals are the mesh's, free of sensor noise); the target is the observed depth image itself, so no
KD-tree is built and no normals are estimated from noisy depth. Each iteration projects the moved
points, reads the observed depth under them, keeps the pairs whose depth gap is inside a gate that
shrinks over the iterations (occluders and background fall out), and takes one Gauss-Newton step of the
Huber-weighted point-to-plane error. Cheap (a few thousand points, no render per iteration) and
accurate from a nearby start: the tracking step of the ``geometric`` model and the refinement of its
coarse hypotheses. :mod:`.icp` is the official ICP refiner of the ``-icp`` models.
"""
from __future__ import annotations

import dataclasses

import numpy as np

MAX_SOURCE_POINTS = 2000
MIN_MATCHES = 30
MIN_ITERATIONS = 3             # before a negligible step may end the iterations early
CONVERGED_RAD = 2e-4           # a step below this rotation (~0.01°) and ...
CONVERGED_M = 1e-4             # ... this translation (0.1 mm) is negligible
MAX_STEP_RAD = np.radians(10.0)   # largest rotation of one Gauss-Newton step
NORMAL_MAX_DEPTH_STEP = 0.02   # m between the two neighbours of a pixel: larger is a depth edge (no normal)


@dataclasses.dataclass
class SurfaceSamples:
    """Rendered surface of one object: ``points`` [N, 3] camera frame (metres), ``normals`` [N, 3] unit,
    pointing at the camera (0 where unknown), ``has_normal`` [N] bool."""

    points: np.ndarray
    normals: np.ndarray
    has_normal: np.ndarray

    def moved(self, T: np.ndarray) -> "SurfaceSamples":
        """The samples after a rigid motion T [4, 4] of the camera frame."""
        return SurfaceSamples(self.points @ T[:3, :3].T + T[:3, 3], self.normals @ T[:3, :3].T, self.has_normal)


@dataclasses.dataclass
class AlignResult:
    """``T`` [4, 4] camera-frame motion found (new TCO = T @ TCO), ``n_matches`` of the last iteration,
    ``rms`` point-to-plane residual there (m), ``iterations`` run."""

    T: np.ndarray
    n_matches: int
    rms: float
    iterations: int


def surface_from_depth(depth: np.ndarray, K: np.ndarray) -> SurfaceSamples:
    """Back-project a rendered depth map [h, w] (metres, 0 = background) seen with K [3, 3]; normals from
    the two neighbours of each pixel along u and v (none across depth edges or the silhouette)."""
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    pad = np.pad(depth, 1)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    points = np.stack(((u - cx) * z / fx, (v - cy) * z / fy, z), -1)
    zl, zr = pad[v + 1, u].astype(np.float64), pad[v + 1, u + 2].astype(np.float64)
    zu, zd = pad[v, u + 1].astype(np.float64), pad[v + 2, u + 1].astype(np.float64)
    ok = ((zl > 0) & (zr > 0) & (zu > 0) & (zd > 0)
          & (np.abs(zr - zl) < NORMAL_MAX_DEPTH_STEP) & (np.abs(zd - zu) < NORMAL_MAX_DEPTH_STEP))
    # Tangents: differences of the back-projected neighbours along u and along v.
    du = np.stack((((u + 1 - cx) * zr - (u - 1 - cx) * zl) / fx, (v - cy) * (zr - zl) / fy, zr - zl), -1)
    dv = np.stack(((u - cx) * (zd - zu) / fx, ((v + 1 - cy) * zd - (v - 1 - cy) * zu) / fy, zd - zu), -1)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok &= norm[:, 0] > 1e-12
    n = np.where(ok[:, None], n / np.maximum(norm, 1e-12), 0.0)
    n = np.where(((n * points).sum(-1) > 0)[:, None], -n, n)          # towards the camera
    return SurfaceSamples(points, n, ok)


def observed_at(points: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observed depth under each camera-frame point [N, 3]: (depth [N] metres, 0 where the point is behind
    the camera, outside the image or unmeasured — 0, NaN, inf or negative in ``depth``; pixel u [N] and
    v [N], int, clipped to the image)."""
    H, W = depth.shape
    z = points[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * points[:, 0] / zs + K[0, 2])
    v = np.rint(K[1, 1] * points[:, 1] / zs + K[1, 2])
    inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u = np.clip(u, 0, W - 1).astype(np.int64)
    v = np.clip(v, 0, H - 1).astype(np.int64)
    o = depth[v, u].astype(np.float64)
    return np.where(inside & np.isfinite(o) & (o > 0), o, 0.0), u, v


def _twist_to_T(x: np.ndarray) -> np.ndarray:
    """[4, 4] rigid motion of a small twist (wx, wy, wz, tx, ty, tz) (rotation by Rodrigues' formula)."""
    w, t = x[:3], x[3:]
    theta = float(np.linalg.norm(w))
    Wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if theta < 1e-12:
        R = np.eye(3) + Wx
    else:
        R = np.eye(3) + np.sin(theta) / theta * Wx + (1 - np.cos(theta)) / theta ** 2 * Wx @ Wx
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def align_to_depth(samples: SurfaceSamples, depth: np.ndarray, K: np.ndarray, gate_start: float,
                   gate_end: float, n_iterations: int = 15, huber: float | None = None) -> AlignResult:
    """Point-to-plane ICP of rendered surface samples onto an observed depth image.

    Args:
        samples: the rendered surface (camera frame, at the pose to refine).
        depth: [H, W] observed depth (metres, 0 = missing); K: [3, 3] of that image.
        gate_start, gate_end: largest |observed − point| depth gap (m) of a match, shrinking
            geometrically from the first to the last iteration.
        n_iterations: Gauss-Newton steps (fewer when a step after the third is negligible).
        huber: Huber threshold of the residual (m); default gate / 3 at each iteration.

    Returns:
        :class:`AlignResult` (T = identity when too few matches).
    """
    use = np.flatnonzero(samples.has_normal)
    if len(use) > MAX_SOURCE_POINTS:
        use = use[np.linspace(0, len(use) - 1, MAX_SOURCE_POINTS).astype(np.int64)]
    p0, n0 = samples.points[use], samples.normals[use]
    T = np.eye(4)
    n_matches, rms, it = 0, float("nan"), 0
    gates = np.geomspace(gate_start, max(gate_end, 1e-4), max(1, n_iterations))
    for it, gate in enumerate(gates, start=1):
        p = p0 @ T[:3, :3].T + T[:3, 3]
        n = n0 @ T[:3, :3].T
        o, u, v = observed_at(p, depth, K)
        match = (o > 0) & (np.abs(o - p[:, 2]) < gate)
        n_matches = int(match.sum())
        if n_matches < MIN_MATCHES:
            break
        pm, nm = p[match], n[match]
        q = np.stack(((u[match] - K[0, 2]) * o[match] / K[0, 0], (v[match] - K[1, 2]) * o[match] / K[1, 1],
                      o[match]), -1)
        r = ((q - pm) * nm).sum(-1)
        delta = huber if huber is not None else gate / 3
        wgt = np.where(np.abs(r) <= delta, 1.0, delta / np.maximum(np.abs(r), 1e-12))
        # Rotation about the matched points' centroid: well conditioned, unlike about the camera centre.
        c = pm.mean(0)
        A = np.concatenate((np.cross(pm - c, nm), nm), 1)
        AtA = (A * wgt[:, None]).T @ A
        Atb = (A * wgt[:, None]).T @ r
        damping = 1e-6 * np.trace(AtA) / 6 + 1e-12      # weakly constrained directions do not run away
        try:
            x = np.linalg.solve(AtA + damping * np.eye(6), Atb)
        except np.linalg.LinAlgError:
            break
        # At most one gate of translation and MAX_STEP_RAD of rotation per step.
        scale = min(1.0, gate / max(float(np.linalg.norm(x[3:])), 1e-12),
                    MAX_STEP_RAD / max(float(np.linalg.norm(x[:3])), 1e-12))
        x = x * scale
        rms = float(np.sqrt(np.mean(r ** 2)))
        step = _twist_to_T(x)
        step[:3, 3] += c - step[:3, :3] @ c
        T = step @ T
        if it >= MIN_ITERATIONS and np.linalg.norm(x[:3]) < CONVERGED_RAD and np.linalg.norm(x[3:]) < CONVERGED_M:
            break
    return AlignResult(T=T, n_matches=n_matches, rms=rms, iterations=it)
