"""``model="geometric"``: MegaPose's pipeline with the networks replaced by depth geometry — real poses
from an RGB-D camera with no learned weights, and no rendering at run time.

Each mesh has a precomputed sparse viewpoint model (:mod:`.sparse_viewpoints`, built once when the meshes
load and cached on disk): for 642 viewpoints around the object, 512 visible surface points with normals
(and colours) and 128 points on the silhouette outline. Every stage takes, for each pose, the points of the
viewpoint nearest to it, moved into the camera frame, and reads the depth image under them.

Full estimate (every detection of an image in one batch):

1. **Hypotheses**: every rotation of the SO(3) grid (72 / 576 / 4608), translated to the box by MegaPose's
   auto-depth rule, then moved along the ray of the box centre so that the front of the rotated mesh
   sits at the observed depth inside the box (median of the box's central part; auto-depth alone when
   the box has too little valid depth), and shifted so that its projected box fits the detection box.
2. **Coarse score** (:func:`.sparse_scores.coarse_scores`): the sparse points of each hypothesis are
   projected into the depth image; a per-hypothesis depth shift (robust median of observed − point
   depth) corrects its distance; the score is the agreement of point and observed depth
   (:mod:`.depth_agreement`: agree for, in front of free space against, occluded neither) times the IoU
   of the visible points' box with the detection box.
3. **Refine**: the best ``n_pose_hypotheses`` get one round of point-to-plane ICP on the depth image
   (:mod:`.sparse_icp`, all hypotheses of all detections in one batch) and are rescored; the best
   ``n_finalists`` get the remaining rounds and are rescored. A round re-picks each pose's nearest
   viewpoint. ``final_render_check`` adds one render-based ICP round and score on the
   kept pose (the former method; off by default: it is not more accurate, docs/geometric_model.md).

4. **Score**: the finalists are verified against the frame (:mod:`.verification`: depth agreement, box
   coverage, depth jumps across the outline, mesh colours) from the points of their nearest viewpoints
   (:func:`.pose_samples.samples_from_view_points`); the best verified one is kept, with that score.

Tracking step (all tracked objects of a frame in one batch): rounds of sparse ICP from the previous
poses onto the new depth image, then the same verification of the same points (no box term: the tracker
compares boxes itself), so that a track that slides onto the table loses its score. Scores are in [0, 1]
like the network's; 0.3 (the node's ``score_threshold``) separates confirmed poses from unconfirmed ones. The renderer is created only if something asks for it (overlays, markers, the
optional render check).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from ..geometry.camera import Z_MIN, K_crop_resize, check_K
from ..geometry.transforms import normalize_T
from ..hypotheses import DEFAULT_SO3_GRID_SIZE, load_so3_grid, poses_from_boxes_autodepth
from ..meshes import MeshDatabase, simplified_mesh
from .depth_agreement import depth_shift
from .projective_icp import align_to_depth, surface_from_depth
from .results import Detection, PoseEstimate, check_detection, check_previous_poses
from .sparse_icp import align_points_to_depth
from .pose_samples import samples_from_view_points
from .sparse_scores import coarse_scores, observe_view_points
from .sparse_viewpoints import SparseViewpointSet, ViewPoints, ViewpointSettings
from .verification import Observation, Verification, VerificationSettings, observation, verify

MODEL_NAME = "geometric"
N_POINTS = 2000   # mesh samples for the front-depth placement and the projected boxes


def coarse_label(label: str) -> str:
    """Renderer label of the simplified mesh that the coarse stage draws."""
    return f"{label}#coarse"


class DepthRequired(ValueError):
    """The geometric model was called without a depth image."""


@dataclasses.dataclass
class GeometricSettings:
    """Knobs of the geometric model.

    Attributes:
        so3_grid_size: coarse rotations per detection (72, 576 or 4608).
        n_pose_hypotheses: best coarse hypotheses given a first round of sparse ICP.
        n_finalists: best of those after rescoring, given the remaining rounds.
        n_refiner_iterations: ICP rounds of a full estimate (a tracking step takes its own count).
        crop_hw: (H, W) of the renders of the optional render check; the crop around the box has this aspect.
        crop_margin: crop size / box size.
        coarse_tau: agreement band of the coarse score, as a fraction of the object diameter (the grid's
            rotation steps leave depth errors of this order); at least ``min_tau``.
        score_tau: agreement band of the final and tracking scores (metres; sensor noise + pose error).
        min_tau: smallest band (metres).
        icp_iterations: ICP steps per round of a full estimate.
        track_icp_iterations: ICP steps per round of a tracking step (the motion between frames is small).
        min_box_depth_pixels: fewer valid depth pixels in the box: auto-depth placement only.
        coarse_max_faces: renders of the simplified mesh (``coarse_label``) draw it decimated to this many
            faces (per-vertex work dominates them).
        viewpoints: the build of the sparse viewpoint models (:class:`ViewpointSettings`).
        viewpoint_cache_dir: folder of their cache (None: ``$MEGAPOSE_CACHE_DIR`` or ~/.cache/megapose_ros;
            False: build every time, keep nothing on disk).
        final_render_check: after the sparse rounds, one render-based ICP round and score of the kept pose.
    """

    so3_grid_size: int = DEFAULT_SO3_GRID_SIZE
    n_pose_hypotheses: int = 24
    n_finalists: int = 3
    n_refiner_iterations: int = 3
    crop_hw: tuple[int, int] = (96, 128)
    crop_margin: float = 1.2
    coarse_tau: float = 0.05
    score_tau: float = 0.01
    min_tau: float = 0.01
    icp_iterations: int = 15
    track_icp_iterations: int = 8
    min_box_depth_pixels: int = 30
    coarse_max_faces: int = 2000
    viewpoints: ViewpointSettings = dataclasses.field(default_factory=ViewpointSettings)
    viewpoint_cache_dir: str | Path | bool | None = None
    final_render_check: bool = False


@dataclasses.dataclass
class _Crop:
    """A crop of the image resampled to (h, w): ``K`` [3, 3] of the crop,
    ``cols`` [w] and ``rows`` [h] image coordinates of the crop pixel centres (``u``, ``v`` [h·w] per
    pixel), ``pixel`` [2] crop pixel size in image pixels."""

    K: torch.Tensor
    cols: torch.Tensor
    rows: torch.Tensor
    pixel: torch.Tensor

    @functools.cached_property
    def u(self) -> torch.Tensor:
        return self.cols.repeat(self.rows.shape[0])

    @functools.cached_property
    def v(self) -> torch.Tensor:
        return self.rows.repeat_interleave(self.cols.shape[0])


class GeometricPoseEstimator:
    """The training-free RGB-D estimator and tracker (module docstring); the interface of
    :class:`~megapose_core.inference.estimator.PoseEstimator` (``estimate``, ``track``, ``labels``, ...).

    Args:
        mesh_db: the objects. settings: :class:`GeometricSettings`. renderer: a renderer over ``mesh_db``.
    """

    requires_depth = True

    def __init__(self, mesh_db: MeshDatabase, settings: GeometricSettings | None = None, renderer=None,
                 model_name: str = MODEL_NAME):
        self.mesh_db = mesh_db
        self.settings = settings or GeometricSettings()
        self.model_name = model_name
        self._renderer = renderer
        self._grids: dict[int, torch.Tensor] = {}
        self._diameters: dict[str, float] = {}
        t = time.perf_counter()
        self.viewpoints = SparseViewpointSet.for_meshes([mesh_db[label] for label in mesh_db.labels],
                                                        self.settings.viewpoints, self.settings.viewpoint_cache_dir)
        self.viewpoint_load_s = time.perf_counter() - t
        self.verification_settings = VerificationSettings(depth_tau=self.settings.score_tau)

    @property
    def renderer(self):
        """The renderer over ``mesh_db`` (with the simplified meshes), created on first use: the estimate
        and tracking steps never need it unless ``final_render_check`` is on."""
        if self._renderer is None:
            from ..rendering import Renderer
            self._renderer = Renderer(self.mesh_db)
            self._renderer.add_meshes(simplified_mesh(self.mesh_db[label], self.settings.coarse_max_faces,
                                                      coarse_label(label)) for label in self.mesh_db.labels)
        return self._renderer

    @classmethod
    def create(cls, meshes_dir: str | Path, mesh_units: str = "mm", labels: Sequence[str] | None = None,
               num_threads: int | None = None, **settings) -> "GeometricPoseEstimator":
        """Estimator from a meshes folder; ``settings`` override :class:`GeometricSettings` fields (fields
        of the network settings that do not apply here, e.g. ``run_icp``, are ignored)."""
        from .runtime import configure_runtime
        configure_runtime(num_threads)
        fields = {f.name for f in dataclasses.fields(GeometricSettings)}
        merged = GeometricSettings(**{k: v for k, v in settings.items() if k in fields and v is not None})
        if merged.so3_grid_size == 512:
            merged.so3_grid_size = 576
        return cls(MeshDatabase.from_folder(meshes_dir, units=mesh_units, labels=labels), merged)

    # -- facts -------------------------------------------------------------------------------------
    @property
    def labels(self) -> list[str]:
        return self.mesh_db.labels

    def mesh_extents(self, label: str) -> np.ndarray:
        """[3] axis-aligned size of the mesh in metres."""
        return self.mesh_db[label].extents

    def mesh_aabb(self, label: str) -> np.ndarray:
        """[2, 3] min and max corners of the mesh's axis-aligned bounding box in the object frame (metres)."""
        return self.mesh_db[label].aabb

    def diameter(self, label: str) -> float:
        """Largest extent of the mesh's bounding box (metres), the scale of the agreement bands."""
        if label not in self._diameters:
            self._diameters[label] = float(np.linalg.norm(self.mesh_db[label].extents))
        return self._diameters[label]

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
        K_t = torch.as_tensor(np.asarray(K, dtype=np.float32)).reshape(1, 3, 3)
        check_K(K_t)
        # Not sanitised here (a full-image pass per frame): every reader treats 0, NaN, inf and negative
        # values as "no measurement" (``_valid``, ``observed_at``).
        return np.asarray(depth, dtype=np.float32), np.asarray(K, dtype=np.float64).reshape(3, 3)

    def _crop(self, box: Sequence[float], K: np.ndarray) -> _Crop:
        """Crop of ``box`` (x1, y1, x2, y2) with the margin and the aspect of ``crop_hw``."""
        h, w = self.settings.crop_hw
        x1, y1, x2, y2 = (float(b) for b in box)
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        width = self.settings.crop_margin * max(x2 - x1, (y2 - y1) * w / h)
        height = width * h / w
        crop_box = torch.tensor([cx - width / 2, cy - height / 2, cx + width / 2, cy + height / 2])
        K_c = K_crop_resize(torch.as_tensor(K, dtype=torch.float32)[None], crop_box[None], (h, w))[0]
        sx, sy = w / width, h / height
        cols = (torch.arange(w, dtype=torch.float64) - (w - 1) / 2) / sx + cx
        rows = (torch.arange(h, dtype=torch.float64) - (h - 1) / 2) / sy + cy
        return _Crop(K_c, cols, rows, torch.tensor([1 / sx, 1 / sy]))

    # -- stages ------------------------------------------------------------------------------------
    def _place_at_depth(self, TCO: torch.Tensor, label: str, depth: np.ndarray, box) -> torch.Tensor:
        """Move hypotheses [M, 4, 4] along their ray so that the front of the mesh (20th percentile of the
        rotated points' depth) lies at the median observed depth of the box's central part."""
        x1, y1, x2, y2 = (float(b) for b in box)
        H, W = depth.shape
        cx, cy, hw, hh = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) * 0.35, (y2 - y1) * 0.35
        region = depth[max(0, int(cy - hh)):min(H, int(np.ceil(cy + hh)) + 1),
                       max(0, int(cx - hw)):min(W, int(np.ceil(cx + hw)) + 1)]
        valid = region[_valid(region) > 0]
        if valid.size < self.settings.min_box_depth_pixels:
            return TCO
        z_ref = float(np.median(valid))
        points = self.mesh_db.sample_points([label], N_POINTS)[0].numpy()           # [N, 3]
        z_rel = points @ TCO[:, 2, :3].numpy().T                                     # [N, M]
        front = torch.from_numpy(np.quantile(z_rel, 0.2, axis=0))                    # [M] (numpy: no full sort)
        new_z = (z_ref - front).clamp_min(0.05)
        out = TCO.clone()
        out[:, :3, 3] = TCO[:, :3, 3] * (new_z / TCO[:, 2, 3])[:, None]
        return out

    def _align_to_box(self, TCO: torch.Tensor, label: str, box: torch.Tensor, K: torch.Tensor,
                      hw: tuple[int, int]) -> torch.Tensor:
        """Shift hypotheses [M, 4, 4] parallel to the image so that the box of their projected mesh fits the
        detection box: centre on centre, or, where the detection box ends at the image border (a truncated
        object), the edge on the other side on that box edge."""
        H, W = hw
        M = TCO.shape[0]
        rend = self.project_boxes([label] * M, TCO, K)                              # [M, 4]
        shifts = []
        for lo, hi, size in ((0, 2, W), (1, 3, H)):
            at_lo, at_hi = bool(box[lo] <= 1), bool(box[hi] >= size - 1)
            if at_lo and not at_hi:
                shifts.append(box[hi] - rend[:, hi])
            elif at_hi and not at_lo:
                shifts.append(box[lo] - rend[:, lo])
            else:
                shifts.append((box[lo] + box[hi]) / 2 - (rend[:, lo] + rend[:, hi]) / 2)
        out = TCO.clone()
        z = TCO[:, 2, 3]
        out[:, 0, 3] += shifts[0] * z / K[0, 0]
        out[:, 1, 3] += shifts[1] * z / K[1, 1]
        return out

    def _hypotheses(self, label: str, box, depth: np.ndarray, K: np.ndarray, grid: torch.Tensor) -> torch.Tensor:
        """[M, 4, 4] poses of every grid rotation placed in the box (module docstring, step 1)."""
        M = grid.shape[0]
        K_t = torch.as_tensor(K, dtype=torch.float32)
        box_t = torch.tensor([float(b) for b in box])
        points = self.mesh_db.sample_points([label], N_POINTS)
        TCO = poses_from_boxes_autodepth(box_t[None].expand(M, 4), points.expand(M, -1, -1),
                                         K_t[None].expand(M, 3, 3), grid)
        TCO = self._place_at_depth(TCO, label, depth, box)
        return self._align_to_box(TCO, label, box_t, K_t, depth.shape)

    def _coarse_bands(self, labels: Sequence[str]) -> torch.Tensor:
        """[B] agreement band of the coarse score for each label (metres)."""
        s = self.settings
        return torch.tensor([max(s.min_tau, s.coarse_tau * self.diameter(l)) for l in labels])

    def _coarse(self, label_idx: torch.Tensor, TCO: torch.Tensor, boxes: torch.Tensor, tau: torch.Tensor,
                depth_t: torch.Tensor, K_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scores [N] and depth-corrected poses [N, 4, 4] of hypotheses TCO [N, 4, 4] of objects
        ``label_idx`` [N] for detection boxes [N, 4] (clipped to the image), coarse bands ``tau`` [N]."""
        obs = observe_view_points(self.viewpoints.view_points(label_idx, TCO), depth_t, K_t)
        shift = depth_shift(obs.z, obs.observed, window=(2 * tau).clamp_min(0.02))
        scores = coarse_scores(obs.shifted(shift), tau, boxes)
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
        obs = observe_view_points(self.viewpoints.view_points(label_idx, TCO.float()), depth_t, K_t)
        return coarse_scores(obs, self.settings.score_tau, boxes)

    def _refine(self, labels: Sequence[str], TCO: torch.Tensor, crops: Sequence[_Crop], depth: np.ndarray,
                K: np.ndarray, n_rounds: int, first_gate: float, n_iterations: int | None = None
                ) -> tuple[torch.Tensor, list]:
        """Rounds of (render at the crop, ICP onto ``depth``) for poses [B, 4, 4]; returns the poses and,
        per pose, the moved surface samples of the last round (or None without any round)."""
        s = self.settings
        h, w = s.crop_hw
        TCO = TCO.double().clone()
        moved = [None] * len(labels)
        for round_index in range(n_rounds):
            Ks = torch.stack([c.K for c in crops])
            rendered = self.renderer.render_depth(list(labels), TCO.float(), Ks, (h, w))[:, 0].numpy()
            for b in range(len(labels)):
                samples = surface_from_depth(rendered[b], crops[b].K.double().numpy())
                gate0 = first_gate if round_index == 0 else max(2 * s.score_tau, 0.02)
                result = align_to_depth(samples, depth, K, gate_start=gate0, gate_end=s.score_tau / 2,
                                        n_iterations=n_iterations or s.icp_iterations)
                TCO[b] = torch.from_numpy(result.T) @ TCO[b]
                moved[b] = samples.moved(result.T)
        return TCO, moved

    def _verify(self, label_idx: torch.Tensor, TCO: torch.Tensor, obs: Observation,
                boxes: torch.Tensor | None) -> tuple[ViewPoints, Verification]:
        """:func:`~.verification.verify` of poses TCO [B, 4, 4] of objects ``label_idx`` [B] from the points of
        their nearest viewpoints (no render); ``boxes`` [B, 4] detection boxes, or None (tracking). Returns
        those view points and the verification."""
        vp = self.viewpoints.view_points(label_idx, TCO.float())
        samples = samples_from_view_points(vp, obs.K, self.viewpoints.label_has_colors(label_idx))
        return vp, verify(samples, obs, boxes, self.verification_settings)

    def _grid(self, n: int) -> torch.Tensor:
        if n not in self._grids:
            self._grids[n] = load_so3_grid(n)
        return self._grids[n]

    # -- the two entry points -----------------------------------------------------------------------
    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: Iterable[Detection | tuple],
                 depth: np.ndarray | None = None, n_refiner_iterations: int | None = None,
                 n_pose_hypotheses: int | None = None) -> list[PoseEstimate]:
        """Full estimate of every detection of one image, all detections in one batch (module docstring).

        Args:
            rgb: [H, W, 3] uint8 (its colours feed the score's colour term). K: [3, 3]. depth: [H, W]
                metres (0 / NaN = missing), required. detections: :class:`Detection` or (label, box[, score]) tuples.
            n_refiner_iterations: ICP rounds (default ``settings.n_refiner_iterations``).

        Returns:
            one :class:`PoseEstimate` per detection; ``score`` = the verification score of the kept pose
            (its terms in ``verification``), ``coarse_score`` = the coarse score of the kept hypothesis;
            ``timings`` (seconds, shared by the detections of the call) "coarse", "refiner", "scoring", "total".

        Raises:
            DepthRequired: no depth. ValueError: bad image, K or depth size.
        """
        s = self.settings
        t0 = time.perf_counter()
        depth, K = self._inputs(rgb, K, depth)
        n_rounds = s.n_refiner_iterations if n_refiner_iterations is None else int(n_refiner_iterations)
        top_k = s.n_pose_hypotheses if n_pose_hypotheses is None else int(n_pose_hypotheses)
        dets = [d if isinstance(d, Detection) else Detection(*d) for d in detections]
        results = [PoseEstimate(label=d.label, TCO=None, box=tuple(float(v) for v in d.box)) for d in dets]
        grid = self._grid(s.so3_grid_size)
        M = grid.shape[0]
        H, W = depth.shape
        keep = []
        for i, d in enumerate(dets):
            problem = check_detection(d, (H, W), self.mesh_db)
            if problem is None and _valid_pixels_in_box(depth, d.box) == 0:
                problem = f"no valid depth in the box {tuple(round(float(b), 1) for b in d.box)}"
            if problem:
                results[i].error = problem
            else:
                keep.append(i)
        if not keep:
            return results
        D = len(keep)
        labels = [dets[i].label for i in keep]
        depth_t, K_t = torch.from_numpy(depth), torch.as_tensor(K, dtype=torch.float32)
        boxes = torch.stack([_clip_box(torch.tensor([float(b) for b in dets[i].box]), (H, W)) for i in keep])  # [D, 4]
        label_idx = self.viewpoints.label_indices(labels)                                               # [D]

        # Coarse: every grid rotation of every detection, scored from its sparse points in one pass.
        t = time.perf_counter()
        TCO = torch.stack([self._hypotheses(dets[i].label, dets[i].box, depth, K, grid) for i in keep])  # [D, M, 4, 4]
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
        obs = observation(depth, rgb, K)
        n = TCO_k.shape[1]
        _, checked = self._verify(label_idx.repeat_interleave(n), TCO_k.reshape(-1, 4, 4), obs,
                                  boxes.repeat_interleave(n, 0))
        ranked = checked.score.reshape(D, n).double() + 1e-6 * final.double()
        best = torch.sort(ranked, dim=1, descending=True, stable=True).indices[:, 0]                    # [D]
        rows = torch.arange(D)
        TCO_best, pick = TCO_k[rows, best], rows * n + best
        if s.final_render_check and n_rounds > 0:
            crops = [self._crop(dets[i].box, K) for i in keep]
            TCO_best, _ = self._refine(labels, TCO_best, crops, depth, K, 1, max(2 * s.score_tau, 0.02))
            (_, checked), pick = self._verify(label_idx, TCO_best, obs, boxes), rows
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

    def track(self, rgb: np.ndarray, K: np.ndarray, previous: Iterable[tuple[str, np.ndarray]],
              depth: np.ndarray | None = None, n_refiner_iterations: int = 1,
              rescore: bool | None = None) -> list[PoseEstimate]:
        """Tracking step: sparse ICP of every tracked object from its previous pose onto the new depth image,
        all objects in one batch.

        Args:
            previous: (label, TCO [4, 4]) of each tracked object. depth: required.
            n_refiner_iterations: ICP rounds (each re-picks the viewpoint; 0: only score the previous pose).
            rescore: unused (the score always comes from the refined pose).

        Returns:
            one :class:`PoseEstimate` per object; ``score`` = the verification score of the refined pose (no
            box term; its terms in ``verification``), ``box`` =
            the box of its projected silhouette (outline and surface points of its viewpoint).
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
        vp, checked = self._verify(label_idx, refined, observation(depth, rgb, K), None)
        new_boxes = _outline_boxes(vp, K_t)
        total = time.perf_counter() - t0
        TCO_out = normalize_T(refined.double()).numpy()                                                # [B, 4, 4]
        terms = checked.all_terms()
        for j, i in enumerate(keep):
            r = results[i]
            r.TCO = TCO_out[j].copy()
            r.verification = terms[j]
            r.score = r.coarse_score = terms[j]["score"]
            r.box = tuple(float(v) for v in new_boxes[j])
            r.timings = {"refiner": t_refine, "scoring": time.perf_counter() - t, "total": total}
        return results

    def project_boxes(self, labels: Sequence[str], TCO: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """[B, 4] boxes of the projected mesh points at poses TCO [B, 4, 4] with K [3, 3] (the rule of
        :func:`~megapose_core.geometry.camera.project_points`, in numpy: faster for hundreds of poses)."""
        points = self.mesh_db.sample_points(list(labels), N_POINTS).numpy()         # [B, N, 3]
        P = K.float().numpy() @ TCO[:, :3, :].float().numpy()                       # [B, 3, 4]
        suv = P[:, :, :3] @ points.transpose(0, 2, 1) + P[:, :, 3:]                  # [B, 3, N]
        z = np.maximum(suv[:, 2], Z_MIN)
        u, v = suv[:, 0] / z, suv[:, 1] / z
        return torch.from_numpy(np.stack((u.min(1), v.min(1), u.max(1), v.max(1)), -1))


def _valid(depth: np.ndarray) -> np.ndarray:
    """float32 copy of depth values with every invalid one (0, NaN, inf, negative) set to 0."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))


def _clip_box(box: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """[4] box clipped to an (H, W) image: the part of a detection box that the visible silhouette can cover."""
    H, W = hw
    return torch.stack((box[0].clamp(0, W), box[1].clamp(0, H), box[2].clamp(0, W), box[3].clamp(0, H)))


def _valid_pixels_in_box(depth: np.ndarray, box) -> int:
    """Number of valid depth pixels inside a box (x1, y1, x2, y2) of the [H, W] image."""
    H, W = depth.shape
    x1, y1, x2, y2 = (float(b) for b in box)
    region = depth[max(0, int(np.floor(y1))):min(H, int(np.ceil(y2))), max(0, int(np.floor(x1))):min(W, int(np.ceil(x2)))]
    return int((_valid(region) > 0).sum())


def _outline_boxes(vp, K: torch.Tensor) -> torch.Tensor:
    """[B, 4] boxes of the projected outline and surface points of :class:`ViewPoints` ``vp`` with K [3, 3]
    (numpy: a torch reduction over a few hundred points costs more in thread wake-ups than in work)."""
    pts = np.concatenate((vp.contour_points.numpy(), vp.points.numpy()), 1)
    k = K.double().numpy()
    z = np.maximum(pts[..., 2], 1e-6)
    u, v = k[0, 0] * pts[..., 0] / z + k[0, 2], k[1, 1] * pts[..., 1] / z + k[1, 2]
    return torch.from_numpy(np.stack((u.min(1), v.min(1), u.max(1), v.max(1)), -1))
