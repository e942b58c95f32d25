"""``model="geometric"``: MegaPose's pipeline with the networks replaced by depth geometry — real poses
from an RGB-D camera with no learned weights, and no rendering at run time.

Each mesh has a precomputed sparse viewpoint model (:mod:`.sparse_viewpoints`, built once when the meshes
load and cached on disk): for 642 viewpoints around the object, 512 visible surface points with normals
(and colours) and 128 points on the silhouette outline. Every stage takes, for each pose, the points of the
viewpoint nearest to it, moved into the camera frame, and reads the depth image under them.

Full estimate (every detection of an image in one batch):

1. **Hypotheses** (:mod:`.placement`): every rotation of the SO(3) grid (72 / 576 / 4608) placed in the
   box and at the depth observed there.
2. **Coarse score** (:func:`.sparse_scores.score_hypotheses`): the sparse points of each hypothesis are
   projected into the depth image; a per-hypothesis depth shift (robust median of observed − point
   depth) corrects its distance; the score is the agreement of point and observed depth
   (:mod:`.depth_agreement`: agree for, in front of free space against, occluded neither) times the IoU
   of the visible points' box with the detection box.
3. **Refine**: the best ``n_pose_hypotheses`` get one round of point-to-plane ICP on the depth image
   (:mod:`.sparse_icp`, all hypotheses of all detections in one batch) and are rescored; the best
   ``n_finalists`` get the remaining rounds and are rescored. A round re-picks each pose's nearest
   viewpoint.
4. **Score**: the finalists are verified against the frame (:mod:`.verification`: depth agreement, box
   coverage, depth jumps across the outline, mesh colours) from the points of their nearest viewpoints
   (:func:`.pose_samples.samples_from_view_points`); the best verified one is kept, with that score.

Tracking step (all tracked objects of a frame in one batch): rounds of sparse ICP from the previous
poses onto the new depth image, then the same verification of the same points (no box term: the tracker
compares boxes itself), so that a track that slides onto the table loses its score. Scores are in [0, 1]
like the network's; 0.3 (the node's ``score_threshold``) separates confirmed poses from unconfirmed ones.
The renderer is created only if something asks for it (overlays).

Without detections, :meth:`GeometricPoseEstimator.search` finds the objects in the frame (:mod:`.search`).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from ..estimation.interface import BOX_POINTS, DepthRequired, PoseEstimator
from ..estimation.results import Detection, PoseEstimate, SearchResult, check_previous_poses
from ..geometry.boxes import camera_points_boxes, clip_boxes
from ..geometry.camera import check_K
from ..geometry.depth import valid_pixels_in_box
from ..geometry.transforms import normalize_T, normalize_T_numpy
from ..hypotheses import DEFAULT_SO3_GRID_SIZE
from ..meshes import MeshDatabase
from .placement import place_hypotheses
from .pose_samples import samples_from_view_points
from .sparse_icp import align_points_to_depth
from .sparse_scores import score_hypotheses
from .sparse_viewpoints import SparseViewpointSet, ViewPoints, ViewpointSettings
from .verification import Frame, Verification, VerificationSettings, frame_of, verify

MODEL_NAME = "geometric"
PLACEMENT_POINTS = 500    # of the mesh's sample points, placing the hypotheses (extent, front depth, box)


@dataclasses.dataclass
class GeometricSettings:
    """Knobs of the geometric model.

    Attributes:
        so3_grid_size: coarse rotations per detection (72, 576 or 4608; 512 is 576).
        n_pose_hypotheses: best coarse hypotheses given a first round of sparse ICP.
        n_finalists: best of those after rescoring, given the remaining rounds.
        n_refiner_iterations: ICP rounds of a full estimate (a tracking step takes its own count).
        coarse_tau: agreement band of the coarse score, as a fraction of the object diameter (the grid's
            rotation steps leave depth errors of this order); at least ``min_tau``.
        score_tau: agreement band of the final and tracking scores (metres; sensor noise + pose error).
        min_tau: smallest band (metres).
        icp_iterations: ICP steps per round of a full estimate.
        track_icp_iterations: ICP steps per round of a tracking step (the motion between frames is small).
        min_box_depth_pixels: fewer valid depth pixels in the box: auto-depth placement only.
        viewpoints: the build of the sparse viewpoint models (:class:`ViewpointSettings`).
        viewpoint_cache_dir: folder of their cache (None: ``$MEGAPOSE_CACHE_DIR`` or ~/.cache/megapose_ros;
            False: build every time, keep nothing on disk).
    """

    so3_grid_size: int = DEFAULT_SO3_GRID_SIZE
    n_pose_hypotheses: int = 24
    n_finalists: int = 3
    n_refiner_iterations: int = 3
    coarse_tau: float = 0.05
    score_tau: float = 0.01
    min_tau: float = 0.01
    icp_iterations: int = 15
    track_icp_iterations: int = 8
    min_box_depth_pixels: int = 30
    viewpoints: ViewpointSettings = dataclasses.field(default_factory=ViewpointSettings)
    viewpoint_cache_dir: str | Path | bool | None = None


class GeometricPoseEstimator(PoseEstimator):
    """The training-free RGB-D estimator and tracker (module docstring).

    Args:
        mesh_db: the objects. settings: :class:`GeometricSettings`. renderer: a renderer over ``mesh_db``
            (for overlays; created on first use).
    """

    requires_depth = True
    can_search = True

    def __init__(self, mesh_db: MeshDatabase, settings: GeometricSettings | None = None, renderer=None,
                 model_name: str = MODEL_NAME):
        super().__init__(mesh_db, model_name, renderer)
        self.settings = settings or GeometricSettings()
        t = time.perf_counter()
        self.viewpoints = SparseViewpointSet.for_meshes([mesh_db[label] for label in mesh_db.labels],
                                                        self.settings.viewpoints, self.settings.viewpoint_cache_dir)
        self.viewpoint_load_s = time.perf_counter() - t
        self.verification_settings = VerificationSettings(depth_tau=self.settings.score_tau)
        self.search_settings = None        # megapose_core.geometric.search.SearchSettings; None: the defaults
        self._diagonals = {label: float(np.linalg.norm(mesh_db[label].extents)) for label in mesh_db.labels}

    @classmethod
    def create(cls, meshes_dir: str | Path, mesh_units: str = "mm", labels: Sequence[str] | None = None,
               num_threads: int | None = None, **settings) -> "GeometricPoseEstimator":
        """Estimator from a meshes folder; ``settings`` override :class:`GeometricSettings` fields (fields
        of the network settings that do not apply here, e.g. ``run_icp``, are ignored)."""
        from ..runtime import configure_runtime
        configure_runtime(num_threads)
        fields = {f.name for f in dataclasses.fields(GeometricSettings)}
        merged = GeometricSettings(**{k: v for k, v in settings.items() if k in fields and v is not None})
        return cls(MeshDatabase.from_folder(meshes_dir, units=mesh_units, labels=labels), merged)

    def describe(self) -> dict:
        return {"model": self.model_name, "viewpoint_models_mb": round(self.viewpoints.nbytes / 2 ** 20, 1),
                "viewpoint_models_load_s": round(self.viewpoint_load_s, 2)}

    def diagonal(self, label: str) -> float:
        """Diagonal of the mesh's bounding box (metres), the scale of the coarse agreement band."""
        return self._diagonals[label]

    # -- inputs ------------------------------------------------------------------------------------
    @staticmethod
    def _inputs(rgb: np.ndarray, K: np.ndarray, depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(depth [H, W] float32 metres, K [3, 3] float64); checks shapes."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be an [H, W, 3] image, got {rgb.shape}")
        if depth is None:
            raise DepthRequired("model 'geometric' needs a depth image (it scores poses by depth): give depth "
                                "(the node: use_depth:=true), or use a network model for RGB only")
        depth = np.asarray(depth)
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"depth must be [H, W] = {list(rgb.shape[:2])} like the image, got {list(depth.shape)}")
        K = np.asarray(K, dtype=np.float64)
        K = K.reshape(3, 3) if K.size == 9 else K
        if K.shape != (3, 3) or not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
            check_K(torch.as_tensor(K))    # raises, naming the problem (the cheap test above passes a good K)
        # Not sanitised here (a full-image pass per frame): every reader treats 0, NaN, inf and negative
        # values as "no measurement" (megapose_core.geometry.depth).
        return np.asarray(depth, dtype=np.float32), K

    # -- stages ------------------------------------------------------------------------------------
    def _coarse_bands(self, labels: Sequence[str]) -> torch.Tensor:
        """[B] agreement band of the coarse score for each label (metres)."""
        s = self.settings
        return torch.tensor([max(s.min_tau, s.coarse_tau * self.diagonal(label)) for label in labels])

    def _coarse(self, label_idx: torch.Tensor, TCO: torch.Tensor, boxes: torch.Tensor, tau: torch.Tensor,
                depth_t: torch.Tensor, K_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scores [N] and depth-corrected poses [N, 4, 4] of hypotheses TCO [N, 4, 4] of objects
        ``label_idx`` [N] for detection boxes [N, 4] (clipped to the image), coarse bands ``tau`` [N]."""
        scores, shift = score_hypotheses(self.viewpoints, label_idx, TCO, boxes, tau, depth_t, K_t, with_shift=True)
        shift = shift.to(TCO.dtype)
        TCO = TCO.clone()
        z = TCO[:, 2, 3]
        TCO[:, :3, 3] *= ((z + shift).clamp_min(0.05) / z)[:, None]
        return scores, TCO

    def _refine_sparse(self, label_idx: torch.Tensor, TCO: torch.Tensor, depth_t: torch.Tensor, K_t: torch.Tensor,
                       n_rounds: int, first_gate: torch.Tensor | float, n_iterations: int) -> torch.Tensor:
        """Rounds of sparse ICP (nearest viewpoint's points, then Gauss-Newton on the depth image) for poses
        TCO [B, 4, 4]; each round re-picks the viewpoint. Returns the poses [B, 4, 4] float64."""
        s = self.settings
        TCO = TCO.double().clone()
        for round_index in range(n_rounds):
            vp = self.viewpoints.view_points(label_idx, TCO)
            gate0 = first_gate if round_index == 0 else max(2 * s.score_tau, 0.02)
            result = align_points_to_depth(vp.points, vp.normals, vp.valid, depth_t, K_t, gate_start=gate0,
                                           gate_end=s.score_tau / 2, n_iterations=n_iterations)
            TCO = result.T @ TCO
        return TCO

    def _estimate_scores(self, label_idx: torch.Tensor, TCO: torch.Tensor, boxes: torch.Tensor,
                         depth_t: torch.Tensor, K_t: torch.Tensor) -> torch.Tensor:
        """[B] score of refined estimates: the coarse score's rule at the final band ``score_tau``."""
        return score_hypotheses(self.viewpoints, label_idx, TCO.float(), boxes, self.settings.score_tau, depth_t, K_t,
                                with_shift=False)[0]

    def _verify(self, label_idx: torch.Tensor, TCO: torch.Tensor, frame: Frame,
                boxes: torch.Tensor | None) -> tuple[ViewPoints, Verification]:
        """:func:`~.verification.verify` of poses TCO [B, 4, 4] of objects ``label_idx`` [B] from the points of
        their nearest viewpoints (no render); ``boxes`` [B, 4] detection boxes, or None (tracking). Returns
        those view points and the verification."""
        vp = self.viewpoints.view_points(label_idx, TCO.float())
        samples = samples_from_view_points(vp, frame.K, self.viewpoints.label_has_colors(label_idx))
        return vp, verify(samples, frame, boxes, self.verification_settings)

    # -- the two entry points -----------------------------------------------------------------------
    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: Iterable[Detection | tuple],
                 depth: np.ndarray | None = None, n_refiner_iterations: int | None = None,
                 n_pose_hypotheses: int | None = None, settings: GeometricSettings | None = None) -> list[PoseEstimate]:
        """Full estimate of every detection of one image, all detections in one batch (module docstring).

        Args:
            rgb: [H, W, 3] uint8 (its colours feed the score's colour term). K: [3, 3]. depth: [H, W]
                metres (0 / NaN = missing), required. detections: :class:`Detection` or (label, box[, score]) tuples.
            n_refiner_iterations: ICP rounds (default ``settings.n_refiner_iterations``).
            settings: this call's :class:`GeometricSettings` (default the estimator's; the search screens
                its candidates with a cheaper grid).

        Returns:
            one :class:`PoseEstimate` per detection; ``score`` = the verification score of the kept pose
            (its terms in ``verification``), ``coarse_score`` = the coarse score of the kept hypothesis;
            ``timings`` (seconds, shared by the detections of the call) "coarse", "refiner", "scoring", "total".

        Raises:
            DepthRequired: no depth. ValueError: bad image, K or depth size.
        """
        s = settings or self.settings
        t0 = time.perf_counter()
        depth, K = self._inputs(rgb, K, depth)
        n_rounds = s.n_refiner_iterations if n_refiner_iterations is None else int(n_refiner_iterations)
        top_k = s.n_pose_hypotheses if n_pose_hypotheses is None else int(n_pose_hypotheses)
        H, W = depth.shape

        def no_depth_in_box(d: Detection) -> str | None:
            if valid_pixels_in_box(depth, d.box) == 0:
                return f"no valid depth in the box {tuple(round(float(b), 1) for b in d.box)}"
            return None

        dets, results, keep = self.accepted_detections(detections, (H, W), no_depth_in_box)
        if not keep:
            return results
        grid = self.so3_grid(s.so3_grid_size)
        M = grid.shape[0]
        D = len(keep)
        labels = [dets[i].label for i in keep]
        depth_t, K_t = torch.from_numpy(depth), torch.as_tensor(K, dtype=torch.float32)
        boxes = torch.from_numpy(clip_boxes([[float(b) for b in dets[i].box] for i in keep], (H, W))).float()  # [D, 4]
        label_idx = self.viewpoints.label_indices(labels)                                               # [D]

        # Coarse: every grid rotation of every detection, scored from its sparse points in one pass.
        t = time.perf_counter()
        points = self.mesh_db.sample_points(labels, BOX_POINTS)[:, :PLACEMENT_POINTS]                    # [D, N, 3]
        TCO = torch.stack([place_hypotheses(grid, points[j], dets[i].box, depth, K, s.min_box_depth_pixels)
                           for j, i in enumerate(keep)])                                                # [D, M, 4, 4]
        tau = self._coarse_bands(labels)                                                                # [D]
        scores, TCO = self._coarse(label_idx.repeat_interleave(M), TCO.reshape(-1, 4, 4),
                                   boxes.repeat_interleave(M, 0), tau.repeat_interleave(M), depth_t, K_t)
        scores, TCO = scores.reshape(D, M), TCO.reshape(D, M, 4, 4)
        k = max(1, min(top_k, M))
        top = torch.sort(scores, dim=1, descending=True, stable=True).indices[:, :k]                     # [D, k]
        TCO_k = torch.gather(TCO, 1, top[..., None, None].expand(-1, -1, 4, 4)).double()                # [D, k, 4, 4]
        final = torch.gather(scores, 1, top)
        t_coarse = time.perf_counter() - t

        # Refine: round 1 for all k hypotheses of all detections, from a wide gate (the grid's steps);
        # the best few of each detection go on.
        t = time.perf_counter()
        if n_rounds > 0:
            gate0 = (2 * tau).clamp_min(0.02).double().repeat_interleave(k)
            TCO_k = self._refine_sparse(label_idx.repeat_interleave(k), TCO_k.reshape(-1, 4, 4), depth_t, K_t, 1,
                                        gate0, s.icp_iterations)
            final = self._estimate_scores(label_idx.repeat_interleave(k), TCO_k, boxes.repeat_interleave(k, 0),
                                          depth_t, K_t).reshape(D, k)
            n_final = max(1, min(s.n_finalists, k))
            best_k = torch.sort(final, dim=1, descending=True, stable=True).indices[:, :n_final]          # [D, n_final]
            top = torch.gather(top, 1, best_k)
            TCO_k = torch.gather(TCO_k.reshape(D, k, 4, 4), 1, best_k[..., None, None].expand(-1, -1, 4, 4))
            final = torch.gather(final, 1, best_k)
            if n_rounds > 1:
                TCO_k = self._refine_sparse(label_idx.repeat_interleave(n_final), TCO_k.reshape(-1, 4, 4), depth_t,
                                            K_t, n_rounds - 1, max(2 * s.score_tau, 0.02), s.icp_iterations)
                final = self._estimate_scores(label_idx.repeat_interleave(n_final), TCO_k,
                                              boxes.repeat_interleave(n_final, 0), depth_t, K_t).reshape(D, n_final)
            TCO_k = TCO_k.reshape(D, -1, 4, 4)
        t_refine = time.perf_counter() - t

        # Score: every finalist is verified (outline and colour tell apart poses that the depth cannot, e.g.
        # a box turned by 180°) and the best verified one is kept (ties: the better depth score).
        t = time.perf_counter()
        frame = frame_of(depth, rgb, K)
        n = TCO_k.shape[1]
        _, checked = self._verify(label_idx.repeat_interleave(n), TCO_k.reshape(-1, 4, 4), frame,
                                  boxes.repeat_interleave(n, 0))
        ranked = checked.rank.reshape(D, n).double() + 1e-6 * final.double()
        best = torch.sort(ranked, dim=1, descending=True, stable=True).indices[:, 0]                    # [D]
        rows = torch.arange(D)
        TCO_best, pick = TCO_k[rows, best], rows * n + best
        t_scoring = time.perf_counter() - t
        TCO_out = normalize_T(TCO_best.double()).numpy()                                               # [D, 4, 4]
        terms = checked.all_terms()
        total = time.perf_counter() - t0
        for j, i in enumerate(keep):
            r = results[i]
            if not bool(scores[j].gt(0).any()):
                r.error = "no pose hypothesis agrees with the depth in the box"
                continue
            r.TCO = TCO_out[j].copy()
            r.verification = terms[int(pick[j])]
            r.score = r.verification["score"]
            r.coarse_score = float(scores[j, top[j, best[j]]])
            r.timings = {"coarse": t_coarse, "refiner": t_refine, "scoring": t_scoring, "total": total}
        return results

    def search(self, rgb: np.ndarray, K: np.ndarray, depth: np.ndarray, targets: dict[str, int] | None = None,
               score_threshold: float = 0.3, known: Sequence[tuple[str, np.ndarray]] = ()) -> SearchResult:
        """Find the objects of ``targets`` in one frame without detections (:mod:`.search`; the interface's
        arguments)."""
        from .search import search_objects
        depth, K = self._inputs(rgb, K, depth)
        return search_objects(self, rgb, K, depth, targets, score_threshold, known, self.search_settings)

    def track(self, rgb: np.ndarray, K: np.ndarray, previous: Iterable[tuple[str, np.ndarray]],
              depth: np.ndarray | None = None, n_refiner_iterations: int = 1) -> list[PoseEstimate]:
        """Tracking step: sparse ICP of every tracked object from its previous pose onto the new depth image,
        all objects in one batch.

        Args:
            previous: (label, TCO [4, 4]) of each tracked object. depth: required.
            n_refiner_iterations: ICP rounds (each re-picks the viewpoint; 0: only score the previous pose).

        Returns:
            one :class:`PoseEstimate` per object; ``score`` = the verification score of the refined pose (no
            box term; its terms in ``verification``), ``box`` = the box of its projected silhouette (outline
            and surface points of its viewpoint).
        """
        t0 = time.perf_counter()
        n_rounds = int(n_refiner_iterations)
        if n_rounds < 0:
            raise ValueError(f"n_refiner_iterations must be >= 0, got {n_refiner_iterations}")
        depth, K = self._inputs(rgb, K, depth)
        results, keep, labels, TCO = check_previous_poses(previous, self.mesh_db)
        if not keep:
            return results
        s = self.settings
        depth_t, K_t = torch.from_numpy(depth), torch.as_tensor(K, dtype=torch.float32)
        label_idx = self.viewpoints.label_indices(labels)
        refined = self._refine_sparse(label_idx, TCO, depth_t, K_t, n_rounds, max(2 * s.score_tau, 0.02),
                                      s.track_icp_iterations)
        t_refine = time.perf_counter() - t0
        t = time.perf_counter()
        vp, checked = self._verify(label_idx, refined, frame_of(depth, rgb, K), None)
        silhouette = np.concatenate((vp.contour_points.numpy(), vp.points.numpy()), 1)
        new_boxes = camera_points_boxes(silhouette, K)
        total = time.perf_counter() - t0
        TCO_out = normalize_T_numpy(refined.numpy())                                                   # [B, 4, 4]
        terms = checked.all_terms()
        for j, i in enumerate(keep):
            r = results[i]
            r.TCO = TCO_out[j].copy()
            r.verification = terms[j]
            r.score = r.coarse_score = terms[j]["score"]
            r.box = tuple(float(v) for v in new_boxes[j])
            r.timings = {"refiner": t_refine, "scoring": time.perf_counter() - t, "total": total}
        return results
