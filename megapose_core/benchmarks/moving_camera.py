"""A moving-camera RGB-D sequence made from one real frame: the camera sways smoothly around the scene,
each frame's depth and colour are the real frame's points warped into the moved camera (a z-buffered
forward projection: what the moved camera sees of the measured surfaces, holes where it sees what the
real camera did not), with sensor-like depth noise added; the object poses follow exactly.

Noise: axial Gaussian with σ(z) = 1.2 mm + 1.9 mm · (z − 0.4 m)² / m² (Nguyen, Izadi, Lovell, "Modeling
Kinect Sensor Noise for Improved 3D Reconstruction and Tracking", 3DIMPVT 2012), on top of the real
frame's own noise.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class MovingCameraFrame:
    """``rgb`` [H, W, 3] uint8, ``depth`` [H, W] float32 metres (0 = none), ``poses`` label → TCO [4, 4] of
    the moved camera, ``camera_motion`` [4, 4] (new camera ← original camera)."""

    rgb: np.ndarray
    depth: np.ndarray
    poses: dict
    camera_motion: np.ndarray


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def sway_motion(t: float, center: np.ndarray, period_s: float = 2.0, angle_deg: float = 4.0,
                shift_m: float = 0.015) -> np.ndarray:
    """[4, 4] camera motion (new camera ← original camera) at time ``t`` (s): rotations about the vertical
    and horizontal axes through ``center`` [3] (camera frame, metres) of ±``angle_deg`` and a sideways and
    forward shift of ±``shift_m``, periodic in ``period_s``; identity at t = 0."""
    phase = 2 * np.pi * t / period_s
    R = (_rotation(np.array([0.0, 1.0, 0.0]), np.radians(angle_deg) * np.sin(phase))
         @ _rotation(np.array([1.0, 0.0, 0.0]), np.radians(0.6 * angle_deg) * np.sin(2 * phase)))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center - R @ center + shift_m * np.array([np.sin(phase), 0.3 * np.sin(2 * phase), 0.5 * np.sin(phase)])
    return T


def warp_rgbd(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, motion: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, depth) of the camera moved by ``motion`` [4, 4] (new ← original): every valid depth pixel
    back-projected, moved, projected to its nearest pixel; the nearest point of each pixel wins."""
    H, W = depth.shape
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[v, u].astype(np.float64)
    pts = np.stack(((u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z), 1)
    moved = pts @ motion[:3, :3].T + motion[:3, 3]
    zn = moved[:, 2]
    front = zn > 1e-3
    un = np.rint(K[0, 0] * moved[:, 0] / np.where(front, zn, 1) + K[0, 2]).astype(np.int64)
    vn = np.rint(K[1, 1] * moved[:, 1] / np.where(front, zn, 1) + K[1, 2]).astype(np.int64)
    keep = front & (un >= 0) & (un < W) & (vn >= 0) & (vn < H)
    flat, zk, src = vn[keep] * W + un[keep], zn[keep], np.flatnonzero(keep)
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, flat, zk)
    winner = zk <= zbuf[flat]
    out_depth = np.zeros(H * W, np.float32)
    out_rgb = np.zeros((H * W, 3), np.uint8)
    out_depth[flat[winner]] = zk[winner]
    out_rgb[flat[winner]] = rgb[v[src[winner]], u[src[winner]]]
    return out_rgb.reshape(H, W, 3), out_depth.reshape(H, W)


def kinect_noise_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise σ (metres) at depth ``z`` (metres), the model of the module docstring."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def moving_camera_sequence(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, poses: dict, n_frames: int,
                           rate_hz: float = 30.0, seed: int = 0, **sway) -> list[MovingCameraFrame]:
    """``n_frames`` frames at ``rate_hz`` of the camera swaying (:func:`sway_motion`, ``sway`` its
    keywords) around the centroid of the objects ``poses`` (label → TCO [4, 4] of the real frame)."""
    center = np.mean([np.asarray(T)[:3, 3] for T in poses.values()], 0)
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        motion = sway_motion(i / rate_hz, center, **sway)
        frame_rgb, frame_depth = warp_rgbd(rgb, depth, K, motion)
        valid = frame_depth > 0
        noise = rng.normal(size=frame_depth.shape) * kinect_noise_sigma(frame_depth)
        frame_depth = np.where(valid, frame_depth + noise, 0).astype(np.float32)
        frames.append(MovingCameraFrame(frame_rgb, frame_depth, {l: motion @ np.asarray(T) for l, T in poses.items()},
                                        motion))
    return frames
