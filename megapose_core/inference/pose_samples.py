"""The model samples that :mod:`.verification` checks, taken from depth + colour renders of the poses:
visible surface points with the mesh's colour there, and the silhouette outline with its outward
direction. A precomputed viewpoint model (surface and contour points per viewpoint) can give the same
:class:`~.verification.PoseSamples` without a render."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch

from ..meshes import Mesh
from .verification import PoseSamples

MAX_SURFACE_POINTS = 2000
MAX_CONTOUR_POINTS = 400
MIN_COLOR_STD = 2.0     # uint8 levels: a mesh whose vertex colours vary less is uncoloured (uniform grey)


def has_colors(mesh: Mesh) -> bool:
    """Whether the mesh has colours that vary over it (vertex colours or a texture; a uniform colour or
    none: no colour evidence)."""
    return vertex_colors(mesh) is not None


def vertex_colors(mesh: Mesh) -> np.ndarray | None:
    """[N, 3] uint8 RGB per vertex: the vertex colours, or the texture at each vertex's uv; None for a mesh
    without colours or with one uniform colour."""
    if mesh.vertex_colors is not None:
        colors = np.asarray(mesh.vertex_colors[:, :3])
    elif mesh.texture is not None and mesh.uv is not None:
        tex = np.asarray(mesh.texture)[..., :3]
        H, W = tex.shape[:2]
        uv = np.mod(np.asarray(mesh.uv, dtype=np.float64), 1.0)
        # GL's t = 0 is the image's bottom row (as the renderer uploads it).
        colors = tex[np.rint((1 - uv[:, 1]) * (H - 1)).astype(np.int64), np.rint(uv[:, 0] * (W - 1)).astype(np.int64)]
    else:
        return None
    if float(colors.astype(np.float64).std(0).max()) < MIN_COLOR_STD:
        return None
    return colors


def _backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N, 3] camera-frame points of pixels (u, v) at depth z seen with K [3, 3]."""
    return np.stack(((u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z), -1)


def _even(n: int, k: int) -> np.ndarray:
    """At most k indices spread evenly over range(n)."""
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).astype(np.int64)


def outline_of_render(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette outline of a rendered depth map [h, w] (0 = background) seen with K [3, 3]: (points [M, 3]
    camera frame, outward unit directions [M, 2] in the image plane). Outline pixels on the render's own
    border are left out (the silhouette is cut there, not ended)."""
    mask = depth > 0
    h, w = mask.shape
    pad = np.pad(mask, 1)
    interior = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    edge = mask & ~interior
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = False
    smooth = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 1.0)
    gv, gu = np.gradient(smooth)
    v, u = np.nonzero(edge)
    d = -np.stack((gu[v, u], gv[v, u]), -1).astype(np.float64)     # the mask decreases outward
    norm = np.linalg.norm(d, axis=1)
    keep = norm > 1e-3
    u, v, d = u[keep], v[keep], d[keep] / norm[keep, None]
    return _backproject(u.astype(np.float64), v.astype(np.float64), depth[v, u].astype(np.float64), K), d


def samples_from_renders(depths: np.ndarray | torch.Tensor, Ks: np.ndarray | torch.Tensor,
                         colors: np.ndarray | torch.Tensor | None, has_color: Sequence[bool],
                         max_points: int = MAX_SURFACE_POINTS, max_contour: int = MAX_CONTOUR_POINTS
                         ) -> PoseSamples:
    """:class:`~.verification.PoseSamples` of B poses from their renders.

    Args:
        depths: [B, h, w] rendered depth (metres, 0 = background). Ks: [B, 3, 3] intrinsics of the renders
            (e.g. of a crop of the camera image: the points come out in the camera frame all the same).
        colors: [B, 3, h, w] rendered surface colour in [0, 1] (the renderer's unlit "rgb"), or None.
        has_color: B flags, whether each mesh has colours (:func:`has_colors`).
        max_points, max_contour: per pose, evenly subsampled.
    """
    as_np = lambda x, dtype: np.asarray(x.cpu() if torch.is_tensor(x) else x, dtype=dtype)  # noqa: E731
    depths = as_np(depths, np.float32)
    Ks = as_np(Ks, np.float64)
    colors = None if colors is None else as_np(colors, np.float32)
    B = len(depths)
    surf, cols, contour, dirs = [], [], [], []
    for b in range(B):
        v, u = np.nonzero(depths[b] > 0)
        pick = _even(len(u), max_points)
        u, v = u[pick], v[pick]
        surf.append(_backproject(u.astype(np.float64), v.astype(np.float64), depths[b][v, u].astype(np.float64), Ks[b]))
        cols.append(colors[b][:, v, u].T if colors is not None else np.zeros((len(u), 3)))
        c, d = outline_of_render(depths[b], Ks[b])
        pick = _even(len(c), max_contour)
        contour.append(c[pick])
        dirs.append(d[pick])
    N = max(1, max(len(p) for p in surf))
    M = max(1, max(len(c) for c in contour))

    def padded(arrays, n, width):
        out = torch.zeros(B, n, width, dtype=torch.float64)
        mask = torch.zeros(B, n, dtype=torch.bool)
        for b, a in enumerate(arrays):
            out[b, :len(a)] = torch.from_numpy(np.asarray(a, dtype=np.float64).reshape(-1, width))
            mask[b, :len(a)] = True
        return out, mask

    points, valid = padded(surf, N, 3)
    color_t, _ = padded(cols, N, 3)
    contour_t, contour_valid = padded(contour, M, 3)
    dirs_t, _ = padded(dirs, M, 2)
    return PoseSamples(points=points, valid=valid, colors=None if colors is None else color_t,
                       has_color=torch.tensor(list(has_color), dtype=torch.bool).reshape(B),
                       contour_points=contour_t, contour_dirs=dirs_t, contour_valid=contour_valid)
