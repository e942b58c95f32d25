"""The stages of MegaPose inference on batched hypotheses: coarse scoring, refinement, rescoring.

Each stage takes an observation batch (the crops are taken from it), pose hypotheses and a network, and
processes the hypotheses in chunks so that memory stays bounded whatever their number.
Official facts: spec §4.1 (coarse), §4.3 (refiner), §4.5 (scoring).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import torch

from ..geometry.transforms import apply_refiner_output
from ..hypotheses import poses_from_boxes_autodepth
from ..meshes import MeshDatabase
from .network_inputs import InputLayout, build_network_inputs


def layout_of(model) -> InputLayout:
    """The :class:`InputLayout` a loaded network was trained with (from its ``config``).

    Raises:
        ValueError: a multiview type this implementation does not run.
    """
    cfg = model.config
    n_views = cfg.n_rendered_views
    if n_views == 4 and cfg.multiview_type != "TCO+front_3views":
        raise ValueError(f"unsupported multiview_type {cfg.multiview_type!r} with 4 views (only TCO+front_3views)")
    if n_views not in (1, 4) or cfg.remove_TCO_rendering and n_views != 1:
        raise ValueError(f"unsupported view set: {n_views} views, remove_TCO_rendering={cfg.remove_TCO_rendering}")
    return InputLayout(n_views=n_views, render_normals=cfg.render_normals, render_depth=cfg.render_depth,
                       input_depth=cfg.input_depth, depth_normalization=cfg.depth_normalization_type,
                       crop_hw=tuple(cfg.render_size))


@dataclasses.dataclass
class Observation:
    """Everything the stages read from one or several images.

    Attributes:
        images: [N, 3 or 4, H, W] float32, RGB in [0, 1] (+ depth in metres, 0 = missing).
        K: [N, 3, 3] intrinsics of each image.
    """

    images: torch.Tensor
    K: torch.Tensor

    @property
    def hw(self) -> tuple[int, int]:
        return tuple(self.images.shape[-2:])

    @property
    def has_depth(self) -> bool:
        return self.images.shape[1] == 4


def input_format(model) -> dict:
    """``x_dtype`` / ``channels_last`` of a network's input (see ``PoseNetwork.configure_inference``)."""
    cast = getattr(model, "cast_weights", False)
    return {"x_dtype": model.autocast_dtype if cast else torch.float32,
            "channels_last": bool(getattr(model, "channels_last", False))}


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


@torch.inference_mode()
def score_poses(model, obs: Observation, image_ids: torch.Tensor, TCO: torch.Tensor, labels: Sequence[str],
                mesh_db: MeshDatabase, renderer, chunk_size: int = 32, progress=None) -> torch.Tensor:
    """Coarse-network logits of pose hypotheses (official ``forward_coarse`` / ``forward_scoring_model``).

    Args:
        model: coarse network (1 rendered view).
        obs: the observation; image_ids: [B] image of each hypothesis.
        TCO: [B, 4, 4]; labels: B labels.
        progress: optional tqdm-like object, advanced by the number of hypotheses scored.

    Returns:
        [B] float32 logits (score = sigmoid(logit)).
    """
    layout = layout_of(model)
    images = obs.images if layout.input_depth else obs.images[:, :3]
    logits = torch.full((TCO.shape[0],), float("-inf"), dtype=torch.float32)
    finite = torch.nonzero(torch.isfinite(TCO).all(-1).all(-1))[:, 0]   # non-finite poses score -inf
    for sl in _chunks(len(finite), chunk_size):
        rows = finite[sl]
        ids = image_ids[rows]
        inputs = build_network_inputs(images, obs.K[ids], TCO[rows], [labels[i] for i in rows.tolist()], mesh_db,
                                      renderer, layout, image_ids=ids, **input_format(model))
        logits[rows] = model(inputs.x.to(_model_device(model)))[:, 0].float().cpu()
        if progress is not None:
            progress.update(len(rows))
    return logits


@torch.inference_mode()
def coarse_hypotheses(obs: Observation, image_ids: torch.Tensor, boxes: torch.Tensor, labels: Sequence[str],
                      rotations: torch.Tensor, mesh_db: MeshDatabase) -> torch.Tensor:
    """Initial poses for every (detection, grid rotation) pair, detection-major.

    Args:
        boxes: [D, 4] detection boxes; image_ids: [D]; labels: D labels; rotations: [M, 3, 3].

    Returns:
        [D, M, 4, 4] poses from the auto-depth rule (translation depends on the rotation).
    """
    D, M = boxes.shape[0], rotations.shape[0]
    out = torch.empty(D, M, 4, 4)
    for d in range(D):
        points = mesh_db.all_points([labels[d]])                       # [1, N, 3]
        for sl in _chunks(M, 96):
            m = sl.stop - sl.start
            out[d, sl] = poses_from_boxes_autodepth(boxes[d:d + 1].expand(m, 4), points.expand(m, -1, -1),
                                                    obs.K[image_ids[d]][None].expand(m, 3, 3), rotations[sl])
    return out


def shares_view0_input(scorer_layout: InputLayout, refiner_layout: InputLayout) -> bool:
    """True when the coarse network's input is the first channels of the refiner's input.

    The refiner's view 0 is the pose itself, rendered with the crop intrinsics of the observation crop,
    which is exactly the coarse input of that pose (crop, then RGB [+ normals] [+ depth] of one view),
    provided both networks see the same observation and view channels.
    """
    return (scorer_layout.n_views == 1 and scorer_layout.crop_hw == refiner_layout.crop_hw
            and scorer_layout.input_depth == refiner_layout.input_depth
            and scorer_layout.render_normals == refiner_layout.render_normals
            and scorer_layout.render_depth == refiner_layout.render_depth
            and (not scorer_layout.render_depth and not scorer_layout.input_depth
                 or scorer_layout.depth_normalization == refiner_layout.depth_normalization))


@torch.inference_mode()
def refine_poses(model, obs: Observation, image_ids: torch.Tensor, TCO: torch.Tensor, labels: Sequence[str],
                 mesh_db: MeshDatabase, renderer, n_iterations: int, chunk_size: int = 8,
                 progress=None) -> list[torch.Tensor]:
    """Render-and-compare refinement (official ``PosePredictor.forward``, n_iterations).

    Args:
        model: refiner network (4 views). TCO: [B, 4, 4] starting poses.
        progress: optional tqdm-like object, advanced by one per iteration.

    Returns:
        n_iterations + 1 tensors [B, 4, 4]: the input, then the output of each iteration. An update that
        diverges (non-finite pose or t_z <= 0) leaves that hypothesis at its previous pose.
    """
    return _refine(model, None, obs, image_ids, TCO, labels, mesh_db, renderer, n_iterations, chunk_size,
                   progress)[0]


@torch.inference_mode()
def refine_and_score_input(model, scorer, obs: Observation, image_ids: torch.Tensor, TCO: torch.Tensor,
                           labels: Sequence[str], mesh_db: MeshDatabase, renderer, n_iterations: int,
                           chunk_size: int = 8) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:func:`refine_poses`, plus the coarse logits of the poses fed to the last iteration.

    The coarse network reads the first channels of the last iteration's refiner input (its view 0 is
    the coarse input of that pose, see :func:`shares_view0_input`), so the score costs one coarse
    forward and no render. With one iteration, that is the score of the starting pose on this image.

    Returns:
        (history as :func:`refine_poses`, [B] float32 logits of ``history[-2]``).

    Raises:
        ValueError: the two networks do not share the view-0 input, or ``n_iterations`` < 1.
    """
    if n_iterations < 1:
        raise ValueError("refine_and_score_input needs at least one refiner iteration")
    if not shares_view0_input(layout_of(scorer), layout_of(model)):
        raise ValueError("the coarse network's input is not the refiner's view 0 (different channels)")
    return _refine(model, scorer, obs, image_ids, TCO, labels, mesh_db, renderer, n_iterations, chunk_size, None)


def _refine(model, scorer, obs, image_ids, TCO, labels, mesh_db, renderer, n_iterations, chunk_size, progress):
    layout = layout_of(model)
    if layout.input_depth and not obs.has_depth:
        raise ValueError("this refiner needs depth (RGB-D model): give a depth image")
    images = obs.images if layout.input_depth else obs.images[:, :3]
    n_scorer_channels = layout_of(scorer).n_channels if scorer is not None else None
    logits = torch.empty(TCO.shape[0], dtype=torch.float32) if scorer is not None else None
    history = [TCO.clone()]
    current = TCO.clone()
    for iteration in range(n_iterations):
        last = iteration == n_iterations - 1
        updated = torch.empty_like(current)
        for sl in _chunks(current.shape[0], chunk_size):
            ids = image_ids[sl]
            inputs = build_network_inputs(images, obs.K[ids], current[sl], labels[sl], mesh_db, renderer, layout,
                                          image_ids=ids, **input_format(model))
            x = inputs.x.to(_model_device(model))
            out = model(x).float().cpu()
            updated[sl] = apply_refiner_output(inputs.TCO, inputs.K_crop, out, inputs.tCR)
            if last and scorer is not None:
                logits[sl] = scorer(x[:, :n_scorer_channels].to(_model_device(scorer)))[:, 0].float().cpu()
        # A diverging update (non-finite, or the object behind the camera) keeps the previous pose.
        bad = ~torch.isfinite(updated).all(-1).all(-1) | (updated[:, 2, 3] <= 0)
        updated[bad] = current[bad]
        current = updated
        history.append(current.clone())
        if progress is not None:
            progress.update(1)
    return history, logits


def _model_device(model) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")
