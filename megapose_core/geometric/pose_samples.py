"""The model samples that :mod:`.verification` checks — visible surface points with the mesh's colour there,
and the silhouette outline with its outward direction — taken with no render from the points of the
nearest viewpoint of the mesh's sparse viewpoint model (:func:`samples_from_view_points`; what the estimate
and the tracking step use). The tests build the same samples from renders (``test/render_samples.py``)."""
from __future__ import annotations

import numpy as np
import torch

from ..geometry.pixels import camera_to_pixels
from .sparse_viewpoints import ViewPoints
from .verification import PoseSamples


def samples_from_view_points(vp: ViewPoints, K: torch.Tensor, has_color: torch.Tensor) -> PoseSamples:
    """:class:`~.verification.PoseSamples` of B poses with no render: the surface and outline points of each
    pose's nearest viewpoint (:meth:`~.sparse_viewpoints.SparseViewpointSet.view_points`), already in the
    camera frame.

    Args:
        vp: the view points of the B poses (``points`` [B, P, 3], ``contour_points`` [B, C, 3], ...).
        K: [3, 3] of the camera image. has_color: [B] bool, whether each mesh has colours.

    The outline's outward image-plane direction is the projection of the viewpoint's 3D outward direction
    at each outline point (a 1 mm step, projected with K).
    """
    c = vp.contour_points.double()
    Kd = K.double().numpy()
    u0, v0 = camera_to_pixels(c.numpy(), Kd)
    u1, v1 = camera_to_pixels((c + 1e-3 * vp.contour_directions.double()).numpy(), Kd)
    dirs = torch.from_numpy(np.stack((u1 - u0, v1 - v0), -1))
    norm = dirs.norm(dim=-1, keepdim=True)
    contour_valid = vp.contour_valid & (norm[..., 0] > 1e-6) & (c[..., 2] > 0)
    return PoseSamples(points=vp.points.double(), valid=vp.valid & (vp.points[..., 2] > 0),
                       colors=vp.colors.double(),
                       has_color=torch.as_tensor(has_color, dtype=torch.bool).reshape(len(vp.points)),
                       contour_points=c, contour_dirs=dirs / norm.clamp_min(1e-9), contour_valid=contour_valid)
