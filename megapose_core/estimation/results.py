"""The results and inputs every pose estimator shares: a 2D :class:`Detection`, a :class:`PoseEstimate`
per detection or tracked object, what an object search without detections returns (:class:`Proposal`,
:class:`SearchResult`), and the checks that turn a bad detection or previous pose into that object's
``error`` (so that one bad input never costs the others)."""
from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np
import torch

from ..meshes import MeshDatabase


@dataclasses.dataclass(frozen=True)
class Detection:
    """A 2D detection: mesh ``label``, ``box`` (x1, y1, x2, y2) in pixels, optional detector ``score``."""

    label: str
    box: tuple[float, float, float, float]
    score: float | None = None


@dataclasses.dataclass
class PoseEstimate:
    """Result for one detection (or one tracked object).

    Attributes:
        label: object label.
        TCO: [4, 4] float64 object → camera pose in metres, None when skipped.
        coarse_score: sigmoid of the coarse logit of the kept hypothesis (before refinement).
        score: sigmoid of the coarse network's logit on the final pose (official ``pose_score``).
        box: the detection box (estimate) or the box of the projected pose (track).
        timings: seconds per stage.
        error: None, or why this detection was skipped.
        icp: None, or the ICP outcome ("accepted", "rejected: ...").
        verification: None, or the terms of the ``geometric`` model's score (:mod:`.verification`).
    """

    label: str
    TCO: np.ndarray | None
    coarse_score: float = float("nan")
    score: float = float("nan")
    box: tuple[float, float, float, float] | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    error: str | None = None
    icp: str | None = None
    verification: dict | None = None

    @property
    def ok(self) -> bool:
        return self.error is None



@dataclasses.dataclass
class Proposal:
    """A (region, mesh) pair an object search tried: ``box`` (x1, y1, x2, y2) pixels, ``label``, ``score``
    (its verification score: the screening one, or the full estimate's where it had one), ``accepted``."""

    box: tuple[float, float, float, float]
    label: str
    score: float
    accepted: bool = False


@dataclasses.dataclass
class SearchResult:
    """What an object search found in one frame: ``poses`` the accepted :class:`PoseEstimate` (score ≥ the
    threshold, best first, ``box`` the region's), ``proposals`` every pair tried, ``timings`` seconds per
    stage (``total`` included), ``n_regions`` and ``n_pairs`` how much was tried."""

    poses: list[PoseEstimate]
    proposals: list[Proposal]
    timings: dict
    n_regions: int = 0
    n_pairs: int = 0


def check_detection(det: Detection, hw: tuple[int, int], mesh_db: MeshDatabase) -> str | None:
    """Why a detection cannot be estimated in an (H, W) image (unknown label, bad box), or None."""
    if det.label not in mesh_db:
        return f"unknown label {det.label!r} (no mesh; known: {', '.join(mesh_db.labels[:10])})"
    box = np.asarray(det.box, dtype=np.float64)
    if box.shape != (4,) or not np.isfinite(box).all():
        return f"invalid box {det.box!r} (needs 4 finite numbers x1, y1, x2, y2)"
    x1, y1, x2, y2 = box
    if x2 - x1 < 1 or y2 - y1 < 1:
        return f"degenerate box {det.box!r} (width and height must be >= 1 px)"
    H, W = hw
    if x2 <= 0 or y2 <= 0 or x1 >= W or y1 >= H:
        return f"box {det.box!r} lies outside the {W}x{H} image"
    return None


def check_previous_poses(previous: Iterable[tuple[str, np.ndarray]], mesh_db: MeshDatabase
                         ) -> tuple[list[PoseEstimate], list[int], list[str], torch.Tensor]:
    """The tracked objects a tracking step can refine: (one result per object, with ``error`` set for the
    unusable ones — unknown label, a pose that is not finite or not in front of the camera —, indices of
    the usable ones, their labels, their poses [B, 4, 4] float32)."""
    prev = [(label, np.asarray(T, dtype=np.float64)) for label, T in previous]
    results = [PoseEstimate(label=label, TCO=None) for label, _ in prev]
    keep = []
    for i, (label, T) in enumerate(prev):
        if label not in mesh_db:
            results[i].error = f"unknown label {label!r}"
        elif T.shape != (4, 4) or not np.isfinite(T).all() or T[2, 3] <= 0:
            results[i].error = "previous pose is not a finite pose in front of the camera"
        else:
            keep.append(i)
    labels = [prev[i][0] for i in keep]
    TCO = torch.tensor(np.stack([prev[i][1] for i in keep]) if keep else np.zeros((0, 4, 4)), dtype=torch.float32)
    return results, keep, labels, TCO
