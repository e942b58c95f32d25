"""Objects found with no detector: the geometric model looks for its meshes in one RGB-D frame and keeps
only what its score verifies (``docs/geometric_model.md``, "Search without a detector").

1. **Regions** (:mod:`.segmentation`): support planes removed, the rest split at depth and normal
   discontinuities at two scales, neighbouring segments also merged.
2. **Pairs**: each region with each mesh whose 3D size fits it (the region's largest extent at most the
   mesh's diameter, at least ``min_extent_fraction`` of the mesh's largest extent: a visible part of it).
3. **Screening**: every pair estimated in one batch with a cheap setting (72 rotations, a few ICP rounds).
4. **Greedy acceptance**: the best screened pair not in conflict gets a full estimate (the estimator's own
   settings); at or above ``score_threshold`` it is accepted and its pixels are explained away (the
   regions it covers are used up); a label is accepted at most its ``max_instances`` times. Then the
   frame is segmented again without the explained pixels (an object merged with an accepted one comes
   out alone) and the search goes on, until nothing verifies.

Everything returns in one :class:`~megapose_core.estimation.results.SearchResult`: the accepted poses
(scores ≥ threshold), the proposals tried (box, label, score: what a node publishes for RViz), timings.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Mapping, Sequence

import cv2
import numpy as np
import torch

from ..estimation.results import Detection, PoseEstimate, Proposal, SearchResult
from ..geometry.depth import sample_depth, valid_depth
from ..geometry.pixels import camera_to_pixels
from .segmentation import Region, SegmentationSettings, propose_regions


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """Knobs of the search (module docstring).

    Attributes:
        segmentation: the region proposals (:class:`~.segmentation.SegmentationSettings`).
        screen_grid, screen_hypotheses, screen_finalists, screen_rounds: the cheap estimate of every pair.
        screen_floor: pairs screened below this are not given a full estimate.
        labels_per_region: full estimates of a region: its best screened meshes, at most this many.
        max_full_estimates: full estimates per frame at most (the slow step).
        min_extent_fraction: a region smaller than this fraction of a mesh's largest extent is no view of it.
        size_slack: a region may be this much larger than the mesh's diameter (+ 1 cm: sensor noise, edges).
        used_fraction: a region this much explained by accepted objects is used up.
        max_rounds: segmentations of the frame (the first, then again without the explained pixels).
        max_penetration: a pose with more than ``penetration_fraction`` of its mesh's vertices this far
            (metres) beyond a support plane passes through the table: impossible, not accepted.
        max_outside: a pose with more of its visible surface outside the image is not accepted: an object
            cut by the image border is a guess, not a find.
    """

    segmentation: SegmentationSettings = dataclasses.field(default_factory=SegmentationSettings)
    screen_grid: int = 72
    screen_hypotheses: int = 24
    screen_finalists: int = 3
    screen_rounds: int = 2
    screen_floor: float = 0.1
    labels_per_region: int = 2
    max_full_estimates: int = 24
    min_extent_fraction: float = 0.5
    size_slack: float = 1.1
    used_fraction: float = 0.5
    max_rounds: int = 3
    max_penetration: float = 0.02
    penetration_fraction: float = 0.05
    max_outside: float = 0.1


def mesh_sizes(mesh_vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """(sorted principal extents [3], diameter) of mesh vertices [N, 3] (metres)."""
    centred = mesh_vertices - mesh_vertices.mean(0)
    axes = np.linalg.svd(centred[:: max(1, len(centred) // 5000)], full_matrices=False)[2]
    proj = centred @ axes.T
    extents = np.sort(proj.max(0) - proj.min(0))[::-1]
    return extents, float(np.linalg.norm(extents))


def size_fits(region: Region, extents: np.ndarray, diameter: float, s: SearchSettings) -> bool:
    """Whether a region (its sorted extents e) can be a view of a mesh of sorted ``extents`` m: e1 and e2 at
    most ``size_slack`` times m1 and m2 (+ 1.5 cm: sensor noise, edges), e1 at least
    ``min_extent_fraction`` of m1 (the visible part of a view spans most of the object)."""
    e = region.extents
    return bool(e[0] <= s.size_slack * extents[0] + 0.015 and e[1] <= s.size_slack * extents[1] + 0.015
                and e[0] >= s.min_extent_fraction * extents[0])


def penetrates_support(mesh_vertices: np.ndarray, TCO: np.ndarray, planes, s: SearchSettings) -> bool:
    """Whether the mesh (vertices [N, 3] metres) at TCO [4, 4] passes through a support plane: more than
    ``penetration_fraction`` of its vertices further than ``max_penetration`` beyond one."""
    V = mesh_vertices @ TCO[:3, :3].T + TCO[:3, 3]
    for normal, offset in planes:
        beyond = -(V @ normal + offset)
        if (beyond > s.max_penetration).mean() > s.penetration_fraction:
            return True
    return False


def outside_fraction(estimator, pose: PoseEstimate, K: np.ndarray, hw: tuple[int, int]) -> float:
    """Fraction of the pose's visible surface points (its nearest viewpoint's) that fall outside the image."""
    H, W = hw
    label_idx = estimator.viewpoints.label_indices([pose.label])
    vp = estimator.viewpoints.view_points(label_idx, torch.from_numpy(pose.TCO[None]).float())
    points = vp.points[0].numpy().astype(np.float64)[vp.valid[0].numpy()]
    u, v = camera_to_pixels(points, K)
    inside = (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    return float(1.0 - inside.mean()) if len(inside) else 1.0


def explained_pixels(estimator, pose: PoseEstimate, depth: np.ndarray, K: np.ndarray, band: float = 0.02
                     ) -> np.ndarray:
    """[H, W] bool: the pixels a pose explains — its visible surface points whose observed depth agrees
    within ``band``, each spread over the spacing of the points (no render)."""
    H, W = depth.shape
    label_idx = estimator.viewpoints.label_indices([pose.label])
    vp = estimator.viewpoints.view_points(label_idx, torch.from_numpy(pose.TCO[None]).float())
    points = vp.points[0].numpy().astype(np.float64)[vp.valid[0].numpy()]
    u, v = camera_to_pixels(points, K)
    observed, inside = sample_depth(depth, u, v)
    agree = inside & (np.abs(observed - points[:, 2]) < band)
    mask = np.zeros((H, W), np.uint8)
    if not agree.any():
        return mask.astype(bool)
    ui, vi = np.rint(u[agree]).astype(np.int64), np.rint(v[agree]).astype(np.int64)
    mask[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)] = 1
    spread = (u[agree].max() - u[agree].min() + 1) * (v[agree].max() - v[agree].min() + 1)
    radius = int(np.ceil(np.sqrt(spread / max(agree.sum(), 1))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask, kernel).astype(bool)


def search_objects(estimator, rgb: np.ndarray, K: np.ndarray, depth: np.ndarray,
                   targets: Mapping[str, int] | None = None, score_threshold: float = 0.3,
                   known: Sequence[tuple[str, np.ndarray]] = (), settings: SearchSettings | None = None
                   ) -> SearchResult:
    """The search of the module docstring.

    Args:
        estimator: a :class:`~megapose_core.geometric.estimator.GeometricPoseEstimator`.
        rgb: [H, W, 3] uint8. K: [3, 3]. depth: [H, W] metres (0 / NaN = missing).
        targets: label -> most instances to accept (default: every mesh of the estimator, once).
        score_threshold: accept at or above this verification score.
        known: (label, TCO [4, 4]) of objects already known (a node's tracks): their pixels are explained
            from the start and they count against their label's instances.

    Raises:
        ValueError: a target without a mesh.
    """
    s = settings or SearchSettings()
    t0 = time.perf_counter()
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    depth = valid_depth(depth)
    targets = dict(targets) if targets is not None else {label: 1 for label in estimator.labels}
    unknown = [label for label in targets if label not in estimator.mesh_db]
    if unknown:
        raise ValueError(f"no mesh for the search targets {unknown} (known: {', '.join(estimator.labels[:10])})")
    sizes = {label: mesh_sizes(estimator.mesh_db[label].vertices) for label in targets}
    screen = dataclasses.replace(estimator.settings, so3_grid_size=s.screen_grid, n_pose_hypotheses=s.screen_hypotheses,
                                 n_finalists=s.screen_finalists, n_refiner_iterations=s.screen_rounds)
    timings = {"segmentation": 0.0, "screening": 0.0, "estimate": 0.0}
    accepted: list[PoseEstimate] = []
    proposals: list[Proposal] = []
    counts = {label: 0 for label in targets}
    explained = np.zeros(depth.shape, bool)
    for label, TCO in known:
        if label in counts:
            counts[label] += 1
        if label in estimator.mesh_db:
            explained |= explained_pixels(estimator, PoseEstimate(label, np.asarray(TCO, dtype=np.float64)), depth, K)
    step = s.segmentation.downsample
    tried: list[Region] = []
    n_regions = n_pairs = full_estimates = 0
    first = None
    found = 0
    for round_index in range(s.max_rounds):
        if all(counts[label] >= n for label, n in targets.items()):
            break
        t = time.perf_counter()
        segmentation = propose_regions(depth, K, s.segmentation,
                                       exclude=explained[::step, ::step] if explained.any() else None)
        first = first or segmentation
        regions = [r for r in segmentation.regions if not any(r.overlap(old) > 0.9 for old in tried)]
        tried += regions
        timings["segmentation"] += time.perf_counter() - t
        pairs = [(r, label) for r in regions for label in targets
                 if counts[label] < targets[label] and size_fits(r, *sizes[label], s)]
        n_regions += len(regions)
        n_pairs += len(pairs)
        if not pairs:
            continue
        t = time.perf_counter()
        screened = estimator.estimate(rgb, K, [Detection(label, r.box) for r, label in pairs], depth=depth,
                                      settings=screen)
        timings["screening"] += time.perf_counter() - t
        props = [Proposal(r.box, label, float(e.score) if e.ok else 0.0) for (r, label), e in zip(pairs, screened)]
        proposals += props
        # The best screened pairs (at most labels_per_region of each region) get a full estimate, in one batch.
        chosen, per_region = [], {}
        for i in sorted(range(len(pairs)), key=lambda i: -props[i].score):
            region = id(pairs[i][0])
            if props[i].score < s.screen_floor or len(chosen) >= s.max_full_estimates - full_estimates:
                break
            if per_region.get(region, 0) < s.labels_per_region:
                per_region[region] = per_region.get(region, 0) + 1
                chosen.append(i)
        if not chosen:
            break
        t = time.perf_counter()
        full = estimator.estimate(rgb, K, [Detection(pairs[i][1], pairs[i][0].box) for i in chosen], depth=depth)
        timings["estimate"] += time.perf_counter() - t
        full_estimates += len(chosen)
        candidates = []
        for i, result in zip(chosen, full):
            label = pairs[i][1]
            ok = (result.ok and result.score >= score_threshold
                  and outside_fraction(estimator, result, K, depth.shape) <= s.max_outside
                  and not penetrates_support(estimator.mesh_db[label].vertices, result.TCO, first.planes, s))
            props[i].score = float(result.score) if ok else 0.0
            if ok:
                candidates.append((result.score, i, result))
        # Greedy: the best verified pose first, its pixels explained away, a region and a label used up.
        used = set()
        explained_small = explained[::step, ::step]
        found = 0
        for _, i, result in sorted(candidates, key=lambda c: -c[0]):
            region, label = pairs[i]
            if counts[label] >= targets[label] or id(region) in used:
                continue
            if (region.mask & explained_small).sum() * step * step > s.used_fraction * region.pixels:
                continue
            props[i].accepted = True
            accepted.append(result)
            counts[label] += 1
            found += 1
            explained |= explained_pixels(estimator, result, depth, K)
            explained_small = explained[::step, ::step]
            used.add(id(region))
        if not found:
            break
    timings["total"] = time.perf_counter() - t0
    accepted.sort(key=lambda r: -r.score)
    return SearchResult(accepted, proposals, timings, n_regions, n_pairs)
