"""Augmentations of the observed training image (never of the renders), seedable.

Official facts (M ``datasets/pose_dataset.py`` ``PoseDataset.__init__``, M ``datasets/augmentations.py``;
paper appendix "Data augmentation": "the same data augmentation as CosyPose ... Gaussian blur,
contrast, brightness, colors and sharpness filters from the Pillow library"; depth: "blur, ellipse
dropout, correlated and uncorrelated noise"):

* RGB, applied as a group with p = 0.8, then in this order: Gaussian blur of radius k ∈ {1, 2, 3}
  (p 0.4), sharpness factor U(0, 50) (p 0.3), contrast U(0.2, 50) (p 0.3), brightness U(0.1, 6)
  (p 0.5), colour U(0, 20) (p 0.3). Each Pillow ``ImageEnhance`` op is ``blend(degenerate, image,
  f) = degenerate + f · (image − degenerate)`` clipped to the valid range, with degenerate = black
  (brightness), the mean grey level (contrast), the grey image (colour), the 3×3 "smooth" filtered
  image (sharpness; border pixels unchanged).
* background: the official code pastes a VOC2012 image behind the objects (p 0.3). VOC is not used
  here: the background (pixels outside every GT mask) is replaced by a procedural texture (smooth
  colour noise, stripes or a flat colour, plus pixel noise), same probability.
* depth (``depth_augmentation_level=2``, the RGB-D refiner), as a group with p = 0.8: box blur
  k ∈ [3, 7] (p 0.3), correlated Gaussian noise σ 0.01 m on a grid downscaled by U(15, 40) and
  resized bicubically (p 0.3), ellipse dropout (Poisson(175) ellipses, radii Gamma(5, 2) px, centred
  on valid pixels; p 0.5), ellipse noise (same ellipses, each with N(0, 0.01) m; p 0.5), Gaussian
  noise σ 0.01 m (p 0.1), missing pixels (a U(0, 0.9) fraction of valid pixels zeroed; p 0.3), then
  whole-depth dropout (p 0.3) and background dropout (pixels outside every GT mask zeroed; p 0.2).
* Addition (not in the official code, ``cutout_p``): 1–3 random rectangles over the target's box
  (10–50 % of its sides), filled with a random colour or noise, depth zeroed there or left — extra
  occluders on top of the scenes' own clutter. Set ``cutout_p=0`` for the official recipe.

Everything is drawn from one ``numpy.random.Generator``, so a seed gives the same images.
Images: RGB float32 [H, W, 3] in [0, 1] (uint8 accepted), depth float32 [H, W] metres (0 = none).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import cv2
import numpy as np

_GREY = np.array([0.299, 0.587, 0.114], dtype=np.float32)   # ITU-R 601-2 luma, Pillow's "L" mode
_SMOOTH = np.array([[1, 1, 1], [1, 5, 1], [1, 1, 1]], dtype=np.float32) / 13.0   # Pillow SMOOTH


@dataclasses.dataclass(frozen=True)
class AugmentationConfig:
    """Probabilities and ranges (official values by default; ``cutout_p`` is this package's)."""

    rgb: bool = True
    rgb_group_p: float = 0.8
    blur_p: float = 0.4
    blur_radius: Tuple[int, int] = (1, 3)
    sharpness_p: float = 0.3
    sharpness: Tuple[float, float] = (0.0, 50.0)
    contrast_p: float = 0.3
    contrast: Tuple[float, float] = (0.2, 50.0)
    brightness_p: float = 0.5
    brightness: Tuple[float, float] = (0.1, 6.0)
    color_p: float = 0.3
    color: Tuple[float, float] = (0.0, 20.0)
    background_p: float = 0.3
    cutout_p: float = 0.25
    depth: bool = False
    depth_group_p: float = 0.8

    @classmethod
    def disabled(cls) -> "AugmentationConfig":
        return cls(rgb=False, background_p=0.0, cutout_p=0.0, depth=False)


# ------------------------------------------------------------------------------------------ RGB
def _blend(degenerate: np.ndarray, image: np.ndarray, factor: float) -> np.ndarray:
    return np.clip(degenerate + factor * (image - degenerate), 0.0, 1.0).astype(np.float32)


def grey(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] → [H, W] luma."""
    return image @ _GREY


def adjust_brightness(image: np.ndarray, factor: float) -> np.ndarray:
    return _blend(np.zeros_like(image), image, factor)


def adjust_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    mean = float(np.round(grey(image).mean() * 255.0) / 255.0)
    return _blend(np.full_like(image, mean), image, factor)


def adjust_color(image: np.ndarray, factor: float) -> np.ndarray:
    return _blend(np.repeat(grey(image)[..., None], 3, axis=-1), image, factor)


def adjust_sharpness(image: np.ndarray, factor: float) -> np.ndarray:
    smooth = cv2.filter2D(image, -1, _SMOOTH, borderType=cv2.BORDER_REPLICATE)
    smooth[0, :], smooth[-1, :], smooth[:, 0], smooth[:, -1] = image[0, :], image[-1, :], image[:, 0], image[:, -1]
    return _blend(smooth, image, factor)


def gaussian_blur(image: np.ndarray, radius: float) -> np.ndarray:
    """Pillow ``GaussianBlur(radius)``: a Gaussian of standard deviation ``radius`` pixels."""
    return cv2.GaussianBlur(image, (0, 0), sigmaX=float(radius), borderType=cv2.BORDER_REPLICATE)


def procedural_background(rng: np.random.Generator, hw: Tuple[int, int]) -> np.ndarray:
    """A random [H, W, 3] float32 texture: smooth colour noise, stripes or a flat colour, plus noise."""
    H, W = hw
    kind = rng.integers(3)
    if kind == 0:
        cells = int(rng.integers(2, 24))
        small = rng.random((cells, max(2, int(cells * W / H)), 3)).astype(np.float32)
        image = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:
        period = float(rng.uniform(4, 64))
        angle = float(rng.uniform(0, np.pi))
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        phase = (np.cos(angle) * xx + np.sin(angle) * yy) * (2 * np.pi / period)
        c1, c2 = rng.random(3).astype(np.float32), rng.random(3).astype(np.float32)
        w = (0.5 + 0.5 * np.sin(phase))[..., None]
        image = c1 * w + c2 * (1 - w)
    else:
        image = np.broadcast_to(rng.random(3).astype(np.float32), (H, W, 3)).copy()
    image = image + rng.normal(0, rng.uniform(0, 0.08), size=(H, W, 1)).astype(np.float32)
    return np.clip(image, 0, 1).astype(np.float32)


def cutout(rgb: np.ndarray, depth: Optional[np.ndarray], box: np.ndarray, rng: np.random.Generator
           ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """1–3 random occluders over ``box`` (x1, y1, x2, y2); copies, never in place."""
    rgb = rgb.copy()
    depth = None if depth is None else depth.copy()
    H, W = rgb.shape[:2]
    x1, y1, x2, y2 = [float(v) for v in box]
    bw, bh = max(x2 - x1, 2.0), max(y2 - y1, 2.0)
    for _ in range(int(rng.integers(1, 4))):
        w = bw * rng.uniform(0.1, 0.5)
        h = bh * rng.uniform(0.1, 0.5)
        cx = rng.uniform(x1, x1 + bw)
        cy = rng.uniform(y1, y1 + bh)
        u0, u1 = int(np.clip(cx - w / 2, 0, W)), int(np.clip(cx + w / 2, 0, W))
        v0, v1 = int(np.clip(cy - h / 2, 0, H)), int(np.clip(cy + h / 2, 0, H))
        if u1 <= u0 or v1 <= v0:
            continue
        if rng.random() < 0.5:
            rgb[v0:v1, u0:u1] = rng.random(3).astype(np.float32)
        else:
            rgb[v0:v1, u0:u1] = rng.random((v1 - v0, u1 - u0, 3)).astype(np.float32)
        if depth is not None and rng.random() < 0.5:
            depth[v0:v1, u0:u1] = 0.0
    return rgb, depth


# ---------------------------------------------------------------------------------------- depth
def _ellipses(depth: np.ndarray, rng: np.random.Generator, mean: float = 175.0, shape: float = 5.0,
              scale: float = 2.0):
    n = int(rng.poisson(mean))
    valid = np.argwhere(depth > 0)
    if n == 0 or len(valid) == 0:
        return []
    centers = valid[rng.integers(0, len(valid), size=n)]
    rx = np.round(rng.gamma(shape, scale, size=n)).astype(int)
    ry = np.round(rng.gamma(shape, scale, size=n)).astype(int)
    angles = rng.integers(0, 360, size=n)
    return [((int(c[1]), int(c[0])), (int(a), int(b)), int(t)) for c, a, b, t in zip(centers, rx, ry, angles)]


def depth_ellipse_dropout(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = depth.copy()
    for center, axes, angle in _ellipses(depth, rng):
        cv2.ellipse(out, center, axes, angle, 0, 360, color=0.0, thickness=-1)
    return out


def depth_ellipse_noise(depth: np.ndarray, rng: np.random.Generator, std: float = 0.01) -> np.ndarray:
    ellipses = _ellipses(depth, rng)
    noise = np.zeros_like(depth)
    values = rng.normal(0.0, std, size=len(ellipses))
    for (center, axes, angle), v in zip(ellipses, values):
        cv2.ellipse(noise, center, axes, angle, 0, 360, color=float(v), thickness=-1)
    out = depth.copy()
    out[depth > 0] += noise[depth > 0]
    return out


def depth_correlated_noise(depth: np.ndarray, rng: np.random.Generator, std: float = 0.01,
                           rescale: Tuple[float, float] = (15.0, 40.0)) -> np.ndarray:
    H, W = depth.shape
    f = rng.uniform(*rescale)
    small = rng.normal(0.0, std, size=(max(1, int(H / f)), max(1, int(W / f)))).astype(np.float32)
    noise = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    out = depth.copy()
    out[depth > 0] += noise[depth > 0]
    return np.clip(out, 0, None)


def depth_gaussian_noise(depth: np.ndarray, rng: np.random.Generator, std: float = 0.01) -> np.ndarray:
    out = depth.copy()
    valid = depth > 0
    out[valid] += rng.normal(0.0, std, size=int(valid.sum())).astype(np.float32)
    return np.clip(out, 0, None)


def depth_missing(depth: np.ndarray, rng: np.random.Generator, max_fraction: float = 0.9) -> np.ndarray:
    out = depth.copy()
    v, u = np.nonzero(depth > 0)
    n = int(rng.uniform(0, max_fraction) * len(u))
    if n:
        drop = rng.choice(len(u), n, replace=False)
        out[v[drop], u[drop]] = 0.0
    return out


def depth_blur(depth: np.ndarray, rng: np.random.Generator, k: Tuple[int, int] = (3, 7)) -> np.ndarray:
    size = int(rng.integers(k[0], k[1] + 1))
    return cv2.blur(depth, (size, size))


# ------------------------------------------------------------------------------------- pipeline
class ObservationAugmentation:
    """Callable augmentation of one observed image (see the module doc for the recipe).

    ``__call__(rgb, depth=None, fg_mask=None, box=None, rng=...) -> (rgb, depth)``: rgb float32
    [H, W, 3] in [0, 1]; depth float32 [H, W] or None; fg_mask bool [H, W] (union of the GT masks,
    for the background ops; None skips them); box (x1, y1, x2, y2) of the target (for cutout).
    """

    def __init__(self, config: AugmentationConfig = AugmentationConfig()):
        self.config = config

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, fg_mask: Optional[np.ndarray] = None,
                 box: Optional[np.ndarray] = None, rng: Optional[np.random.Generator] = None
                 ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        c = self.config
        rng = np.random.default_rng() if rng is None else rng
        if rgb.dtype == np.uint8:
            rgb = rgb.astype(np.float32) / 255.0
        rgb = np.ascontiguousarray(rgb, dtype=np.float32)
        depth = None if depth is None else np.ascontiguousarray(depth, dtype=np.float32)
        if fg_mask is not None and rng.random() < c.background_p:
            bg = procedural_background(rng, rgb.shape[:2])
            rgb = np.where(fg_mask[..., None], rgb, bg).astype(np.float32)
        if c.rgb and rng.random() < c.rgb_group_p:
            if rng.random() < c.blur_p:
                rgb = gaussian_blur(rgb, int(rng.integers(c.blur_radius[0], c.blur_radius[1] + 1)))
            if rng.random() < c.sharpness_p:
                rgb = adjust_sharpness(rgb, rng.uniform(*c.sharpness))
            if rng.random() < c.contrast_p:
                rgb = adjust_contrast(rgb, rng.uniform(*c.contrast))
            if rng.random() < c.brightness_p:
                rgb = adjust_brightness(rgb, rng.uniform(*c.brightness))
            if rng.random() < c.color_p:
                rgb = adjust_color(rgb, rng.uniform(*c.color))
        if box is not None and rng.random() < c.cutout_p:
            rgb, depth = cutout(rgb, depth, np.asarray(box), rng)
        if depth is not None and c.depth and rng.random() < c.depth_group_p:
            depth = self._depth(depth, fg_mask, rng)
        return np.clip(rgb, 0, 1).astype(np.float32), depth

    @staticmethod
    def _depth(depth: np.ndarray, fg_mask: Optional[np.ndarray], rng: np.random.Generator) -> np.ndarray:
        steps = ((0.3, depth_blur), (0.3, depth_correlated_noise), (0.5, depth_ellipse_dropout),
                 (0.5, depth_ellipse_noise), (0.1, depth_gaussian_noise), (0.3, depth_missing))
        for p, fn in steps:
            if rng.random() < p:
                depth = fn(depth, rng)
        if rng.random() < 0.3:
            depth = np.zeros_like(depth)
        if fg_mask is not None and rng.random() < 0.2:
            depth = np.where(fg_mask, depth, 0.0).astype(np.float32)
        return np.clip(depth, 0, None).astype(np.float32)
