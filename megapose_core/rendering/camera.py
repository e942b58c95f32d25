"""Pinhole camera → OpenGL clip matrices, with the official Panda3D conventions, and the atlas layout.

Conventions (official ``Panda3dCameraData``, spec §4.7, golden renders README note 2):

* K in OpenCV axes (x right, y down, z forward), poses TCO object → camera in metres;
* the K-pixel coordinate u lands on window coordinate u, so GL pixel i is sampled at K-coordinate
  i + 0.5 (no half-pixel correction, like the official renderer);
* z_near = 0.1 m, z_far = 10 m;
* row 0 of the read-back is the top of the image: we map v (y down) straight to window y, so the
  first row GL returns is v in [0, 1). This mirrors the image vertically, so faces wound
  counter-clockwise seen from outside appear clockwise in the window (the renderer culls with
  ``glFrontFace(GL_CW)`` where culling is exact).

The views of a batch are stacked vertically in one framebuffer ("atlas"): view j of a chunk is
drawn with the viewport (and scissor) of window rows [j H, (j + 1) H), which is how one read-back
returns [n H, W] rows that are already n images.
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


def view_matrices(TCO: np.ndarray, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-view shader matrices, float32.

    Returns:
        clip_from_object [B, 4, 4] = projection_from_K(K) @ TCO, and normal_matrix [B, 3, 3] = Panda eye
        axes @ inverse-transpose of the rotation block (Panda transforms normals by the inverse
        transpose; TCO may be slightly non-orthonormal).
    """
    TCO = np.asarray(TCO, dtype=np.float64)
    clip_from_object = projection_from_K(K, height, width) @ TCO
    normal_matrix = PANDA_FROM_OPENCV @ np.linalg.inv(TCO[:, :3, :3]).transpose(0, 2, 1)
    return (np.ascontiguousarray(clip_from_object, dtype=np.float32),
            np.ascontiguousarray(normal_matrix, dtype=np.float32))
