"""Random cameras and lights around a pile (world frame: z up, floor z = 0, metres).

Camera poses follow OpenCV axes (x right, y down, z forward); ``T_cw`` maps world → camera.
The camera sits on a shell around a look-at point near the pile centre: random azimuth, elevation,
distance (scaled to the pile size), and an in-plane roll about its optical axis. Intrinsics are drawn
near a real 640x480 camera and rescaled to the output resolution.
"""
from __future__ import annotations

import dataclasses

import numpy as np

REFERENCE_RESOLUTION = (480, 640)


@dataclasses.dataclass(frozen=True)
class CameraSettings:
    fx_range: tuple[float, float] = (500.0, 650.0)      # pixels at 640x480
    aspect_jitter: float = 0.01                          # |fy / fx - 1| at most
    principal_jitter: float = 15.0                       # pixels at 640x480, around the image centre
    elevation_deg: tuple[float, float] = (15.0, 85.0)
    roll_deg: float = 30.0                               # in-plane roll uniform in [-roll, roll]
    distance_factor: tuple[float, float] = (0.6, 1.5)    # x the distance at which the pile fills the view
    distance_m: tuple[float, float] = (0.3, 2.5)         # clamp
    target_jitter: float = 0.3                           # x pile radius, look-at offset


def sample_intrinsics(rng: np.random.Generator, resolution: tuple[int, int],
                      settings: CameraSettings = CameraSettings()) -> np.ndarray:
    """[3, 3] pinhole K for an (H, W) image, drawn at 640x480 and scaled by W / 640, H / 480."""
    height, width = resolution
    sx, sy = width / REFERENCE_RESOLUTION[1], height / REFERENCE_RESOLUTION[0]
    fx = rng.uniform(*settings.fx_range)
    fy = fx * (1.0 + rng.uniform(-settings.aspect_jitter, settings.aspect_jitter))
    cx = REFERENCE_RESOLUTION[1] / 2 + rng.uniform(-1, 1) * settings.principal_jitter
    cy = REFERENCE_RESOLUTION[0] / 2 + rng.uniform(-1, 1) * settings.principal_jitter
    return np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[4, 4] world → camera (OpenCV axes) for a camera at ``eye`` looking at ``target``, rolled by ``roll`` rad."""
    z = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-8:  # looking straight down / up: any horizontal x
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R_wc = np.stack([x, y, z], axis=1)  # columns: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ np.asarray(eye, np.float64)
    return T


def sample_camera(rng: np.random.Generator, center: np.ndarray, radius: float, K: np.ndarray,
                  resolution: tuple[int, int], settings: CameraSettings = CameraSettings()) -> np.ndarray:
    """[4, 4] random world → camera pose looking at a pile of ``radius`` around ``center``."""
    height, width = resolution
    half_fov = np.arctan(min(width / (2 * K[0, 0]), height / (2 * K[1, 1])))
    fill = radius / np.tan(half_fov)
    distance = np.clip(rng.uniform(*settings.distance_factor) * fill, *settings.distance_m)
    azimuth = rng.uniform(0, 2 * np.pi)
    elevation = np.radians(rng.uniform(*settings.elevation_deg))
    offset = rng.normal(size=3) * np.array([1.0, 1.0, 0.3]) * settings.target_jitter * radius / 2
    target = np.asarray(center, np.float64) + offset
    eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                        np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    roll = np.radians(rng.uniform(-settings.roll_deg, settings.roll_deg))
    return look_at(eye, target, roll)


@dataclasses.dataclass(frozen=True)
class Light:
    """A point light with a shadow map plus ambient light (world frame).

    ``shade`` in :mod:`.compositing`: ``albedo * (ambient * ambient_color + diffuse * color * max(0, n.l)
    * visible * falloff) + specular * color * visible * max(0, n.h)^shininess``.
    """

    position: np.ndarray        # [3] metres
    color: np.ndarray           # [3] RGB tint of the point light
    ambient_color: np.ndarray   # [3]
    ambient: float
    diffuse: float
    reference_distance: float   # falloff = clip((reference_distance / distance)^2, 0, 1.5)


def sample_light(rng: np.random.Generator, center: np.ndarray, radius: float) -> Light:
    """Point light above the pile (elevation 25-90 degrees, 0.5-2.5 m away), near-white colours."""
    distance = rng.uniform(0.5, 2.5)
    elevation = np.radians(rng.uniform(25.0, 90.0))
    azimuth = rng.uniform(0, 2 * np.pi)
    position = np.asarray(center, np.float64) + distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    tint = 1.0 + rng.uniform(-0.12, 0.12, 3)
    ambient_tint = 1.0 + rng.uniform(-0.08, 0.08, 3)
    ambient = rng.uniform(0.2, 0.55)
    diffuse = rng.uniform(0.6, 1.1) * (1.0 - 0.5 * ambient)
    return Light(position=position, color=tint / tint.max(), ambient_color=ambient_tint / ambient_tint.max(),
                 ambient=float(ambient), diffuse=float(diffuse), reference_distance=float(distance))
