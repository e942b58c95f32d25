"""Scores of the ``geometric`` model from the sparse viewpoint points of each pose (no rendering).

:func:`observe_view_points` reads the depth image under the surface and contour points of a batch of
poses once; :func:`coarse_scores` (a full estimate's hypotheses: depth agreement × IoU of the visible
outline's box with the detection box) turns those readings into scores in [0, 1]. The published score
of a kept or tracked pose is the fuller :mod:`.verification` of the same points.

Depth agreement of the surface points is :func:`.depth_agreement.depth_agreement`: a point on observed
depth counts for, a point in front of space the sensor saw as free counts against, an occluded point
counts neither — so a lost object (free space) or a fully occluded one (too few points) scores low.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..geometry.boxes import box_iou, masked_boxes
from ..geometry.depth import depth_under_points
from . import kernels
from .depth_agreement import MIN_SAMPLES, depth_agreement
from .sparse_viewpoints import ViewPoints


@dataclasses.dataclass
class ObservedDepth:
    """The depth image under camera-frame points [B, N, 3]: ``depth`` [B, N] metres (0 where the point is
    behind the camera, outside the image or unmeasured), pixel centres ``u``, ``v`` [B, N] (long, clipped
    to the image), ``inside`` [B, N] bool (in front of the camera and inside the image)."""

    depth: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    inside: torch.Tensor


def observed_depth_at(points: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> ObservedDepth:
    """Observed depth under each point (nearest pixel, :func:`~megapose_core.geometry.depth.depth_under_points`).

    Args:
        points: [B, N, 3] camera frame, metres. depth: [H, W] metres (0, NaN, inf, negative = missing).
        K: [3, 3] intrinsics of ``depth``.
    """
    o, u, v, inside = depth_under_points(points.numpy(), depth.numpy(), K.double().numpy())
    o = o.astype(np.float32 if points.dtype == torch.float32 else np.float64)
    return ObservedDepth(torch.from_numpy(o), torch.from_numpy(u), torch.from_numpy(v), torch.from_numpy(inside))


@dataclasses.dataclass
class ObservedViewPoints:
    """Surface points of B poses and the depth under them: ``z`` [B, P] point depth (0 for padding),
    ``observed`` [B, P] (0 = missing), ``u``, ``v`` [B, P] pixels, ``inside`` [B, P] (in the image); the
    same for the contour points: ``contour_z``, ``contour_observed``, ``contour_u``, ``contour_v``,
    ``contour_inside`` [B, C]."""

    z: torch.Tensor
    observed: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    inside: torch.Tensor
    contour_z: torch.Tensor
    contour_observed: torch.Tensor
    contour_u: torch.Tensor
    contour_v: torch.Tensor
    contour_inside: torch.Tensor

    def shifted(self, shift: torch.Tensor) -> "ObservedViewPoints":
        """The points moved by ``shift`` [B] metres in depth (the pixels kept: a small move along the ray)."""
        move = lambda z: torch.where(z > 0, z + shift[:, None], z)  # noqa: E731
        return dataclasses.replace(self, z=move(self.z), contour_z=move(self.contour_z))


def observe_view_points(view_points: ViewPoints, depth: torch.Tensor, K: torch.Tensor) -> ObservedViewPoints:
    """Depth image [H, W] (metres) under the points of ``view_points`` seen with K [3, 3]."""
    surface = observed_depth_at(view_points.points, depth, K)
    contour = observed_depth_at(view_points.contour_points, depth, K)
    z = torch.where(view_points.valid, view_points.points[..., 2], torch.zeros(()))
    cz = torch.where(view_points.contour_valid, view_points.contour_points[..., 2], torch.zeros(()))
    return ObservedViewPoints(z.clamp_min(0), surface.depth, surface.u, surface.v, surface.inside,
                              cz.clamp_min(0), contour.depth, contour.u, contour.v, contour.inside)


def visible_boxes(obs: ObservedViewPoints, tau: torch.Tensor | float) -> torch.Tensor:
    """[B, 4] box (pixel edges) of the surface and contour points that are not occluded (no observed
    depth more than ``tau`` in front of them; missing depth occludes nothing), their pixels clipped to the
    image: a silhouette cut by the image border ends on it, as a detection box of a truncated object does."""
    tau = torch.as_tensor(tau, dtype=obs.z.dtype).reshape(-1, 1)
    z = torch.cat((obs.z, obs.contour_z), 1)
    o = torch.cat((obs.observed, obs.contour_observed), 1)
    seen = (z > 0) & ((o == 0) | (o > z - tau))
    u = torch.cat((obs.u, obs.contour_u), 1).numpy()
    v = torch.cat((obs.v, obs.contour_v), 1).numpy()
    return torch.from_numpy(masked_boxes(seen.numpy(), u, v))


def coarse_scores(obs: ObservedViewPoints, tau: torch.Tensor | float, boxes: torch.Tensor) -> torch.Tensor:
    """[B] score of full-estimate hypotheses: depth agreement of the surface points within ``tau`` (float
    or [B]) × IoU of the visible points' box with ``boxes`` ([B, 4] or [4], the detection box clipped to
    the image)."""
    agreement = depth_agreement(obs.z, obs.observed, tau)
    iou = box_iou(visible_boxes(obs, tau).numpy(), torch.as_tensor(boxes).double().numpy())
    return agreement.score * torch.from_numpy(iou).to(agreement.score.dtype)


def score_hypotheses(viewpoints, label_idx: torch.Tensor, TCO: torch.Tensor, boxes: torch.Tensor,
                     tau: torch.Tensor | float, depth: torch.Tensor, K: torch.Tensor, with_shift: bool
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """(scores [N], depth shifts [N] metres) of hypotheses TCO [N, 4, 4] of objects ``label_idx`` [N] of the
    :class:`~.sparse_viewpoints.SparseViewpointSet` ``viewpoints``: :func:`coarse_scores` of their nearest
    viewpoint's points (after :func:`.depth_agreement.depth_shift` with ``with_shift``; else shifts are 0),
    in one compiled loop (:func:`.kernels.coarse_scores`; this module's torch functions are its reference)."""
    N = TCO.shape[0]
    scores, shifts = np.zeros(N), np.zeros(N)
    tau = np.broadcast_to(np.asarray(tau.numpy() if torch.is_tensor(tau) else tau, dtype=np.float64), (N,))
    boxes = np.broadcast_to(np.asarray(boxes.numpy() if torch.is_tensor(boxes) else boxes, dtype=np.float64), (N, 4))
    kernels.coarse_scores(viewpoints.view_directions, viewpoints.points, viewpoints.point_valid,
                          viewpoints.contour_points, viewpoints.contour_valid, label_idx.numpy().astype(np.int64),
                          np.ascontiguousarray(TCO.double().numpy()), np.ascontiguousarray(boxes),
                          np.ascontiguousarray(tau), np.ascontiguousarray(depth.numpy(), dtype=np.float32),
                          np.ascontiguousarray(K.double().numpy().reshape(3, 3)), bool(with_shift), MIN_SAMPLES,
                          scores, shifts)
    return torch.from_numpy(scores), torch.from_numpy(shifts)
