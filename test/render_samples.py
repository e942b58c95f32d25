"""PoseSamples from depth + colour renders (test helper): the reference against which the verification's
terms are tested on synthetic and rendered scenes; the model itself takes its samples from the sparse
viewpoint model (megapose_core.geometric.pose_samples)."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch

from megapose_core.geometric.verification import PoseSamples

MAX_SURFACE_POINTS = 2000
MAX_CONTOUR_POINTS = 400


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
        has_color: B flags, whether each mesh has colours (``megapose_core.meshes.has_varying_colors``).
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
    return _batched(surf, cols if colors is not None else None, contour, dirs, has_color)


def _padded(arrays: Sequence[np.ndarray], width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, n_max, width] float64 zero-padded stack of [n_b, width] arrays, and its [B, n_max] validity."""
    n = max(1, max(len(a) for a in arrays))
    out = np.zeros((len(arrays), n, width))
    mask = np.zeros((len(arrays), n), dtype=bool)
    for b, a in enumerate(arrays):
        out[b, :len(a)] = np.asarray(a, dtype=np.float64).reshape(-1, width)
        mask[b, :len(a)] = True
    return torch.from_numpy(out), torch.from_numpy(mask)


def _batched(surf, cols, contour, dirs, has_color) -> PoseSamples:
    points, valid = _padded(surf, 3)
    contour_t, contour_valid = _padded(contour, 3)
    return PoseSamples(points=points, valid=valid, colors=None if cols is None else _padded(cols, 3)[0],
                       has_color=torch.tensor(list(has_color), dtype=torch.bool).reshape(len(surf)),
                       contour_points=contour_t, contour_dirs=_padded(dirs, 2)[0], contour_valid=contour_valid)


