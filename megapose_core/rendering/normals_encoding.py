"""The official normals-pass colour encoding, as a NumPy reference of what ``shaders/mesh.frag`` computes.

Official normals pass (spec §4.7, golden renders README note 1): the unit eye normal in Panda3D axes
(x right, y forward, z up) = (n_x, n_z, -n_y) of the OpenCV-frame normal is the 3-D texture
coordinate of a 32³ ramp texture, texel k = floor(k * 255 / 32), REPEAT wrap, linear filtering.
Each channel therefore depends on one component c only:

    t = frac(c) * 32 - 0.5,  value = lerp(texel[floor(t) mod 32], texel[(floor(t) + 1) mod 32], frac(t))

and the 8-bit output is round(value). (Official llvmpipe took the nearest texel along the third axis,
B; a GPU filters all three linearly, which is what we reproduce.)
"""
from __future__ import annotations

import numpy as np

N_TEXELS = 32


def ramp_texel(k: np.ndarray) -> np.ndarray:
    """Value of texel k (any integer, wrapped modulo 32) of the official ramp: floor(k * 255 / 32)."""
    return np.floor(np.mod(k, N_TEXELS) * 255.0 / N_TEXELS)


def encode_normals(normals_panda: np.ndarray) -> np.ndarray:
    """[..., 3] unit normals in Panda eye axes → [..., 3] uint8 colours of the official normals pass."""
    c = np.asarray(normals_panda, dtype=np.float64)
    t = (c - np.floor(c)) * N_TEXELS - 0.5
    k = np.floor(t)
    value = ramp_texel(k) + (ramp_texel(k + 1) - ramp_texel(k)) * (t - k)
    return np.floor(value + 0.5).astype(np.uint8)


def panda_from_opencv(normals_cv: np.ndarray) -> np.ndarray:
    """[..., 3] vectors in OpenCV camera axes → Panda3D eye axes: (x, z, -y)."""
    n = np.asarray(normals_cv)
    return np.stack([n[..., 0], n[..., 2], -n[..., 1]], axis=-1)
