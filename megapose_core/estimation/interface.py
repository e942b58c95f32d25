"""The interface of a pose estimator: what the node, the tracker and the command-line tools may ask of any
model, so that none of them asks which model it is.

A model subclasses :class:`PoseEstimator` (``megapose_core.inference.NetworkPoseEstimator``, the MegaPose
networks; ``megapose_core.geometric.GeometricPoseEstimator``, training-free RGB-D) and implements
:meth:`~PoseEstimator.estimate` and :meth:`~PoseEstimator.track`; the base class holds what is the same for
every model: the meshes and their facts, the check of the detections, the SO(3) grids, the boxes of
projected poses and the renderer, created on first use.

Inputs are plain arrays: RGB uint8 [H, W, 3], depth [H, W] metres (0, NaN, inf, negative = no measurement,
:mod:`megapose_core.geometry.depth`), K [3, 3], detections as :class:`~.results.Detection` or (label, box[,
score]) tuples. Every detection or tracked object gets one :class:`~.results.PoseEstimate`, in order, with
``error`` set (and no pose) when it had to be skipped, so that one bad input never costs the others.
"""
from __future__ import annotations

from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from ..geometry.boxes import object_points_boxes
from ..hypotheses import load_so3_grid
from ..meshes import MeshDatabase
from .errors import DepthRequired, SearchUnavailable  # noqa: F401 (part of the interface)
from .results import Detection, PoseEstimate, SearchResult, check_detection

BOX_POINTS = 2000   # mesh points whose projection gives the box of a pose (the official point count)


class PoseEstimator:
    """Base class and interface of every model (module docstring).

    Args:
        mesh_db: the objects (labels = detection class ids).
        model_name: the model's name for logs and diagnostics.
        renderer: a :class:`megapose_core.rendering.Renderer` over ``mesh_db``, or None (created on first use).

    Attributes:
        requires_depth: the model reads the depth image (it refuses to run without one).
        model_note: why the model running is not the one asked for ("" when it is; set by
            :func:`megapose_core.estimators.create_estimator`).
    """

    requires_depth: bool = False
    can_search: bool = False     # finds objects without detections (:meth:`search`)

    def __init__(self, mesh_db: MeshDatabase, model_name: str, renderer=None):
        self.mesh_db = mesh_db
        self.model_name = model_name
        self.model_note = ""
        self._renderer = renderer
        self._grids: dict[int, torch.Tensor] = {}

    # -- the two entry points (implemented by each model) -------------------------------------------
    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: Iterable[Detection | tuple],
                 depth: np.ndarray | None = None, n_refiner_iterations: int | None = None,
                 n_pose_hypotheses: int | None = None) -> list[PoseEstimate]:
        """Full estimate of every detection of one image: one :class:`PoseEstimate` per detection, in order.

        Args:
            rgb: [H, W, 3] uint8. K: [3, 3]. detections: :class:`Detection` or (label, box[, score]) tuples.
            depth: [H, W] metres, or None (required where ``requires_depth``).
            n_refiner_iterations, n_pose_hypotheses: overrides of the model's settings.

        Raises:
            DepthRequired: no depth for a model that needs it. ValueError: a bad image, K or depth (these
                concern every detection).
        """
        raise NotImplementedError

    def track(self, rgb: np.ndarray, K: np.ndarray, previous: Iterable[tuple[str, np.ndarray]],
              depth: np.ndarray | None = None, n_refiner_iterations: int = 1) -> list[PoseEstimate]:
        """Tracking step: refine each object from its previous pose (label, TCO [4, 4]) on this image and
        score it; one :class:`PoseEstimate` per object, in order, ``box`` the box of the refined pose."""
        raise NotImplementedError

    def search(self, rgb: np.ndarray, K: np.ndarray, depth: np.ndarray,
               targets: dict[str, int] | None = None, score_threshold: float = 0.3,
               known: Sequence[tuple[str, np.ndarray]] = ()) -> SearchResult:
        """Find the objects in one frame without detections (where ``can_search``).

        Args:
            rgb: [H, W, 3] uint8. K: [3, 3]. depth: [H, W] metres (0, NaN, inf, negative = missing).
            targets: label -> most instances to find (default: every mesh once).
            score_threshold: accept a pose at or above this score.
            known: (label, TCO [4, 4]) of objects already known (tracked): their pixels are explained, and they
                count against their label's instances.

        Raises:
            SearchUnavailable: the model cannot search. DepthRequired: no depth.
        """
        raise SearchUnavailable(f"model {self.model_name!r} finds objects only from detections: the search without "
                                "a detector needs depth and the 'geometric' model")

    # -- facts ---------------------------------------------------------------------------------------
    @property
    def labels(self) -> list[str]:
        return self.mesh_db.labels

    def mesh_extents(self, label: str) -> np.ndarray:
        """[3] axis-aligned size of the mesh in metres."""
        return self.mesh_db[label].extents

    def mesh_aabb(self, label: str) -> np.ndarray:
        """[2, 3] min and max corners of the mesh's axis-aligned bounding box in the object frame (metres)."""
        return self.mesh_db[label].aabb

    def describe(self) -> dict:
        """Facts for logs and benchmarks (``model``; a model adds its own, e.g. the backbone)."""
        return {"model": self.model_name}

    @property
    def renderer(self):
        """The renderer over ``mesh_db`` (overlays, and the network models' inputs), created on first use."""
        if self._renderer is None:
            from ..rendering import Renderer
            self._renderer = Renderer(self.mesh_db)
        return self._renderer

    # -- shared steps --------------------------------------------------------------------------------
    def project_boxes(self, labels: Sequence[str], TCO, K) -> np.ndarray:
        """[B, 4] boxes of the projected mesh points (``BOX_POINTS`` of each mesh) at poses TCO [B, 4, 4]
        seen with K [3, 3] (:func:`~megapose_core.geometry.boxes.object_points_boxes`)."""
        points = self.mesh_db.sample_points(list(labels), BOX_POINTS).numpy()
        return object_points_boxes(points, np.asarray(TCO, dtype=np.float64), np.asarray(K, dtype=np.float64))

    def so3_grid(self, n: int) -> torch.Tensor:
        """[n, 3, 3] rotations of the official SO(3) grid of ``n`` cells (cached)."""
        if n not in self._grids:
            self._grids[n] = load_so3_grid(n)
        return self._grids[n]

    def accepted_detections(self, detections: Iterable[Detection | tuple], hw: tuple[int, int],
                            extra_check: Callable[[Detection], str | None] | None = None
                            ) -> tuple[list[Detection], list[PoseEstimate], list[int]]:
        """(the detections as :class:`Detection`, one result per detection with ``error`` set for those that
        cannot be estimated — :func:`~.results.check_detection`, then ``extra_check`` —, the indices of
        the others) in an (H, W) image."""
        dets = [d if isinstance(d, Detection) else Detection(*d) for d in detections]
        results = [PoseEstimate(label=d.label, TCO=None, box=tuple(float(v) for v in d.box)) for d in dets]
        keep = []
        for i, d in enumerate(dets):
            problem = check_detection(d, hw, self.mesh_db)
            if problem is None and extra_check is not None:
                problem = extra_check(d)
            if problem:
                results[i].error = problem
            else:
                keep.append(i)
        return dets, results, keep
