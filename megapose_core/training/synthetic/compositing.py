"""Multi-object images from one-object renders: z-test compositing, normals from depth, shading, shadows.

The renderer draws one object per view with its flat albedo (white ambient light). An image is built
from L layers (objects, then the floor) rendered with the same camera:

1. ``composite``: per pixel the nearest layer wins (z-test on the rendered metric depth); this gives
   the label map (→ ``mask_visib``) and the depth image. Each layer's own depth > 0 is its full
   silhouette (→ ``mask``).
2. ``normals_from_depth``: camera-frame normals from the composited depth, by finite differences
   between neighbours of the same layer (forward, else backward), facing the camera.
3. ``shadow_visibility``: a shadow map — the objects' depth rendered from the point light — tested
   with a normal offset, bias and 3x3 percentage-closer filtering (soft edges).
4. ``shade``: Lambert + Blinn-Phong point light with inverse-square falloff (normalised at the pile)
   plus coloured ambient light.
5. ``sensor_effects``: exposure, white balance, Gaussian noise, optional blur, 8-bit quantisation.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from megapose_core.training.synthetic.cameras import Light

BACKGROUND = -1


def composite(depths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z-test of L layers [L, H, W] (metres, 0 = empty) → label [H, W] int32 (-1 = none), depth [H, W]."""
    d = np.where(depths > 0, depths, np.inf)
    label = np.argmin(d, axis=0).astype(np.int32)  # ties: the lower layer index
    z = np.take_along_axis(d, label[None], axis=0)[0]
    empty = ~np.isfinite(z)
    label[empty] = BACKGROUND
    z[empty] = 0.0
    return label, z.astype(np.float32)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W] metric z → [H, W, 3] camera-frame points at pixel centres (u + 0.5, v + 0.5)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (u + 0.5 - K[0, 2]) / K[0, 0]
    y = (v + 0.5 - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1).astype(np.float32)


def _difference(points: np.ndarray, label: np.ndarray, depth: np.ndarray, axis: int) -> np.ndarray:
    """Finite difference along an image axis between neighbours of the same layer (NaN where none)."""
    diff = np.diff(points, axis=axis)
    same = (np.diff(label, axis=axis) == 0) & (label.take(range(label.shape[axis] - 1), axis=axis) >= 0)
    dz = np.abs(np.diff(depth, axis=axis))
    same &= dz < 0.05 * np.minimum(depth.take(range(depth.shape[axis] - 1), axis=axis), 10.0) + 1e-3
    diff = np.where(same[..., None], diff, np.nan)
    pad_fwd = [(0, 0)] * 3
    pad_bwd = [(0, 0)] * 3
    pad_fwd[axis] = (0, 1)
    pad_bwd[axis] = (1, 0)
    forward = np.pad(diff, pad_fwd, constant_values=np.nan)
    backward = np.pad(diff, pad_bwd, constant_values=np.nan)
    return np.where(np.isnan(forward), backward, forward)


def normals_from_depth(depth: np.ndarray, label: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit normals [H, W, 3] facing the camera, and the points [H, W, 3]."""
    points = backproject(depth, K)
    du = _difference(points, label, depth, axis=1)
    dv = _difference(points, label, depth, axis=0)
    n = -np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    view = -points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-9)
    ok = np.isfinite(norm) & (norm > 1e-12)
    n = np.where(ok, n / np.where(ok, norm, 1.0), view)
    flip = (n * view).sum(-1, keepdims=True) < 0
    n = np.where(flip, -n, n)
    return n.astype(np.float32), points


@dataclasses.dataclass(frozen=True)
class ShadowMap:
    """Depth of the shadow casters seen from the light: ``T_lw`` world → light camera, ``K``, ``depth`` [S, S]."""

    T_lw: np.ndarray
    K: np.ndarray
    depth: np.ndarray


def shadow_visibility(points_world: np.ndarray, normals_world: np.ndarray, shadow: ShadowMap,
                      bias: float = 0.004, normal_offset: float = 0.004) -> np.ndarray:
    """[N] fraction in [0, 1] of the 3x3 shadow-map taps that see the light from each point.

    Points outside the map (or behind the light) are lit; the map is padded by 2 empty pixels so the
    taps of border points need no bounds checks.
    """
    p = points_world + np.float32(normal_offset) * normals_world
    pl = p @ shadow.T_lw[:3, :3].T.astype(np.float32) + shadow.T_lw[:3, 3].astype(np.float32)
    z = pl[:, 2]
    size_v, size_u = shadow.depth.shape
    front = z > 1e-3
    safe_z = np.where(front, z, 1.0)
    u = shadow.K[0, 0] * pl[:, 0] / safe_z + shadow.K[0, 2]
    v = shadow.K[1, 1] * pl[:, 1] / safe_z + shadow.K[1, 2]
    iu = np.clip(np.floor(u), -2, size_u + 1).astype(np.int64) + 2
    iv = np.clip(np.floor(v), -2, size_v + 1).astype(np.int64) + 2
    padded = np.pad(shadow.depth, 2)
    padded[padded <= 0] = np.inf            # empty texels never occlude
    padded = padded.ravel()
    index = np.where(front, iv * (size_u + 4) + iu, 0)   # texel (0, 0) of the padding is empty
    threshold = z - bias
    lit = np.zeros(len(p), np.float32)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            tap = np.clip(index + (dv * (size_u + 4) + du), 0, len(padded) - 1)
            lit += padded[tap] >= threshold
    return lit / 9.0


def shade(albedo: np.ndarray, points: np.ndarray, normals: np.ndarray, light: Light, light_cam: np.ndarray,
          visible: np.ndarray, specular: np.ndarray, shininess: np.ndarray) -> np.ndarray:
    """[H, W, 3] linear colour of lit surfaces (see :class:`~.cameras.Light` for the formula).

    Args:
        albedo: [H, W, 3] rendered colours in [0, 1].
        points, normals: [H, W, 3] camera frame.
        light_cam: [3] light position in the camera frame.
        visible: [H, W] shadow-map visibility in [0, 1].
        specular, shininess: [H, W] per-pixel material (from the layer each pixel shows).
    """
    f32 = np.float32
    to_light = light_cam.astype(f32)[None, None, :] - points
    dist = np.maximum(np.linalg.norm(to_light, axis=-1, keepdims=True), 1e-6)
    l = to_light / dist
    ndl = np.clip((normals * l).sum(-1), 0.0, None)
    falloff = np.clip((f32(light.reference_distance) / dist[..., 0]) ** 2, 0.0, 1.5)
    direct = ndl * visible * falloff
    view = -points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-9)
    half = l + view
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-9)
    ndh = np.clip((normals * half).sum(-1), 0.0, None)
    spec = specular * np.power(ndh, shininess) * (ndl > 0) * visible * falloff
    color = light.color.astype(f32)
    irradiance = (f32(light.ambient) * light.ambient_color.astype(f32) + f32(light.diffuse) * color
                  * direct[..., None])
    return albedo * irradiance + spec[..., None] * color


def sensor_effects(rng: np.random.Generator, image: np.ndarray) -> tuple[np.ndarray, dict]:
    """Exposure, white balance, Gaussian noise and sometimes a slight blur; → uint8 [H, W, 3]."""
    gain = rng.uniform(0.85, 1.15) * (1.0 + rng.uniform(-0.05, 0.05, 3))
    sigma_noise = rng.uniform(0.0, 0.015)
    blur = rng.uniform(0.3, 0.9) if rng.random() < 0.3 else 0.0
    out = image * gain[None, None, :]
    if blur > 0:
        out = cv2.GaussianBlur(out.astype(np.float32), (0, 0), blur)
    out = out + rng.normal(0.0, sigma_noise, out.shape)
    stats = {"gain": gain.round(4).tolist(), "noise": round(float(sigma_noise), 4), "blur": round(float(blur), 3)}
    return np.clip(np.round(out * 255.0), 0, 255).astype(np.uint8), stats
