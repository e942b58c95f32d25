"""Verification of a pose against one RGB-D observation: the score of the training-free ``geometric`` model,
a number in [0, 1] that a robot can threshold (0.3, the node's ``score_threshold``: at or above, the pose
is confirmed by the sensor; below, it is not).

Depth agreement alone cannot tell a right pose from a wrong one: any surface of about the right size (a
piece of table, another object) agrees with some pose of the mesh. The verification adds the evidence
that such a surface lacks:

* **outline** — where the model's silhouette ends, the observed depth must jump: to the background behind
  or to an occluder in front. A surface that continues smoothly past the outline is part of a larger
  surface, not this object.
* **colour** — where the mesh has colours, the image's colours over the visible, depth-confirmed surface
  must be the mesh's (chromaticity, robust to the brightness of the lighting).
* **coverage** — the visible surface must explain the detection box (IoU of its box with the detection
  box, full estimates only).

Input contract (all torch tensors, one pose per batch entry ``b``; float32 or float64; camera frame =
OpenCV axes, metres):

* :class:`PoseSamples` — what the model predicts at the pose, as point samples (the model takes them from
  its sparse viewpoint model, :mod:`.pose_samples`; renders give them equally well):

  - ``points`` [B, N, 3]: visible surface points in the camera frame (hidden-surface removed: the front
    surface only); ``valid`` [B, N] bool (padding = False).
  - ``colors`` [B, N, 3] in [0, 1] (RGB of the mesh at the points; NaN where not looked up), or None;
    ``has_color`` [B] bool: whether the mesh of pose b has real colours (an uncoloured mesh skips the
    colour term).
  - ``contour_points`` [B, M, 3]: points of the silhouette outline (the last surface point inside it),
    camera frame; ``contour_dirs`` [B, M, 2]: unit outward normal of the outline in the image plane
    (u, v; pointing away from the object); ``contour_valid`` [B, M] bool.

* :class:`Frame` — ``depth`` [H, W] metres (0, NaN, inf and negative values = no measurement),
  ``rgb`` [H, W, 3] uint8 (or float in [0, 1]), ``K`` [3, 3] of that image (:func:`frame_of` wraps
  numpy images without copying them).
* ``boxes`` [B, 4] (x1, y1, x2, y2) detection boxes, or None (tracking: no coverage term).

:func:`verify` returns a :class:`Verification`: per-term values [B] and the combined ``score`` [B]. The
terms and their calibration are described in ``docs/geometric_model.md`` ("Score").
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..geometry.boxes import box_iou, masked_boxes
from ..geometry.depth import sample_depth, sample_image
from ..geometry.pixels import camera_to_pixels
from .depth_agreement import MIN_SAMPLES, depth_agreement


@dataclasses.dataclass
class PoseSamples:
    """Model samples at B poses (module docstring): ``points`` [B, N, 3], ``valid`` [B, N], ``colors``
    [B, N, 3] or None, ``has_color`` [B], ``contour_points`` [B, M, 3], ``contour_dirs`` [B, M, 2],
    ``contour_valid`` [B, M]."""

    points: torch.Tensor
    valid: torch.Tensor
    colors: torch.Tensor | None
    has_color: torch.Tensor
    contour_points: torch.Tensor
    contour_dirs: torch.Tensor
    contour_valid: torch.Tensor

    def __post_init__(self):
        B, N = self.points.shape[:2]
        assert self.points.shape == (B, N, 3), f"points must be [B, N, 3], got {tuple(self.points.shape)}"
        assert self.valid.shape == (B, N), f"valid must be [B, N] = {(B, N)}, got {tuple(self.valid.shape)}"
        assert self.colors is None or self.colors.shape == (B, N, 3), "colors must be [B, N, 3] like points"
        assert self.has_color.shape == (B,), f"has_color must be [B] = {(B,)}"
        M = self.contour_points.shape[1]
        assert self.contour_points.shape == (B, M, 3), "contour_points must be [B, M, 3]"
        assert self.contour_dirs.shape == (B, M, 2), "contour_dirs must be [B, M, 2]"
        assert self.contour_valid.shape == (B, M), "contour_valid must be [B, M]"


@dataclasses.dataclass
class Frame:
    """One RGB-D frame: ``depth`` [H, W] metres (0, NaN, inf, negative = missing), ``rgb`` [H, W, 3] uint8 or
    float in [0, 1], ``K`` [3, 3]."""

    depth: torch.Tensor
    rgb: torch.Tensor
    K: torch.Tensor


def frame_of(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray) -> Frame:
    """:class:`Frame` of a depth image [H, W] metres (0, NaN, inf, negative = missing), an RGB image
    [H, W, 3] uint8 and K [3, 3]; no copy of the images (the invalid depth values are cleaned where they
    are read, :func:`~megapose_core.geometry.depth.sample_depth`)."""
    return Frame(torch.from_numpy(np.asarray(depth, dtype=np.float32)),
                 torch.from_numpy(np.asarray(rgb, dtype=np.uint8)),
                 torch.as_tensor(np.asarray(K, dtype=np.float64).reshape(3, 3)))


@dataclasses.dataclass
class VerificationSettings:
    """Bands and calibration of the verification (``docs/geometric_model.md``, "Score").

    Attributes:
        depth_tau: depth agreement band of the surface samples (metres; sensor noise + pose error).
        contour_tau: band within which the observed depth just inside the outline confirms it (metres).
        jump: smallest observed depth step across the outline that counts as the object's edge (metres).
        contour_inside_px: the observed depth "inside" is read this many pixels inward of the outline.
        contour_outside_px: ... and "outside" at these distances outward (a jump at any of them counts).
        min_contour: fewer confirmed outline samples: the outline term is ``outline_prior``.
        outline_prior: outline value without enough confirmed outline samples (mostly occluded objects).
        chroma_mismatch: chromaticity difference (r, g of r+g+b normalised colour) at which a sample
            counts as a full mismatch.
        min_color: fewer depth-confirmed coloured samples: no colour term.
        dark: image or mesh colours darker than this (mean of r, g, b) carry no chromaticity.
        weights: the combination (``docs/geometric_model.md``, "Score"): score = sigmoid(intercept +
            w_depth · ln(max(depth, depth_floor)) + w_coverage · coverage + w_outline · √min(outline / outline_full,
            1) + w_color · √min(color / color_full, 1) − w_hidden · hidden), fitted by
            ``scripts/score_distributions.py --fit`` on the cases it lists (logistic regression with
            non-negative weights, then the intercept moved so that 0.3 lies in the middle of the gap
            between right and wrong poses).
        depth_floor: the depth agreement is read as at least this in the combination (no surface at all
            costs a bounded amount, like any other term).
        outline_full, color_full: outline and colour terms from which on they count fully (right poses
            reach them; above, more says nothing more). Below, the square root makes the first part of
            the way count most: an outline with no edge at all or colours that match nowhere weigh much
            more than one that is partly confirmed.
        color_neutral: the colour term of a mesh without colours (or with too few usable samples).
    """

    depth_tau: float = 0.01
    contour_tau: float = 0.02
    jump: float = 0.02
    contour_inside_px: float = 2.0
    contour_outside_px: tuple[float, ...] = (3.0, 6.0)
    min_contour: int = 10
    outline_prior: float = 0.3
    chroma_mismatch: float = 0.085
    min_color: int = 20
    dark: float = 0.08
    weights: tuple[float, float, float, float, float, float] = (-8.11, 2.5, 3.63, 3.16, 2.78, 2.24)
    depth_floor: float = 0.02
    outline_full: float = 0.45
    color_full: float = 0.6
    color_neutral: float = 0.6


WEIGHT_NAMES = ("intercept", "depth", "coverage", "outline", "color", "hidden")


def combined_score(depth: np.ndarray, coverage: np.ndarray, outline: np.ndarray, color: np.ndarray,
                   hidden: np.ndarray, s: "VerificationSettings") -> np.ndarray:
    """[B] score in [0, 1] of the terms [B] (``color`` NaN: ``color_neutral``): a logistic combination in
    which a weak term costs a bounded amount and strong others can make up for it (``weights``)."""
    return score_and_rank(depth, coverage, outline, color, hidden, s)[0]


def combination_features(depth, coverage, outline, color, hidden, s: "VerificationSettings",
                         saturate: bool = True) -> np.ndarray:
    """[B, 5] what the combination weighs (the order of ``weights[1:]``): ln depth, coverage, the square
    roots of outline and colour divided by their ``*_full`` values and (``saturate``) capped at 1, −hidden."""
    color = np.where(np.isfinite(color), color, s.color_neutral)
    cap = 1.0 if saturate else np.inf
    part = lambda x, full: np.sqrt(np.minimum(np.maximum(np.asarray(x, dtype=np.float64), 0) / full, cap))  # noqa: E731
    return np.stack((np.log(np.maximum(depth, s.depth_floor)), np.asarray(coverage, dtype=np.float64),
                     part(outline, s.outline_full), part(color, s.color_full), -np.asarray(hidden, dtype=np.float64)), -1)


def score_and_rank(depth, coverage, outline, color, hidden, s: "VerificationSettings") -> tuple[np.ndarray, np.ndarray]:
    """(score, rank) [B] of the terms [B]. ``score``: :func:`combined_score`. ``rank``: the combination's logit
    without the saturation, what orders poses of one detection (above ``outline_full`` a better outline,
    above ``color_full`` better colours still tell a right pose from a turned one, although both are
    confirmed). The features are computed once: √min(x, 1) = min(√x, 1), the saturated features are the
    unsaturated ones capped."""
    features = combination_features(depth, coverage, outline, color, hidden, s, saturate=False)
    w = np.asarray(s.weights[1:])
    rank = features @ w
    features[:, 2:4] = np.minimum(features[:, 2:4], 1.0)
    return 1.0 / (1.0 + np.exp(-(features @ w + s.weights[0]))), rank


@dataclasses.dataclass
class Verification:
    """Per pose [B]: ``depth`` agreement in [0, 1]; ``outline`` fraction of confirmed outline samples with a
    depth jump (``n_contour`` of them); ``color`` similarity in [0, 1] (NaN: no colour term, ``n_color``
    samples); ``coverage`` IoU of the visible surface's box with the detection box (1 without boxes);
    ``measured`` fraction of the valid surface samples with an observed depth; ``hidden`` fraction of the
    measured samples behind an observed surface inside the box of the visible ones; ``score`` the combined
    calibrated score in [0, 1]; ``rank`` (:func:`score_and_rank`) orders poses of one object; ``visible``
    [B, N] bool surface samples not occluded."""

    depth: torch.Tensor
    outline: torch.Tensor
    n_contour: torch.Tensor
    color: torch.Tensor
    n_color: torch.Tensor
    coverage: torch.Tensor
    measured: torch.Tensor
    hidden: torch.Tensor
    score: torch.Tensor
    rank: torch.Tensor
    visible: torch.Tensor

    TERMS = ("depth", "outline", "n_contour", "color", "n_color", "coverage", "measured", "hidden", "score")

    def terms(self, b: int) -> dict:
        """The terms of pose b as plain floats (for logs and plots)."""
        return self.all_terms()[b]

    def all_terms(self) -> list[dict]:
        """The terms of every pose, as plain floats: one dict per pose, the keys of :meth:`terms`."""
        columns = [[float(x) for x in getattr(self, k).tolist()] for k in self.TERMS]
        return [dict(zip(self.TERMS, row)) for row in zip(*columns)]


def _outline_support(points: np.ndarray, dirs: np.ndarray, valid: np.ndarray, depth: np.ndarray, K: np.ndarray,
                     s: VerificationSettings) -> tuple[np.ndarray, np.ndarray]:
    """(fraction [B] of the confirmed outline samples across which the observed depth jumps, number [B] of
    confirmed samples) of outline points [B, M, 3] with outward directions [B, M, 2], ``valid`` [B, M].

    An outline sample at model depth z is *confirmed* when the observed depth ``o_in`` just inside it is
    within ``contour_tau`` of z, *occluded* when it is in front (then it says nothing), and otherwise
    refuted (counted, without a jump). Across a confirmed sample the depth *jumps* when, at one of the
    outward distances, the observed depth is missing (sensors lose depth at edges), outside the image
    (the object is cut by the border: not counted), or more than ``jump`` away from ``o_in``.
    """
    u, v = camera_to_pixels(points, K)
    z = points[..., 2]
    du, dv = dirs[..., 0], dirs[..., 1]
    o_in, in_ok = sample_depth(depth, u - s.contour_inside_px * du, v - s.contour_inside_px * dv)
    measured = valid & in_ok & (o_in > 0)
    occluded = measured & (o_in < z - s.contour_tau)
    confirmed = measured & (np.abs(o_in - z) < s.contour_tau)
    jumps = np.zeros_like(confirmed)
    out_of_view = np.zeros_like(confirmed)
    for px in s.contour_outside_px:
        o_out, out_ok = sample_depth(depth, u + px * du, v + px * dv)
        out_of_view |= ~out_ok
        jumps |= out_ok & ((o_out <= 0) | (np.abs(o_out - o_in) > s.jump))
    counted = measured & ~occluded & ~(out_of_view & ~jumps)
    n = counted.sum(1)
    support = (confirmed & jumps & counted).sum(1).astype(np.float64)
    fraction = np.where(n >= s.min_contour, support / np.maximum(n, 1), s.outline_prior)
    return fraction, n


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    """[..., 2] (r, g) / (r + g + b) of colours [..., 3] in [0, 1] (brightness-free colour)."""
    return rgb[..., :2] / np.maximum(rgb.sum(-1, keepdims=True), 1e-6)


def _color_similarity(points: np.ndarray, colors: np.ndarray | None, has_color: np.ndarray, rgb: np.ndarray,
                      K: np.ndarray, agree: np.ndarray, s: VerificationSettings) -> tuple[np.ndarray, np.ndarray]:
    """(similarity [B] in [0, 1] of image and mesh colours over the depth-confirmed samples ``agree``
    [B, N], NaN without colours or with fewer than ``min_color`` usable samples; their number [B]).

    Per sample: max(0, 1 − (|Δ chromaticity| / ``chroma_mismatch``)²) (the weight of the depth agreement);
    samples where either colour is dark carry no chromaticity and are left out. The mean over the samples
    is the similarity."""
    B = points.shape[0]
    if colors is None:
        return np.full(B, np.nan), np.zeros(B, np.int64)
    u, v = camera_to_pixels(points, K)
    image_rgb, inside = sample_image(rgb, u, v)
    image_rgb = image_rgb.astype(np.float64) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    usable = (agree & inside & has_color[:, None] & np.isfinite(colors).all(-1)
              & (image_rgb.mean(-1) > s.dark) & (colors.mean(-1) > s.dark))
    diff2 = ((_chromaticity(image_rgb) - _chromaticity(colors)) ** 2).sum(-1)
    per_sample = np.maximum(1 - diff2 * (1 / s.chroma_mismatch ** 2), 0)
    n = usable.sum(1)
    mean = np.where(usable, per_sample, 0).sum(1) / np.maximum(n, 1)
    return np.where(n >= s.min_color, mean, np.nan), n


def _hidden_fraction(u: np.ndarray, v: np.ndarray, measured: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """[B] fraction of the measured samples [B, N] that are occluded (observed surface in front of them)
    inside the box of the measured samples that are not: where a pose's surface is hidden among its own
    visible points, behind the surface that those points claim as the object's. An occluder covers an
    object from outside; a wrong mesh sunk into a real object is hidden behind that object itself."""
    seen = measured & ~occluded
    big = np.finfo(np.float64).max
    x1 = np.where(seen, u, big).min(-1, keepdims=True)
    x2 = np.where(seen, u, -big).max(-1, keepdims=True)
    y1 = np.where(seen, v, big).min(-1, keepdims=True)
    y2 = np.where(seen, v, -big).max(-1, keepdims=True)
    inside = (u >= x1) & (u <= x2) & (v >= y1) & (v <= y2)
    return (occluded & inside).sum(-1) / np.maximum(measured.sum(-1), 1)


TERM_COLUMNS = ("depth", "measured", "hidden", "outline", "n_contour", "color", "n_color")   # of the [B, 7] terms


def _terms_numpy(points, valid, colors, has_color, contour_points, contour_dirs, contour_valid, depth, rgb, K,
                 s: VerificationSettings):
    """The per-pose terms in numpy, the reference of :func:`.kernels.verification_terms` (same inputs as
    numpy arrays, ``colors`` None without colours). Returns (u [B, N], v [B, N], visible [B, N], terms [B, 7]
    in the order of ``TERM_COLUMNS``)."""
    u, v = camera_to_pixels(points, K)
    observed, _ = sample_depth(depth, u, v)
    z = np.where(valid, points[..., 2], 0.0)
    agreement = depth_agreement(torch.from_numpy(z), torch.from_numpy(observed), s.depth_tau)
    seen = valid & (observed > 0)
    agree = seen & (np.abs(observed - z) < s.depth_tau)
    occluded = seen & (observed <= z - s.depth_tau)
    measured = seen.sum(1) / np.maximum(valid.sum(1), 1)
    hidden = _hidden_fraction(u, v, seen, occluded)
    outline, n_contour = _outline_support(contour_points, contour_dirs, contour_valid, depth, K, s)
    color, n_color = _color_similarity(points, colors, has_color, rgb, K, agree, s)
    terms = np.stack((agreement.score.numpy(), measured, hidden, outline, n_contour, color, n_color), -1)
    return u, v, agreement.visible.numpy(), terms.astype(np.float64)


def _terms_compiled(points, valid, colors, has_color, contour_points, contour_dirs, contour_valid, depth, rgb, K,
                    s: VerificationSettings):
    """:func:`_terms_numpy` by :func:`.kernels.verification_terms` (one compiled pass per pose)."""
    from . import kernels
    B, N = valid.shape
    c64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    u, v = np.empty((B, N)), np.empty((B, N))
    visible, terms = np.empty((B, N), dtype=np.bool_), np.empty((B, 7))
    use_color = colors is not None
    kernels.verification_terms(
        c64(points), np.ascontiguousarray(valid, dtype=np.bool_), c64(colors) if use_color else np.zeros((B, N, 3)),
        np.ascontiguousarray(has_color, dtype=np.bool_) if use_color else np.zeros(B, dtype=np.bool_),
        c64(contour_points), c64(contour_dirs), np.ascontiguousarray(contour_valid, dtype=np.bool_),
        np.ascontiguousarray(depth, dtype=np.float32), np.ascontiguousarray(rgb),
        255.0 if rgb.dtype == np.uint8 else 1.0, c64(K), float(s.depth_tau), float(s.contour_tau), float(s.jump),
        float(s.contour_inside_px), np.asarray(s.contour_outside_px, dtype=np.float64), int(s.min_contour),
        float(s.outline_prior), float(s.chroma_mismatch), int(s.min_color), float(s.dark), MIN_SAMPLES,
        u, v, visible, terms)
    if not use_color:
        terms[:, 5], terms[:, 6] = np.nan, 0
    return u, v, visible, terms


def verify(samples: PoseSamples, obs: Frame, boxes: torch.Tensor | None = None,
           settings: VerificationSettings | None = None, compiled: bool = True) -> Verification:
    """Verification of B poses (module docstring for the input contract).

    Args:
        samples: :class:`PoseSamples` of the B poses. obs: the frame.
        boxes: [B, 4] detection boxes (x1, y1, x2, y2) of full estimates, or None (tracking).
        settings: :class:`VerificationSettings`.
        compiled: the terms by the compiled kernel (False: by numpy, its reference; the same to ~1e-15).

    Returns:
        :class:`Verification`; ``score`` = :func:`combined_score` of its terms.
    """
    s = settings or VerificationSettings()
    dtype = samples.points.dtype
    # numpy (or one compiled loop) inside: for a few thousand samples the per-operation cost of torch would
    # dominate.
    as64 = lambda x: x.numpy().astype(np.float64, copy=False)  # noqa: E731
    points, valid = as64(samples.points), samples.valid.numpy()
    colors = None if samples.colors is None else as64(samples.colors)
    terms_of = _terms_compiled if compiled else _terms_numpy
    u, v, visible, terms = terms_of(points, valid, colors, samples.has_color.numpy(), as64(samples.contour_points),
                                    as64(samples.contour_dirs), samples.contour_valid.numpy(), obs.depth.numpy(),
                                    obs.rgb.numpy(), obs.K.double().numpy(), s)
    depth_score, measured, hidden, outline, n_contour, color, n_color = terms.T
    if boxes is not None:
        # Samples beyond the image border count at the border: an object cut by the border fills the
        # (clipped) box of its whole silhouette, as a detector's amodal box clipped to the image.
        H, W = obs.depth.shape
        vis_box = masked_boxes(visible, np.clip(u, 0, W - 1), np.clip(v, 0, H - 1))
        coverage = box_iou(vis_box, boxes.double().numpy())
    else:
        coverage = np.ones(len(points))
    score, rank = score_and_rank(depth_score, coverage, outline, color, hidden, s)
    out = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)).to(dtype)  # noqa: E731
    count = lambda x: torch.from_numpy(np.ascontiguousarray(x).astype(np.int64))  # noqa: E731
    return Verification(depth=out(depth_score), outline=out(outline), n_contour=count(n_contour),
                        color=out(color), n_color=count(n_color), coverage=out(coverage),
                        measured=out(measured), hidden=out(hidden), score=out(score),
                        rank=out(rank), visible=torch.from_numpy(visible))
