"""Pinhole camera → OpenGL clip matrices, with the official Panda3D conventions, and the atlas layout.

Conventions (official ``Panda3dCameraData``, spec §4.7, golden renders README note 2):

* K in OpenCV axes (x right, y down, z forward), poses TCO object → camera in metres;
* the K-pixel coordinate u lands on window coordinate u, so GL pixel i is sampled at K-coordinate
  i + 0.5 (no half-pixel correction, like the official renderer);
* z_near = 0.1 m, z_far = 10 m;
* row 0 of the read-back is the top of the image: we map v (y down) straight to window y, so the
  first row GL returns is v in [0, 1). This mirrors the image, hence the winding; rendering is
  two-sided, so it does not matter.

The views of a batch are stacked vertically in one framebuffer ("atlas"): slot s of n covers window
rows [s * H, (s + 1) * H). The band is folded into the clip matrix, and two clip planes cut what
falls outside it, so a single viewport and a single instanced draw serve every view of a mesh.
"""
from __future__ import annotations

import numpy as np

Z_NEAR = 0.1
Z_FAR = 10.0

# Panda3D eye axes (x right, y forward, z up) from OpenCV camera axes: (n_x, n_z, -n_y).
PANDA_FROM_OPENCV = np.array([[1.0, 0.0, 0.0],
                              [0.0, 0.0, 1.0],
                              [0.0, -1.0, 0.0]])


def projection_from_K(K: np.ndarray, height: int, width: int, z_near: float = Z_NEAR,
                      z_far: float = Z_FAR) -> np.ndarray:
    """[B, 3, 3] intrinsics → [B, 4, 4] OpenGL clip matrices for a (height, width) viewport.

    x_ndc = 2 u / W - 1 and y_ndc = 2 v / H - 1 with (u, v) the K-pixel coordinates of the point;
    z_ndc = -1 at z_near, +1 at z_far; clip w = camera z.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, skew, cx = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2]
    fy, cy = K[:, 1, 1], K[:, 1, 2]
    P = np.zeros((len(K), 4, 4))
    P[:, 0, 0] = 2.0 * fx / width
    P[:, 0, 1] = 2.0 * skew / width
    P[:, 0, 2] = 2.0 * cx / width - 1.0
    P[:, 1, 1] = 2.0 * fy / height
    P[:, 1, 2] = 2.0 * cy / height - 1.0
    P[:, 2, 2] = (z_far + z_near) / (z_far - z_near)
    P[:, 2, 3] = -2.0 * z_far * z_near / (z_far - z_near)
    P[:, 3, 2] = 1.0
    return P


def band_projection(P: np.ndarray, slots: np.ndarray, n_slots: int) -> np.ndarray:
    """[B, 4, 4] clip matrices of full viewports → the same squeezed into band ``slots[b]`` of ``n_slots``.

    For a clip point (x, y, z, w) of the view, the atlas y is y / n + w (2 s + 1 - n) / n, which maps
    y_ndc in [-1, 1] onto the band's share of the atlas; x, z, w (hence clipping and depth) are unchanged.
    """
    slots = np.asarray(slots, dtype=np.float64)
    out = P.copy()
    out[:, 1] = P[:, 1] / n_slots + P[:, 3] * ((2.0 * slots + 1.0 - n_slots) / n_slots)[:, None]
    return out


def view_uniforms(TCO: np.ndarray, K: np.ndarray, slots: np.ndarray, n_slots: int, height: int,
                  width: int) -> np.ndarray:
    """Per-view shader data, [B, 9, 4] float32 rows (the ``View`` struct of ``shaders/mesh.vert``).

    Rows 0-3: clip_from_object = band_projection(P) @ TCO; rows 4-5: clip planes w + y >= 0 and
    w - y >= 0 of the un-squeezed view (its band); rows 6-8: normal matrix, the Panda eye axes times
    the inverse transpose of the rotation block (Panda uses the inverse-transpose normal matrix).
    """
    TCO = np.asarray(TCO, dtype=np.float64)
    P = projection_from_K(K, height, width)
    clip_from_object = band_projection(P, slots, n_slots) @ TCO
    view_clip = P @ TCO
    planes = np.stack([view_clip[:, 3] + view_clip[:, 1], view_clip[:, 3] - view_clip[:, 1]], axis=1)
    normal_matrix = PANDA_FROM_OPENCV @ np.linalg.inv(TCO[:, :3, :3]).transpose(0, 2, 1)
    normal_rows = np.concatenate([normal_matrix, np.zeros((len(TCO), 3, 1))], axis=2)
    return np.concatenate([clip_from_object, planes, normal_rows], axis=1).astype(np.float32)
