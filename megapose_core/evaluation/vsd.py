"""Visible Surface Discrepancy (VSD, BOP19 variant) from rendered depth, and the renderer adapter.

Pure part (:func:`vsd_errors`): depth of the model rendered in the estimated and the GT pose and the
test depth image, all [H, W] in mm (0 = nothing), give one error per misalignment tolerance tau:

1. depth -> distance from the camera centre, per pixel (x, y) with integer pixel coordinates
   (toolkit ``depth_im_to_dist_im_fast``): ``d * sqrt(((x - cx) / fx)^2 + ((y - cy) / fy)^2 + 1)``;
2. visibility (``visib_mode='bop19'``): model pixels with ``dist_model - dist_test <= delta`` (float32
   difference, as the toolkit) or no test depth; the estimate's mask also keeps its pixels that are
   visible in the GT mask;
3. e(tau) = (#{inter: |dist_gt - dist_est| / diameter >= tau} + #(union - inter)) / #union, 1 when the
   union is empty (``cost_type='step'``, ``normalized_by_diameter=True``).

The adapter (:class:`ProjectDepthRenderer`) renders model depth with the project renderer
(``megapose_core.rendering.Renderer``: TCO in metres, depth in metres) and converts to mm.
"""
from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W] depth (mm) -> [H, W] float64 distance to the camera centre (mm); pixel (x, y) at integers."""
    depth = np.asarray(depth)
    K = np.asarray(K, np.float64)
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d ** 2)


def _visib_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)


def vsd_errors(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray, K: np.ndarray,
               delta: float, taus: Sequence[float], diameter: float, normalized_by_diameter: bool = True,
               cost_type: str = "step") -> np.ndarray:
    """[T] VSD errors for ``taus`` (see module docstring). All depth images [H, W] in mm."""
    depth_est, depth_gt, depth_test = (np.asarray(a) for a in (depth_est, depth_gt, depth_test))
    if not depth_est.shape == depth_gt.shape == depth_test.shape:
        raise ValueError(f"depth shapes differ: est {depth_est.shape}, gt {depth_gt.shape}, test {depth_test.shape}")
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(depth_gt, K)
    dist_est = depth_to_distance(depth_est, K)
    visib_gt = _visib_mask(dist_test, dist_gt, delta)
    visib_est = _visib_mask(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    taus = np.asarray(list(taus), dtype=np.float64)
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    if cost_type == "step":
        costs = (dists[None, :] >= taus[:, None]).sum(axis=1).astype(np.float64)
    elif cost_type == "tlinear":
        costs = np.minimum(dists[None, :] / taus[:, None], 1.0).sum(axis=1)
    else:
        raise ValueError(f"unknown VSD cost type {cost_type!r}")
    return (costs + comp_count) / float(union_count)


class DepthRenderer(Protocol):
    """What the VSD computation needs: model depth in mm for a batch of poses of one object."""

    def render_depth(self, obj_id: int, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                     size_hw: tuple[int, int]) -> np.ndarray:
        """R [B, 3, 3], t [B, 3] mm, K [B, 3, 3] -> [B, H, W] float64 depth in mm (0 = background)."""
        ...


def renderer_available() -> tuple[bool, str]:
    """(True, "") when ``megapose_core.rendering.Renderer`` imports, else (False, reason)."""
    try:
        from megapose_core.rendering import Renderer  # noqa: F401
    except Exception as exc:  # ImportError, missing GL, ...
        return False, f"megapose_core.rendering.Renderer unavailable: {type(exc).__name__}: {exc}"
    return True, ""


class ProjectDepthRenderer:
    """:class:`DepthRenderer` on the project renderer, over the models of a :class:`BopDataset`.

    Meshes are the dataset's ``models_eval`` PLYs (mm, loaded as metres, label ``obj_XXXXXX``);
    poses go in as metres (float32), depth comes back in metres and is returned in mm (float64).
    """

    def __init__(self, dataset, obj_ids: Sequence[int] | None = None, batch_size: int = 8):
        from megapose_core.meshes import MeshDatabase, load_mesh
        from megapose_core.rendering import Renderer
        ids = list(obj_ids) if obj_ids is not None else dataset.obj_ids
        self._labels = {i: f"obj_{i:06d}" for i in ids}
        db = MeshDatabase(load_mesh(dataset.model_path(i), label=self._labels[i], units="mm") for i in ids)
        self._renderer = Renderer(db)
        self.batch_size = batch_size

    def render_depth(self, obj_id, R, t, K, size_hw):
        import torch
        R = np.asarray(R, np.float64).reshape(-1, 3, 3)
        t = np.asarray(t, np.float64).reshape(-1, 3)
        K = np.asarray(K, np.float64).reshape(-1, 3, 3)
        B = len(R)
        out = np.zeros((B, int(size_hw[0]), int(size_hw[1])), np.float64)
        for start in range(0, B, self.batch_size):
            sl = slice(start, min(B, start + self.batch_size))
            n = sl.stop - sl.start
            TCO = np.tile(np.eye(4), (n, 1, 1))
            TCO[:, :3, :3] = R[sl]
            TCO[:, :3, 3] = t[sl] / 1000.0
            labels = [self._labels[obj_id]] * n
            TCO_t = torch.as_tensor(TCO, dtype=torch.float32)
            K_t = torch.as_tensor(K[sl], dtype=torch.float32)
            hw = (int(size_hw[0]), int(size_hw[1]))
            if hasattr(self._renderer, "render_depth"):      # depth-only pass when the renderer has one
                depth_m = self._renderer.render_depth(labels, TCO_t, K_t, hw)
            else:
                depth_m = self._renderer.render(labels, TCO_t, K_t, resolution=hw).depth
            depth = depth_m.detach().cpu().numpy().astype(np.float64)[:, 0] * 1000.0
            out[sl] = depth
        return out
