"""Procedural 2-D images: tileable textures (objects, floors), palettes, and non-tileable backgrounds.

All functions take a ``numpy.random.Generator`` and return uint8 RGB images [H, W, 3] (or float
patterns in [0, 1]); nothing is read from disk. Tileable textures have a power-of-two size and wrap
seamlessly, because meshes and the floor use them with REPEAT wrapping.

Pattern families: fractal value noise, checkerboards, stripes (sharp or smooth, any of the tileable
directions), marble (noise-perturbed stripes), dots, tiles with grout lines, random patches (rectangles,
ellipses and lines, drawn with wrap-around).
"""
from __future__ import annotations

import colorsys

import cv2
import numpy as np

PATTERNS = ("noise", "checker", "stripes", "marble", "dots", "tiles", "patches")


# ------------------------------------------------------------------------------------------ colours
def random_color(rng: np.random.Generator, saturation=(0.0, 1.0), value=(0.15, 1.0)) -> np.ndarray:
    """[3] float RGB in [0, 1] from a random HSV colour."""
    h = rng.random()
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32)


def random_palette(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """[n, 3] float colours; often a base hue with variations, sometimes unrelated colours."""
    n = int(n if n is not None else rng.integers(2, 5))
    if rng.random() < 0.5:  # harmonious: one hue, several values / saturations
        h = rng.random()
        cols = [colorsys.hsv_to_rgb((h + rng.normal(0, 0.05)) % 1.0, rng.uniform(0.1, 1.0), rng.uniform(0.15, 1.0))
                for _ in range(n)]
        return np.array(cols, dtype=np.float32)
    return np.stack([random_color(rng) for _ in range(n)])


def apply_palette(t: np.ndarray, palette: np.ndarray, sharp: bool) -> np.ndarray:
    """Map a pattern t in [0, 1] to colours: piecewise-linear ramp (smooth) or bands (sharp)."""
    n = len(palette)
    t = np.clip(t, 0.0, 1.0)
    if sharp:
        idx = np.minimum((t * n).astype(np.int64), n - 1)
        return palette[idx]
    x = t * (n - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (x - i0)[..., None]
    return palette[i0] * (1 - w) + palette[i1] * w


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ patterns
def _periodic_upsample(grid: np.ndarray, size: int) -> np.ndarray:
    """[n, n] random grid → [size, size] smooth image that wraps (size divisible by n)."""
    n = grid.shape[0]
    cell = size // n
    padded = np.pad(grid, 2, mode="wrap").astype(np.float32)
    up = cv2.resize(padded, ((n + 4) * cell, (n + 4) * cell), interpolation=cv2.INTER_CUBIC)
    return up[2 * cell:2 * cell + size, 2 * cell:2 * cell + size]


def value_noise(rng: np.random.Generator, size: int, base_cells: int = 4, octaves: int = 4,
                persistence: float = 0.5) -> np.ndarray:
    """[size, size] tileable fractal value noise in [0, 1] (size and base_cells powers of two)."""
    acc = np.zeros((size, size), np.float32)
    amp, cells, total = 1.0, base_cells, 0.0
    for _ in range(octaves):
        if cells > size:
            break
        acc += amp * _periodic_upsample(rng.random((cells, cells)), size)
        total += amp
        amp *= persistence
        cells *= 2
    acc /= total
    lo, hi = acc.min(), acc.max()
    return (acc - lo) / max(hi - lo, 1e-6)


def _coords(size: int) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    return x / size, y / size


def pattern(rng: np.random.Generator, size: int, kind: str | None = None) -> tuple[np.ndarray, bool, str]:
    """A tileable scalar pattern [size, size] in [0, 1], whether to colour it with sharp bands, its kind."""
    kind = kind or str(rng.choice(PATTERNS))
    x, y = _coords(size)
    if kind == "noise":
        t = value_noise(rng, size, base_cells=int(rng.choice([2, 4, 8])), octaves=int(rng.integers(2, 6)))
        return t, bool(rng.random() < 0.3), kind
    if kind == "checker":
        k = int(rng.choice([2, 4, 8]))
        t = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(np.float32)
        return t, True, kind
    if kind in ("stripes", "marble"):
        a, b = int(rng.integers(0, 6)), int(rng.integers(0, 6))
        if a == 0 and b == 0:
            a = 1
        phase = 2 * np.pi * (a * x + b * y)
        if kind == "marble":
            phase = phase + rng.uniform(2, 8) * value_noise(rng, size, base_cells=4, octaves=4)
        t = 0.5 + 0.5 * np.sin(phase)
        return t.astype(np.float32), bool(kind == "stripes" and rng.random() < 0.6), kind
    if kind == "dots":
        k = int(rng.choice([2, 4, 8]))
        cx = (np.floor(x * k) + 0.5) / k
        cy = (np.floor(y * k) + 0.5) / k
        r = np.hypot(x - cx, y - cy) * k
        t = (r < rng.uniform(0.15, 0.45)).astype(np.float32)
        return t, True, kind
    if kind == "tiles":
        k = int(rng.choice([1, 2, 4]))
        fx, fy = (x * k) % 1.0, (y * k) % 1.0
        grout = rng.uniform(0.02, 0.08)
        line = (fx < grout) | (fy < grout)
        t = 0.3 + 0.4 * value_noise(rng, size, base_cells=8, octaves=3)
        t = np.where(line, 1.0, t).astype(np.float32)
        return t, False, kind
    if kind == "patches":
        return _patches(rng, size), True, kind
    raise ValueError(f"unknown pattern kind {kind!r}; known: {PATTERNS}")


def _patches(rng: np.random.Generator, size: int) -> np.ndarray:
    """Random rectangles, ellipses and lines with values in (0, 1], drawn with wrap-around (tileable)."""
    canvas = np.zeros((3 * size, 3 * size), np.float32)
    for _ in range(int(rng.integers(4, 16))):
        value = float(rng.uniform(0.2, 1.0))
        cx, cy = rng.uniform(0, size, 2)
        w, h = rng.uniform(0.05, 0.4, 2) * size
        shape = rng.integers(0, 3)
        angle = float(rng.uniform(0, 180))
        for ox in (0, size, 2 * size):
            for oy in (0, size, 2 * size):
                px, py = int(cx + ox), int(cy + oy)
                if shape == 0:
                    cv2.rectangle(canvas, (int(px - w / 2), int(py - h / 2)), (int(px + w / 2), int(py + h / 2)),
                                  value, -1)
                elif shape == 1:
                    cv2.ellipse(canvas, (px, py), (int(w / 2), int(h / 2)), angle, 0, 360, value, -1)
                else:
                    cv2.line(canvas, (int(px - w), int(py - h)), (int(px + w), int(py + h)), value,
                             max(1, int(size * 0.02)))
    return canvas[size:2 * size, size:2 * size].copy()


def tileable_texture(rng: np.random.Generator, size: int, kind: str | None = None) -> tuple[np.ndarray, str]:
    """[size, size, 3] uint8 seamless texture: a coloured pattern plus fine grain; returns (image, kind)."""
    t, sharp, kind = pattern(rng, size, kind)
    image = apply_palette(t, random_palette(rng), sharp)
    grain = rng.uniform(0.0, 0.08)
    if grain > 0:
        image = image + grain * (value_noise(rng, size, base_cells=min(64, size), octaves=2)[..., None] - 0.5)
    return to_uint8(image), kind


# ------------------------------------------------------------------------------------------ backgrounds
def background_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1]: gradient + low-frequency noise + random patches (not tileable).

    Drawn at half resolution and upsampled, it fills the pixels beyond the floor (horizon, far walls).
    """
    h, w = max(1, height // 2), max(1, width // 2)
    c0, c1 = random_color(rng), random_color(rng)
    angle = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    g = (np.cos(angle) * xx / w + np.sin(angle) * yy / h)
    g = (g - g.min()) / max(float(g.max() - g.min()), 1e-6)
    image = c0[None, None] * (1 - g[..., None]) + c1[None, None] * g[..., None]
    n = int(2 ** np.ceil(np.log2(max(h, w))))
    noise = value_noise(rng, n, base_cells=int(rng.choice([2, 4, 8])), octaves=4)[:h, :w]
    image = image * (1 - 0.4 * rng.random()) + rng.uniform(0.0, 0.4) * (noise[..., None] - 0.5)
    canvas = np.ascontiguousarray(image, dtype=np.float32)
    for _ in range(int(rng.integers(0, 12))):
        color = tuple(float(c) for c in random_color(rng))
        cx, cy = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        sx, sy = int(rng.uniform(0.03, 0.3) * w), int(rng.uniform(0.03, 0.3) * h)
        if rng.random() < 0.5:
            cv2.rectangle(canvas, (cx - sx, cy - sy), (cx + sx, cy + sy), color, -1)
        else:
            cv2.ellipse(canvas, (cx, cy), (sx, sy), float(rng.uniform(0, 180)), 0, 360, color, -1)
    return np.clip(cv2.resize(canvas, (width, height), interpolation=cv2.INTER_LINEAR), 0, 1)
