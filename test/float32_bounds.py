"""Tolerances of the golden comparisons, derived from float32 arithmetic instead of from one set of numbers.

Standard rounding-error analysis: an operation rounds to within u = 2^-24 relative (half an ulp; numpy's
``finfo(float32).eps`` is 2u), and a result that took k roundings on its longest path is within γ_k = k·u
relative to the largest magnitude that entered it. Our code and the official code both round, each in its
own order, so the bound of a difference is the sum of two such bounds (``IMPLEMENTATIONS``). Every
tolerance below is such a bound, computed from the magnitudes of the golden inputs themselves, so it holds
for any golden set made by the same script (other poses, images, objects).
"""
from __future__ import annotations

import numpy as np

UNIT_ROUNDOFF = float(np.finfo(np.float32).eps) / 2     # u = 2^-24
IMPLEMENTATIONS = 2                                      # ours and the official code, rounding independently


def gamma(k: int) -> float:
    """Relative bound of k float32 roundings, for both implementations."""
    return IMPLEMENTATIONS * k * UNIT_ROUNDOFF


# Roundings on the longest path of each computation:
NORMALIZE_T_OPS = 12   # 6D Gram-Schmidt: dot (3), scale, subtract, two norms (3 + sqrt + div), cross (2)
PROJECT_OPS = 9        # P = K @ [R|t] (2), P @ X (4), clamp, divide (1), + the input pose's rounding (1)


def rotation_tol() -> float:
    """Entries of a re-orthonormalised rotation (magnitude <= 1): γ of the Gram-Schmidt."""
    return gamma(NORMALIZE_T_OPS)


def projection_tol(points: np.ndarray, TCO: np.ndarray, K: np.ndarray, pose_tol: np.ndarray | None = None
                   ) -> np.ndarray:
    """[B] bound (pixels) on u, v of projected object points, and on the boxes of their min / max.

    Args:
        points: [N, 3] or [B, N, 3] object points; TCO: [B, 4, 4]; K: [3, 3] or [B, 3, 3] (float64 views
            of the golden inputs).

    The numerator fx·x + cx·z of a point is a sum whose terms are bounded by fx·|x| + cx·|z| (same in v);
    divided by z, its rounding is γ·(fx·|x| + cx·z) / z. The pose's own difference between the two codes
    (``pose_tol`` [B, 4, 4]; default: the rotation's Gram-Schmidt rounding ``rotation_tol``) moves a point
    by up to Σ|ΔR|·|X| + |Δt| in the camera frame, i.e. by fx times that over z pixels (twice: the
    projection divides by a z that moved too).
    """
    TCO = np.asarray(TCO, np.float64)
    points = np.broadcast_to(np.asarray(points, np.float64), (len(TCO),) + np.shape(points)[-2:])
    points = np.concatenate((points, np.zeros((len(TCO), 1, 3))), 1)   # the origin: the crop centre
    K = np.broadcast_to(np.asarray(K, np.float64), (len(TCO), 3, 3))
    cam = np.einsum("bij,bnj->bni", TCO[:, :3, :3], points) + TCO[:, None, :3, 3]
    z = np.maximum(cam[..., 2], 0.1)                                      # project_points clamps z >= 0.1
    f = np.maximum(K[:, 0, 0], K[:, 1, 1])[:, None]
    c = np.maximum(np.abs(K[:, 0, 2]), np.abs(K[:, 1, 2]))[:, None]
    magnitude = (f * (np.abs(cam[..., 0]) + np.abs(cam[..., 1])) + c * np.abs(cam[..., 2])) / z
    if pose_tol is None:
        pose_tol = np.zeros((len(TCO), 4, 4))
        pose_tol[:, :3, :3] = rotation_tol()
    motion = np.einsum("bij,bnj->bni", pose_tol[:, :3, :3], np.abs(points)) + pose_tol[:, None, :3, 3]
    pose_motion = 2 * f * motion.max(-1) / z
    return (gamma(PROJECT_OPS) * magnitude + pose_motion).max(axis=1)


def crop_box_tol(uv_tol: np.ndarray, boxes_crop: np.ndarray, aspect: float = 4 / 3, margin: float = 1.4
                 ) -> np.ndarray:
    """[B] bound (pixels) on crop boxes built from a centre and a box, both within ``uv_tol`` [B].

    xdist = max |edge − centre| is within 2·uv_tol; width = 2·margin·max(xdist, aspect·ydist) within
    2·margin·aspect·2·uv_tol; a corner = centre ± width / 2 within uv_tol + margin·aspect·2·uv_tol, plus the
    rounding of these few operations (γ_4) at the corner's magnitude.
    """
    magnitude = np.abs(boxes_crop).max(axis=1) + (boxes_crop[:, 2] - boxes_crop[:, 0])
    return uv_tol * (1 + 2 * margin * aspect) + gamma(4) * magnitude


def K_crop_tol(K: np.ndarray, boxes_crop: np.ndarray, box_tol: np.ndarray, crop_hw=(240, 320)) -> np.ndarray:
    """[B, 3, 3] bound on the crop intrinsics of crop boxes known within ``box_tol`` [B] pixels.

    With cw = x2 − x1 (within 2·box_tol), sx = W / cw (relative 2·box_tol / cw), cj = (x1 + x2) / 2 (within
    box_tol): fx' = sx·fx within fx'·(2·box_tol / cw) and cx' = (W − 1)/2 + sx·(cx − cj) within
    sx·box_tol + |sx·(cx − cj)|·(2·box_tol / cw); plus γ_4 of the terms' magnitudes. Same along y.
    """
    K = np.broadcast_to(np.asarray(K, np.float64), (len(boxes_crop), 3, 3))
    H, W = min(crop_hw), max(crop_hw)
    out = np.zeros((len(boxes_crop), 3, 3))
    for axis, (lo, hi, size) in enumerate(((0, 2, W), (1, 3, H))):
        width = boxes_crop[:, hi] - boxes_crop[:, lo]
        centre = (boxes_crop[:, hi] + boxes_crop[:, lo]) / 2
        scale = size / width
        rel = 2 * box_tol / width
        f_new = scale * K[:, axis, axis]
        shift = scale * (K[:, axis, 2] - centre)
        out[:, axis, axis] = f_new * rel + gamma(4) * f_new
        out[:, axis, 2] = scale * box_tol + np.abs(shift) * rel + gamma(4) * ((size - 1) / 2 + np.abs(shift))
    return out


def roi_align_tol(images: np.ndarray, boxes: np.ndarray, box_tol: np.ndarray | float = 0.0) -> float:
    """Bound on RoI-align crops (torchvision ``roi_align(aligned=False, sampling_ratio=4)``).

    Each output is the mean of 4×4 bilinear samples, i.e. a weighted sum of 64 pixel values with weights
    summing to 1: its accumulation error is γ_64 × the largest value. A sample position is
    x1 + (i + (k + 0.5)/4)·(x2 − x1)/n, rounded (4 operations) in float32 by the official code only (ours
    is float64): an error 4u·|position| (+ box_tol where the boxes themselves differ) moves a bilinear
    sample by at most the largest difference between neighbouring pixels times that distance.
    """
    images = np.asarray(images, np.float64)
    steps = [np.abs(np.diff(images, axis=a)).max() for a in (-1, -2)]
    largest = float(np.abs(images).max())
    position = 4 * UNIT_ROUNDOFF * float(np.abs(boxes).max()) + float(np.max(box_tol))
    return gamma(64) * largest + max(steps) * position


def autodepth_tol(boxes: np.ndarray, points: np.ndarray, K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """[B, 3] bound on the translation of the auto-depth initialisation (the rotation is copied).

    z = (fx·ΔX / bw + fy·ΔY / bh) / 2 with ΔX the x extent of R·p + t_guess (t_guess at z = 1): the
    rotated points take γ_3 at their magnitude m = max|p| + |t_guess|, the extent one more rounding,
    bw = x2 − x1 + 1 two roundings at the box's magnitude, then a product, a division and a sum: z within
    γ_3·m / ΔX + γ_2·max|box| / bw + γ_4 relative (the worse axis). x = (c − cx)·z / fx with c the box
    centre: within γ_3·(|c| + |cx|)·z / fx + |x|·(relative error of z).
    """
    boxes = np.asarray(boxes, np.float64)
    K = np.broadcast_to(np.asarray(K, np.float64), (len(boxes), 3, 3))
    points = np.broadcast_to(np.asarray(points, np.float64), (len(boxes),) + np.shape(points)[-2:])
    f = np.stack((K[:, 0, 0], K[:, 1, 1]), -1)
    c0 = np.stack((K[:, 0, 2], K[:, 1, 2]), -1)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    t_guess = np.concatenate(((centre - c0) / f, np.ones((len(boxes), 1))), -1)
    pts = np.einsum("bij,bnj->bni", np.asarray(R, np.float64), points) + t_guess[:, None]
    extent = pts[..., :2].max(1) - pts[..., :2].min(1)
    box_size = boxes[:, 2:] - boxes[:, :2] + 1
    magnitude = np.abs(points).max(axis=(1, 2))[:, None] * np.sqrt(3) + np.abs(t_guess[:, :2]) + 1
    rel_z = (gamma(4) * magnitude / extent + gamma(2) * np.abs(boxes).max(1, keepdims=True) / box_size
             + gamma(4)).max(1)
    z = (f * extent / box_size).sum(-1) / 2
    xy = (centre - c0) * z[:, None] / f
    xy_tol = gamma(3) * (np.abs(centre) + np.abs(c0)) * z[:, None] / f + np.abs(xy) * rel_z[:, None]
    return np.concatenate((xy_tol, (z * rel_z)[:, None]), -1)


def pose_update_tol(TCO_in: np.ndarray, K_crop: np.ndarray, net_out: np.ndarray, tCR: np.ndarray) -> np.ndarray:
    """[B, 4, 4] bound on the refiner pose update (``pose_update_with_reference_point``).

    R' = dR·R: each entry a 3-term dot product of unit-bounded factors, γ_3, plus the two factors' own
    Gram-Schmidt rounding (3·rotation_tol each). z' = vz·z: γ_1; x' = (vx / fx + x / z)·z': γ_5 at the
    magnitude (|vx / fx| + |x / z|)·|z'|; the term dR·(t − tCR): γ_4 + 3·rotation_tol at Σ|t − tCR|, and
    the final sum γ_1 at |t'|.
    """
    TCO_in, net_out, tCR = (np.asarray(a, np.float64) for a in (TCO_in, net_out, tCR))
    K_crop = np.asarray(K_crop, np.float64)
    B = len(TCO_in)
    out = np.zeros((B, 4, 4))
    out[:, :3, :3] = gamma(3) + 6 * rotation_tol()
    z_new = net_out[:, 8] * tCR[:, 2]
    f = np.stack((K_crop[:, 0, 0], K_crop[:, 1, 1]), -1)
    m_xy = (np.abs(net_out[:, 6:8] / f) + np.abs(tCR[:, :2] / tCR[:, 2:3])) * np.abs(z_new)[:, None]
    lever = np.abs(TCO_in[:, :3, 3] - tCR).sum(-1)
    m = np.concatenate((gamma(5) * m_xy, gamma(1) * np.abs(z_new)[:, None]), -1)
    t_new_mag = np.concatenate((m_xy, np.abs(z_new)[:, None]), -1) + lever[:, None]
    out[:, :3, 3] = m + (gamma(4) + 3 * rotation_tol()) * lever[:, None] + gamma(1) * t_new_mag
    return out


LOOK_AT_OPS = 12   # Panda3D lookAt in float32: two normalisations (3 + sqrt + divide each) and two cross products


def view_cameras_tol(TC0_CV: np.ndarray) -> np.ndarray:
    """[..., 4, 4] bound on the refiner view cameras: ours are float64, the official ones Panda3D's float32
    (one implementation rounding): rotations within LOOK_AT_OPS·u, eyes (offset × |anchor|, a norm and a
    product more) within (LOOK_AT_OPS + 5)·u of their magnitude."""
    TC0_CV = np.asarray(TC0_CV, np.float64)
    out = np.zeros_like(TC0_CV)
    out[..., :3, :3] = LOOK_AT_OPS * UNIT_ROUNDOFF
    eye = np.abs(TC0_CV[..., :3, 3]).max(-1, keepdims=True)
    out[..., :3, 3] = (LOOK_AT_OPS + 5) * UNIT_ROUNDOFF * np.maximum(eye, 1e-30)
    return out


def multiview_poses_tol(TC0_CV: np.ndarray, TCO: np.ndarray) -> np.ndarray:
    """[B, V, 4, 4] bound on TCV_O = inv(TC0_CV) @ TCO in float32 (both codes cast the cameras to float32).

    inv(T) = [Rᵀ | −Rᵀ t] takes γ_3 at |Rᵀ|·|t| in its translation; the product γ_4 at |inv|·|TCO|; the
    cameras' own difference (``view_cameras_tol`` + one cast rounding) propagates through both.
    """
    TC0_CV = np.asarray(TC0_CV, np.float64)
    TCO = np.asarray(TCO, np.float64)[:, None]
    R, t = TC0_CV[..., :3, :3], TC0_CV[..., :3, 3:]
    inv = np.zeros_like(TC0_CV)
    inv[..., :3, :3] = np.swapaxes(R, -1, -2)
    inv[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    inv[..., 3, 3] = 1
    cam_tol = view_cameras_tol(TC0_CV) + UNIT_ROUNDOFF * np.abs(TC0_CV)
    d_inv = np.zeros_like(TC0_CV)
    d_inv[..., :3, :3] = np.swapaxes(cam_tol[..., :3, :3], -1, -2)
    d_inv[..., :3, 3:] = (np.swapaxes(cam_tol[..., :3, :3], -1, -2) @ np.abs(t)
                          + np.abs(np.swapaxes(R, -1, -2)) @ cam_tol[..., :3, 3:]
                          + gamma(3) * np.abs(np.swapaxes(R, -1, -2)) @ np.abs(t))
    return d_inv @ np.abs(TCO) + gamma(4) * (np.abs(inv) @ np.abs(TCO))
