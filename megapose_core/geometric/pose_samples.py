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
    c = vp.contour_points.numpy().astype(np.float64)
    Kd = K.numpy().astype(np.float64, copy=False)
    u0, v0 = camera_to_pixels(c, Kd)
    u1, v1 = camera_to_pixels(c + 1e-3 * vp.contour_directions.numpy().astype(np.float64), Kd)
    dirs = np.stack((u1 - u0, v1 - v0), -1)
    norm = np.sqrt((dirs ** 2).sum(-1))
    points = vp.points.numpy()
    contour_valid = vp.contour_valid.numpy() & (norm > 1e-6) & (c[..., 2] > 0)
    tensor = torch.from_numpy
    return PoseSamples(points=tensor(points.astype(np.float64)), valid=tensor(vp.valid.numpy() & (points[..., 2] > 0)),
                       colors=tensor(vp.colors.numpy().astype(np.float64)),
                       has_color=torch.as_tensor(has_color, dtype=torch.bool).reshape(len(points)),
                       contour_points=tensor(c), contour_dirs=tensor(dirs / np.maximum(norm, 1e-9)[..., None]),
                       contour_valid=tensor(contour_valid))
