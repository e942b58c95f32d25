"""The model samples that :mod:`.verification` checks: visible surface points with the mesh's colour there,
and the silhouette outline with its outward direction, taken either

* from depth + colour renders of the poses (:func:`samples_from_renders`; full estimates), or
* with no render, from the surface samples the ICP already moved to the pose (:func:`samples_from_surfaces`;
  tracking steps): the outline from those points splatted back onto their crop, the colours from a dense
  coloured point cloud of the mesh (:class:`MeshColors`).

A precomputed viewpoint model (surface and contour points per viewpoint) can give the same
:class:`~.verification.PoseSamples` either way."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch

from scipy.spatial import cKDTree

from ..meshes import Mesh
from .projective_icp import SurfaceSamples
from .verification import PoseSamples

MAX_SURFACE_POINTS = 2000
MAX_TRACK_POINTS = 1000    # a tracking step's surface samples
MAX_TRACK_COLORS = 300     # ... of which this many get a colour look-up (KD-tree queries dominate the cost)
MAX_CONTOUR_POINTS = 400
MIN_COLOR_STD = 2.0     # uint8 levels: a mesh whose vertex colours vary less is uncoloured (uniform grey)
COLOR_CLOUD_POINTS = 30000   # surface samples of a mesh's colour cloud (besides its vertices)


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
        colors = _texture_at(mesh.texture, mesh.uv)
    else:
        return None
    if float(colors.astype(np.float64).std(0).max()) < MIN_COLOR_STD:
        return None
    return colors


def _texture_at(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 texture colours at uv [N, 2] (wrapped; GL's t = 0 is the image's bottom row, as the
    renderer uploads it)."""
    tex = np.asarray(texture)[..., :3]
    H, W = tex.shape[:2]
    uv = np.mod(np.asarray(uv, dtype=np.float64), 1.0)
    return tex[np.rint((1 - uv[:, 1]) * (H - 1)).astype(np.int64), np.rint(uv[:, 0] * (W - 1)).astype(np.int64)]


class MeshColors:
    """Colour of a mesh at object-frame points without a render: the colour of the nearest point of a dense
    coloured cloud (its vertices plus ``COLOR_CLOUD_POINTS`` area-weighted surface samples, colours
    interpolated from the vertex colours or the texture), in a KD-tree built on first use."""

    def __init__(self, n_points: int = COLOR_CLOUD_POINTS):
        self.n_points = n_points
        self._clouds: dict[str, tuple[cKDTree, np.ndarray]] = {}

    def _cloud(self, mesh: Mesh) -> tuple[cKDTree, np.ndarray]:
        if mesh.label not in self._clouds:
            tri = mesh.vertices[mesh.faces]                                     # [F, 3, 3]
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            rng = np.random.default_rng(0)
            face = rng.choice(len(area), self.n_points, p=area / area.sum())
            a, b = rng.random((2, self.n_points))
            flip = a + b > 1
            a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
            bary = np.stack((1 - a - b, a, b), -1)[:, :, None]                  # [S, 3, 1]
            points = np.concatenate((mesh.vertices, (tri[face] * bary).sum(1)))
            corners = mesh.faces[face]
            if mesh.vertex_colors is not None:
                vc = np.asarray(mesh.vertex_colors[:, :3], dtype=np.float64)
                colors = np.concatenate((vc, (vc[corners] * bary).sum(1)))
            else:
                uv = np.asarray(mesh.uv, dtype=np.float64)
                colors = np.concatenate((_texture_at(mesh.texture, uv), _texture_at(mesh.texture, (uv[corners] * bary).sum(1))))
            self._clouds[mesh.label] = (cKDTree(points), np.asarray(colors, dtype=np.float64) / 255.0)
        return self._clouds[mesh.label]

    def at(self, mesh: Mesh, points: np.ndarray) -> np.ndarray:
        """[N, 3] RGB in [0, 1] of a mesh with colours (:func:`has_colors`) at object-frame points [N, 3]."""
        tree, colors = self._cloud(mesh)
        return colors[tree.query(points)[1]]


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


def splat_depth(points: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[h, w] depth map (0 = empty) of camera-frame points [N, 3] drawn as one pixel each with K [3, 3]
    (nearest point per pixel), one-pixel holes closed: the silhouette of a point set that came from a
    render at nearly this pose, one point per pixel."""
    h, w = hw
    z = points[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * points[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * points[:, 1] / zs + K[1, 2]).astype(np.int64)
    keep = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full(h * w, np.inf, np.float32)
    np.minimum.at(depth, v[keep] * w + u[keep], z[keep].astype(np.float32))
    depth = np.where(np.isfinite(depth), depth, 0).reshape(h, w).astype(np.float32)
    filled = cv2.dilate(depth, np.ones((3, 3), np.uint8))           # the largest neighbour depth
    closed = cv2.morphologyEx((depth > 0).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    return np.where((depth == 0) & closed, filled, depth)


def samples_from_surfaces(surfaces: Sequence[SurfaceSamples], Ks: np.ndarray | torch.Tensor, hw: tuple[int, int],
                          TCO: np.ndarray | torch.Tensor, meshes: Sequence[Mesh], colors: MeshColors,
                          has_color: Sequence[bool], max_points: int = MAX_TRACK_POINTS,
                          max_colors: int = MAX_TRACK_COLORS, max_contour: int = MAX_CONTOUR_POINTS) -> PoseSamples:
    """:class:`~.verification.PoseSamples` of B poses, with no render, from rendered surface samples already
    moved to the poses (e.g. by the ICP of a tracking step).

    Args:
        surfaces: B :class:`~.projective_icp.SurfaceSamples` (camera frame, at the poses), each from a render
            of (h, w) = ``hw`` pixels with Ks[b], at a pose near TCO[b] (one point per rendered pixel).
        Ks: [B, 3, 3] of those renders. TCO: [B, 4, 4] the poses (object → camera). meshes: the B meshes.
        colors: the :class:`MeshColors` cache; has_color: B flags (:func:`has_colors`).
        max_points: surface samples per pose, of which ``max_colors`` (evenly spread) get their mesh colour
            (the others NaN), ``max_contour`` outline samples.
    """
    as_np = lambda x: np.asarray(x.cpu() if torch.is_tensor(x) else x, dtype=np.float64)  # noqa: E731
    Ks, TCO = as_np(Ks), as_np(TCO)
    surf, cols, contour, dirs = [], [], [], []
    for b, samples in enumerate(surfaces):
        p = samples.points[_even(len(samples.points), max_points)]
        surf.append(p)
        R, t = TCO[b, :3, :3], TCO[b, :3, 3]
        c = np.full((len(p), 3), np.nan)
        if has_color[b]:
            look = _even(len(p), max_colors)
            c[look] = colors.at(meshes[b], (p[look] - t) @ R)
        cols.append(c)
        c, d = outline_of_render(splat_depth(samples.points, Ks[b], hw), Ks[b])
        pick = _even(len(c), max_contour)
        contour.append(c[pick])
        dirs.append(d[pick])
    return _batched(surf, cols, contour, dirs, has_color)
