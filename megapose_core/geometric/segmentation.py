"""Where objects could be in a depth image, with no detector: the regions the object search of the
geometric model tries its meshes on (:mod:`.search`).

1. **Support planes** (a table, a shelf floor, a wall behind): RANSAC on the back-projected points finds
   the largest plane; its inliers are removed when it holds at least ``min_plane_fraction`` of the valid
   pixels, and again for a second plane. No plane in view (a bin, a hand-held object) removes nothing.
2. **Segments**: the rest is split at depth discontinuities (neighbouring pixels further apart than
   ``depth_step`` + ``depth_step_rel`` · z) and, at the finer scale, at normal discontinuities (normals of
   the smoothed depth more than ``normal_step_deg`` apart), then cut into 4-connected components. Each scale
   of ``scales`` gives its segments, so an object split at the fine scale is whole at a coarser one.
3. **Merges**: neighbouring segments (touching across a discontinuity) are also proposed together when
   the union is not larger than ``max_extent`` — one object split by its own crease or by an occluder.

numpy and OpenCV (connected components, filters) on the image at ``1 / downsample`` of its size; boxes and
masks come back at full resolution. No plane fit from a library: OpenCV has none for organised depth and
Open3D would be a further dependency for 30 lines of RANSAC.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ..geometry.depth import valid_depth


@dataclasses.dataclass(frozen=True)
class SegmentationSettings:
    """Knobs of the region proposals (module docstring).

    Attributes:
        downsample: work on every n-th pixel of each axis.
        plane_tau: RANSAC inlier band of a support plane (metres) at 1 m; it grows with z² like sensor noise.
        plane_iterations: RANSAC draws per plane. max_planes: support planes removed at most.
        min_plane_fraction: a plane is a support only if it holds this much of the image's pixels (a table, a
            shelf or a wall fills a good part of the view; an object's face does not).
        scales: (depth_step metres, depth_step_rel, normal_step_deg or None) per scale, finest first.
        min_pixels: smallest segment kept (pixels of the full-resolution image).
        border_px: segments reaching this close to the image border are dropped (cut by the border: what
            is seen of them says too little of what they are).
        max_extent: largest 3D extent of a proposal (metres; the largest mesh diameter is the usual value).
        max_image_fraction: larger segments are background, not objects.
    """

    downsample: int = 2
    plane_tau: float = 0.008
    plane_iterations: int = 200
    max_planes: int = 2
    min_plane_fraction: float = 0.12
    scales: tuple[tuple[float, float, float | None], ...] = ((0.008, 0.01, 40.0), (0.015, 0.02, None))
    min_pixels: int = 400
    border_px: int = 4
    max_extent: float = 0.35
    max_image_fraction: float = 0.3


@dataclasses.dataclass
class Region:
    """A proposal: ``mask`` [h, w] bool at the working resolution (every ``step``-th pixel of the image),
    ``box`` (x1, y1, x2, y2) image pixels, ``extents`` [3] sorted 3D extents (metres, 5–95 % of its points
    along its principal axes), ``depth`` median metres, ``pixels`` its area in image pixels, ``source`` how
    it was made ("segment s<scale>" | "merge")."""

    mask: np.ndarray
    box: tuple[float, float, float, float]
    extents: np.ndarray
    depth: float
    pixels: int
    source: str
    step: int = 1

    def image_mask(self, hw: tuple[int, int]) -> np.ndarray:
        """[H, W] bool: the mask at the image's resolution."""
        H, W = hw
        return cv2.resize(self.mask.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)

    def overlap(self, other: "Region") -> float:
        """Mask IoU with another region of the same working resolution (0 when the boxes do not meet)."""
        a, b = self.box, other.box
        if a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]:
            return 0.0
        inter = int(np.logical_and(self.mask, other.mask).sum()) * self.step * self.step
        return inter / max(self.pixels + other.pixels - inter, 1)


@dataclasses.dataclass
class Segmentation:
    """What :func:`propose_regions` finds: the ``regions``, the ``support`` pixels removed (bool, working
    resolution), the support ``planes`` [(unit normal [3] pointing to the camera, offset)]: n·p + d > 0 on
    the camera's side), the working resolution ``step``."""

    regions: list[Region]
    support: np.ndarray
    planes: list[tuple[np.ndarray, float]]
    step: int


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W, 3] camera-frame points of a depth image [H, W] (metres; 0 where missing) seen with K."""
    H, W = depth.shape
    v, u = np.mgrid[:H, :W]
    return np.stack(((u - K[0, 2]) * depth / K[0, 0], (v - K[1, 2]) * depth / K[1, 1], depth), -1)


def fit_plane_ransac(points: np.ndarray, tau: float, iterations: int, rng: np.random.Generator
                     ) -> tuple[np.ndarray, float] | None:
    """Plane (unit normal n [3], offset d: n·p + d = 0) with the most points [N, 3] within ``tau`` · z² + 2 mm
    of it, refined by least squares on its inliers; None with fewer than 3 points."""
    if len(points) < 3:
        return None
    band = tau * points[:, 2] ** 2 + 0.002
    picks = rng.integers(0, len(points), (iterations, 3))
    a, b, c = points[picks[:, 0]], points[picks[:, 1]], points[picks[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals, a = normals[ok] / norm[ok, None], a[ok]
    offsets = -(normals * a).sum(1)
    # All draws against all points in one product: [iterations, N].
    counts = (np.abs(points @ normals.T + offsets) < band[:, None]).sum(0)
    if not len(counts):
        return None
    k = int(np.argmax(counts))
    best = (normals[k], offsets[k])
    inliers = np.abs(points @ best[0] + best[1]) < band
    if inliers.sum() >= 3:
        q = points[inliers]
        centre = q.mean(0)
        normal = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
        best = (normal, float(-normal @ centre))
    return best


def _normals(points: np.ndarray, valid: np.ndarray, depth_step: float, depth_step_rel: float) -> np.ndarray:
    """[h, w, 3] unit normals of organised points [h, w, 3] from central differences of the box-filtered
    points; 0 (unknown) where a neighbour is missing or lies across a depth step (no surface to take a
    normal of: a crease there would only be the step's shadow)."""
    weight = cv2.blur(valid.astype(np.float32), (3, 3))
    smooth = np.stack([cv2.blur(points[..., i] * valid, (3, 3)) for i in range(3)], -1) / np.maximum(weight, 1e-6)[..., None]
    z = points[..., 2]
    du = np.zeros_like(smooth)
    dv = np.zeros_like(smooth)
    du[:, 1:-1] = smooth[:, 2:] - smooth[:, :-2]
    dv[1:-1] = smooth[2:] - smooth[:-2]
    flat = np.ones(valid.shape, bool)
    limit = depth_step + depth_step_rel * z
    flat[:, 1:-1] &= np.abs(z[:, 2:] - z[:, :-2]) < limit[:, 1:-1]
    flat[1:-1] &= np.abs(z[2:] - z[:-2]) < limit[1:-1]
    flat[:, [0, -1]] = flat[[0, -1]] = False
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = valid & flat & (weight > 0.99) & (norm[..., 0] > 1e-12)
    return np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)


def _discontinuities(points: np.ndarray, normals: np.ndarray | None, valid: np.ndarray, depth_step: float,
                     depth_step_rel: float, normal_step_deg: float | None) -> np.ndarray:
    """[h, w] bool: pixels where the surface breaks with a neighbour to the right or below: across a depth
    step the farther pixel (an edge belongs to the surface in front, so a segment keeps its outline), at a
    normal angle both (a crease splits the two faces)."""
    z = points[..., 2]
    edge = np.zeros(valid.shape, bool)
    cos_max = np.cos(np.radians(normal_step_deg)) if normal_step_deg is not None else None
    for dy, dx in ((0, 1), (1, 0)):
        a = (slice(0, z.shape[0] - dy), slice(0, z.shape[1] - dx))
        b = (slice(dy, None), slice(dx, None))
        both = valid[a] & valid[b]
        step = both & (np.abs(z[a] - z[b]) > depth_step + depth_step_rel * np.minimum(z[a], z[b]))
        edge[a] |= step & (z[a] > z[b])
        edge[b] |= step & (z[b] > z[a])
        if cos_max is not None:
            na, nb = normals[a], normals[b]
            known = (np.abs(na).sum(-1) > 0) & (np.abs(nb).sum(-1) > 0)
            crease = both & ~step & known & ((na * nb).sum(-1) < cos_max)
            edge[a] |= crease
            edge[b] |= crease
    return edge


def _extents(points: np.ndarray) -> np.ndarray:
    """[3] sorted extents (metres) of points [N, 3] along their principal axes (5th to 95th percentile)."""
    if len(points) < 4:
        return np.zeros(3)
    centred = points - points.mean(0)
    axes = np.linalg.svd(centred[:: max(1, len(points) // 2000)], full_matrices=False)[2]
    proj = centred @ axes.T
    lo, hi = np.percentile(proj, [5, 95], axis=0)
    return np.sort(hi - lo)[::-1]


def propose_regions(depth: np.ndarray, K: np.ndarray, settings: SegmentationSettings | None = None,
                    exclude: np.ndarray | None = None, seed: int = 0) -> Segmentation:
    """Region proposals of a depth image [H, W] (metres; 0, NaN, inf, negative = missing) seen with K [3, 3].

    Args:
        exclude: bool pixels already explained (accepted objects) at the working resolution ([H, W][::n, ::n]
            with n = ``downsample``): left out of every region.

    Returns:
        :class:`Segmentation`.
    """
    s = settings or SegmentationSettings()
    depth = valid_depth(depth)
    H, W = depth.shape
    n = s.downsample
    small = depth[::n, ::n]
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[:2] /= n
    Ks[0, 2], Ks[1, 2] = K[0, 2] / n, K[1, 2] / n
    points = backproject(small, Ks)
    valid = small > 0
    rng = np.random.default_rng(seed)
    support = np.zeros_like(valid)
    planes = []
    for _ in range(s.max_planes):
        candidates = valid & ~support
        idx = np.flatnonzero(candidates)
        if len(idx) < 3:
            break
        sample = points.reshape(-1, 3)[rng.choice(idx, min(len(idx), 3000), replace=False)]
        plane = fit_plane_ransac(sample, s.plane_tau, s.plane_iterations, rng)
        if plane is None:
            break
        normal, offset = plane
        dist = np.abs(points @ normal + offset)
        inliers = candidates & (dist < s.plane_tau * small ** 2 + 0.002)
        if inliers.sum() < s.min_plane_fraction * valid.size:
            break
        support |= inliers
        planes.append((normal, offset) if offset > 0 else (-normal, -offset))   # the camera (origin) on the + side
    free = valid & ~support
    if exclude is not None:
        free &= ~exclude
    fine = s.scales[0]
    normals = _normals(points, valid, fine[0], fine[1])
    regions: list[Region] = []
    min_small = s.min_pixels / (n * n)

    def add(mask: np.ndarray, source: str) -> None:
        region = _region(mask, points, n, source, s, (H, W))
        if region is not None and not any(region.overlap(r) > 0.9 for r in regions):
            regions.append(region)
    finest = None
    for scale, (step, rel, angle) in enumerate(s.scales):
        edges = _discontinuities(points, normals, valid, step, rel, angle)
        count, labels, stats, _ = cv2.connectedComponentsWithStats((free & ~edges).astype(np.uint8), connectivity=4)
        big = [k for k in range(1, count) if stats[k, cv2.CC_STAT_AREA] >= min_small]
        if finest is None:
            finest = (labels, big)
        for k in big:
            add(labels == k, f"segment s{scale}")
    # Merges of neighbouring segments of the finest scale (one object split by a crease or an occluder).
    labels, big = finest
    ring = np.ones((5, 5), np.uint8)
    keep = set(big)
    pairs = set()
    for k in big:
        near = cv2.dilate((labels == k).astype(np.uint8), ring).astype(bool)
        pairs.update((k, int(j)) for j in np.unique(labels[near]) if j > k and j in keep)
    for a, b in sorted(pairs):
        add((labels == a) | (labels == b), "merge")
    return Segmentation(regions, support, planes, n)


def _region(mask: np.ndarray, points: np.ndarray, n: int, source: str, s: SegmentationSettings,
            image_hw: tuple[int, int]) -> Region | None:
    """The :class:`Region` of a working-resolution mask, None when too small, too large or too extended."""
    pixels = int(mask.sum()) * n * n
    if pixels < s.min_pixels or pixels > s.max_image_fraction * image_hw[0] * image_hw[1]:
        return None
    pts = points[mask]
    extents = _extents(pts)
    if extents[0] > s.max_extent:
        return None
    v, u = np.nonzero(mask)
    box = (float(u.min() * n), float(v.min() * n), float((u.max() + 1) * n), float((v.max() + 1) * n))
    H, W = image_hw
    if min(box[0], box[1], W - box[2], H - box[3]) < s.border_px:
        return None
    return Region(mask=mask, box=box, extents=extents, depth=float(np.median(pts[:, 2])), pixels=pixels,
                  source=source, step=n)
