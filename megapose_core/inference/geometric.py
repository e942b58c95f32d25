"""``model="geometric"``: MegaPose's pipeline with the networks replaced by depth geometry — real poses
from an RGB-D camera with no learned weights.

Full estimate of one detection (box + depth image):

1. **Hypotheses**: every rotation of the SO(3) grid (72 / 576 / 4608), translated to the box by MegaPose's
   auto-depth rule, then moved along the ray of the box centre so that the front of the rotated mesh
   sits at the observed depth inside the box (median of the box's central part; auto-depth alone when
   the box has too little valid depth).
2. **Coarse score**: each hypothesis' depth is rendered in one batch at a small crop of the box
   (``crop_hw``); a per-hypothesis depth shift (robust median of observed − rendered) corrects its
   distance; the score is the agreement of rendered and observed depth (:mod:`.depth_agreement`: agree
   for, rendered in front of free space against, occluded neither) times the IoU of the visible
   silhouette's box with the detection box.
3. **Refine**: the best ``n_pose_hypotheses`` get one round of render + point-to-plane ICP on the depth
   image (:mod:`.projective_icp`) and are rescored; the best ``n_finalists`` get the remaining rounds, are
   rescored, and the best is kept.
4. **Score**: the kept pose is verified against the frame (:mod:`.verification`: depth agreement, box
   coverage, depth jumps along the outline, mesh colours), from one depth + colour render of it.

Tracking step of one object: render at the previous pose, ICP onto the new depth image, score by the same
verification (no box term: the tracker compares boxes itself) from the ICP's moved surface samples, with no
further render. Scores are in [0, 1] like the network's; 0.3 (the node's ``score_threshold``) separates
confirmed poses from unconfirmed ones.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from ..geometry.camera import K_crop_resize, boxes_from_uv, check_K, project_points
from ..geometry.transforms import normalize_T
from ..hypotheses import DEFAULT_SO3_GRID_SIZE, load_so3_grid, poses_from_boxes_autodepth
from ..meshes import MeshDatabase, simplified_mesh
from .depth_agreement import box_iou, depth_agreement, depth_shift, grid_masked_boxes, masked_boxes
from .estimator import Detection, PoseEstimate, check_detection, check_previous_poses
from .pose_samples import MeshColors, has_colors, samples_from_renders, samples_from_surfaces
from .projective_icp import align_to_depth, observed_at, surface_from_depth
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
        n_pose_hypotheses: best coarse hypotheses given a first round of render + ICP.
        n_finalists: best of those after rescoring, given the remaining rounds.
        n_refiner_iterations: render + ICP rounds of a full estimate (a tracking step takes its own count).
        crop_hw: (H, W) of the coarse depth renders; the crop around the box has this aspect.
        crop_margin: crop size / box size.
        coarse_tau: agreement band of the coarse score, as a fraction of the object diameter (the grid's
            rotation steps leave depth errors of this order); at least ``min_tau``.
        score_tau: agreement band of the final and tracking scores (metres; sensor noise + pose error).
        min_tau: smallest band (metres).
        icp_iterations: ICP steps per round of a full estimate.
        track_icp_iterations: ICP steps per round of a tracking step (the motion between frames is small).
        min_box_depth_pixels: fewer valid depth pixels in the box: auto-depth placement only.
        coarse_max_faces: the coarse renders draw the mesh decimated to this many faces (per-vertex
            work dominates them; ICP and scores use the full mesh).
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
        if renderer is None:
            from ..rendering import Renderer
            renderer = Renderer(mesh_db)
        self.renderer = renderer
        renderer.add_meshes(simplified_mesh(mesh_db[label], self.settings.coarse_max_faces, coarse_label(label))
                            for label in mesh_db.labels)
        self._grids: dict[int, torch.Tensor] = {}
        self._diameters: dict[str, float] = {}
        self._has_colors: dict[str, bool] = {}
        self._mesh_colors = MeshColors()
        self.verification_settings = VerificationSettings(depth_tau=self.settings.score_tau)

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

    @staticmethod
    def _sample(depth: np.ndarray, crop: _Crop) -> torch.Tensor:
        """[h·w] observed depth at the crop pixel centres (nearest pixel; 0 outside the image)."""
        H, W = depth.shape
        ui = torch.round(crop.u).long()
        vi = torch.round(crop.v).long()
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        out = torch.zeros(ui.shape[0], dtype=torch.float32)
        out[inside] = torch.from_numpy(_valid(depth[vi[inside].numpy(), ui[inside].numpy()]))
        return out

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
        points = self.mesh_db.sample_points([label], N_POINTS)[0]                   # [N, 3]
        z_rel = points @ TCO[:, 2, :3].T                                             # [N, M]
        front = torch.quantile(z_rel, 0.2, dim=0)                                    # [M]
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

    def _coarse(self, label: str, box, depth: np.ndarray, K: np.ndarray, grid: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, _Crop, int]:
        """Scores [M] and depth-corrected poses [M, 4, 4] of every grid rotation; the crop; valid depth
        pixels in the box."""
        s = self.settings
        M = grid.shape[0]
        K_t = torch.as_tensor(K, dtype=torch.float32)
        box_t = torch.tensor([float(b) for b in box])
        in_image = _clip_box(box_t, depth.shape)
        points = self.mesh_db.sample_points([label], N_POINTS)
        TCO = poses_from_boxes_autodepth(box_t[None].expand(M, 4), points.expand(M, -1, -1),
                                         K_t[None].expand(M, 3, 3), grid)
        TCO = self._place_at_depth(TCO, label, depth, box)
        TCO = self._align_to_box(TCO, label, box_t, K_t, depth.shape)
        crop = self._crop(box, K)
        observed = self._sample(depth, crop)
        in_box = (crop.u >= box_t[0]) & (crop.u < box_t[2]) & (crop.v >= box_t[1]) & (crop.v < box_t[3])
        n_valid = int(((observed > 0) & in_box).sum())
        h, w = s.crop_hw
        rendered = self.renderer.render_depth([coarse_label(label)] * M, TCO, crop.K[None].expand(M, 3, 3),
                                              (h, w)).reshape(M, -1)
        diam = self.diameter(label)
        tau = max(s.min_tau, s.coarse_tau * diam)
        shift = depth_shift(rendered, observed, window=max(2 * tau, 0.02))
        rendered = torch.where(rendered > 0, rendered + shift[:, None], rendered)
        agreement = depth_agreement(rendered, observed, tau)
        H, W = depth.shape
        in_view = ((crop.u >= -0.5) & (crop.u < W - 0.5) & (crop.v >= -0.5) & (crop.v < H - 0.5))
        visible = (agreement.visible & in_view).reshape(M, h, w)    # the silhouette the camera could see
        visible_boxes = grid_masked_boxes(visible, crop.cols, crop.rows, crop.pixel / 2)
        iou = box_iou(visible_boxes, in_image)
        z = TCO[:, 2, 3]
        TCO[:, :3, 3] *= ((z + shift).clamp_min(0.05) / z)[:, None]
        return agreement.score * iou, TCO, crop, n_valid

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

    def _final_scores(self, moved, depth: np.ndarray, K: np.ndarray, boxes: torch.Tensor | None) -> torch.Tensor:
        """[B] score of each pose from its moved surface samples: depth agreement (× visible-box IoU with
        ``boxes`` [B, 4] when given)."""
        s = self.settings
        scores = torch.zeros(len(moved))
        for b, samples in enumerate(moved):
            if samples is None or len(samples.points) == 0:
                continue
            observed, u, v = observed_at(samples.points, depth, K)
            agreement = depth_agreement(torch.from_numpy(samples.points[:, 2])[None],
                                        torch.from_numpy(observed)[None], s.score_tau)
            score = agreement.score[0]
            if boxes is not None:
                vis_box = masked_boxes(agreement.visible, torch.from_numpy(u)[None], torch.from_numpy(v)[None])
                score = score * box_iou(vis_box, boxes[b][None])[0]
            scores[b] = float(score)
        return scores

    def _verify(self, labels: Sequence[str], TCO: torch.Tensor, crops: Sequence[_Crop], obs: Observation,
                boxes: torch.Tensor | None) -> Verification:
        """:func:`~.verification.verify` of poses TCO [B, 4, 4] from one depth + colour render each at its
        crop (surface, mesh colours and outline: :mod:`.pose_samples`); ``boxes`` [B, 4] or None (tracking)."""
        h, w = self.settings.crop_hw
        Ks = torch.stack([c.K for c in crops])
        has_color = self._mesh_has_colors(labels)
        outputs = ("rgb", "depth") if any(has_color) else ("depth",)
        rendered = self.renderer.render(list(labels), TCO.float(), Ks, (h, w), outputs=outputs)
        samples = samples_from_renders(rendered.depth[:, 0], Ks, rendered.rgb, has_color)
        return verify(samples, obs, boxes, self.verification_settings)

    def _verify_moved(self, labels: Sequence[str], TCO: torch.Tensor, crops: Sequence[_Crop], moved,
                      obs: Observation) -> Verification:
        """:func:`~.verification.verify` of poses TCO [B, 4, 4] with no render: from the surface samples
        ``moved`` that the ICP moved to them (:func:`~.pose_samples.samples_from_surfaces`), no box term."""
        Ks = torch.stack([c.K for c in crops])
        samples = samples_from_surfaces(moved, Ks, self.settings.crop_hw, TCO, [self.mesh_db[label] for label in labels],
                                        self._mesh_colors, self._mesh_has_colors(labels))
        return verify(samples, obs, None, self.verification_settings)

    def _mesh_has_colors(self, labels: Sequence[str]) -> list[bool]:
        for label in labels:
            if label not in self._has_colors:
                self._has_colors[label] = has_colors(self.mesh_db[label])
        return [self._has_colors[label] for label in labels]

    def _grid(self, n: int) -> torch.Tensor:
        if n not in self._grids:
            self._grids[n] = load_so3_grid(n)
        return self._grids[n]

    # -- the two entry points -----------------------------------------------------------------------
    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: Iterable[Detection | tuple],
                 depth: np.ndarray | None = None, n_refiner_iterations: int | None = None,
                 n_pose_hypotheses: int | None = None) -> list[PoseEstimate]:
        """Full estimate of every detection of one image (module docstring).

        Args:
            rgb: [H, W, 3] (only its size is used). K: [3, 3]. depth: [H, W] metres (0 / NaN = missing),
                required. detections: :class:`Detection` or (label, box[, score]) tuples.
            n_refiner_iterations: render + ICP rounds (default ``settings.n_refiner_iterations``).

        Returns:
            one :class:`PoseEstimate` per detection; ``score`` = the verification score of the kept pose
            (its terms in ``verification``), ``coarse_score`` = the coarse score of the kept hypothesis.

        Raises:
            DepthRequired: no depth. ValueError: bad image, K or depth size.
        """
        s = self.settings
        t0 = time.perf_counter()
        depth, K = self._inputs(rgb, K, depth)
        n_rounds = s.n_refiner_iterations if n_refiner_iterations is None else int(n_refiner_iterations)
        top_k = s.n_pose_hypotheses if n_pose_hypotheses is None else int(n_pose_hypotheses)
        dets = [d if isinstance(d, Detection) else Detection(*d) for d in detections]
        obs = observation(depth, rgb, K)
        results = [PoseEstimate(label=d.label, TCO=None, box=tuple(float(v) for v in d.box)) for d in dets]
        grid = self._grid(s.so3_grid_size)
        H, W = depth.shape
        for i, d in enumerate(dets):
            problem = check_detection(d, (H, W), self.mesh_db)
            if problem:
                results[i].error = problem
                continue
            t = time.perf_counter()
            scores, TCO, crop, n_valid = self._coarse(d.label, d.box, depth, K, grid)
            if n_valid == 0 or not bool((scores > 0).any()):
                results[i].error = (f"no valid depth in the box {tuple(round(float(b), 1) for b in d.box)}"
                                    if n_valid == 0 else "no pose hypothesis agrees with the depth in the box")
                continue
            k = max(1, min(top_k, len(scores)))
            top = torch.sort(scores, descending=True, stable=True).indices[:k]
            t_coarse = time.perf_counter() - t
            t = time.perf_counter()
            box_t = _clip_box(torch.tensor([float(b) for b in d.box]), (H, W))   # the silhouette is seen in the image
            TCO_k, final = TCO[top].double(), scores[top]
            if n_rounds > 0:
                # Round 1 for all k hypotheses, from a wide gate (the grid's steps); the best few go on.
                gate0 = max(0.02, 2 * max(s.min_tau, s.coarse_tau * self.diameter(d.label)))
                TCO_k, moved = self._refine([d.label] * k, TCO_k, [crop] * k, depth, K, 1, gate0)
                final = self._final_scores(moved, depth, K, box_t[None].expand(k, 4))
                n_final = max(1, min(s.n_finalists, k))
                keep = torch.sort(final, descending=True, stable=True).indices[:n_final]
                top, TCO_k = top[keep], TCO_k[keep]
                if n_rounds > 1:
                    TCO_k, moved = self._refine([d.label] * n_final, TCO_k, [crop] * n_final, depth, K,
                                                n_rounds - 1, max(2 * s.score_tau, 0.02))
                    final = self._final_scores(moved, depth, K, box_t[None].expand(n_final, 4))
                else:
                    final = final[keep]
            best = int(torch.sort(final, descending=True, stable=True).indices[0])
            r = results[i]
            r.TCO = normalize_T(TCO_k[best].double()).numpy()
            t_refine = time.perf_counter() - t
            t = time.perf_counter()
            checked = self._verify([d.label], torch.from_numpy(r.TCO)[None], [crop], obs, box_t[None])
            r.score = float(checked.score[0])
            r.verification = checked.terms(0)
            r.coarse_score = float(scores[top[best]])
            r.timings = {"coarse": t_coarse, "refiner": t_refine, "scoring": time.perf_counter() - t}
        total = time.perf_counter() - t0
        for r in results:
            if r.ok:
                r.timings["total"] = total
        return results

    def track(self, rgb: np.ndarray, K: np.ndarray, previous: Iterable[tuple[str, np.ndarray]],
              depth: np.ndarray | None = None, n_refiner_iterations: int = 1,
              rescore: bool | None = None) -> list[PoseEstimate]:
        """Tracking step: ICP of each object from its previous pose onto the new depth image.

        Args:
            previous: (label, TCO [4, 4]) of each tracked object. depth: required.
            n_refiner_iterations: render + ICP rounds (0: only score the previous pose).
            rescore: unused (the score always comes from the refined pose).

        Returns:
            one :class:`PoseEstimate` per object; ``score`` = the verification score of the refined pose
            (no box term; its terms in ``verification``), ``box`` = the box of its projected mesh points.
        """
        t0 = time.perf_counter()
        n_rounds = int(n_refiner_iterations)
        if n_rounds < 0:
            raise ValueError(f"n_refiner_iterations must be >= 0, got {n_refiner_iterations}")
        depth, K = self._inputs(rgb, K, depth)
        results, keep, labels, TCO = check_previous_poses(previous, self.mesh_db)
        if not keep:
            return results
        K_t = torch.as_tensor(K, dtype=torch.float32)
        boxes = self.project_boxes(labels, TCO, K_t)
        crops = [self._crop(b.tolist(), K) for b in boxes]
        refined, moved = self._refine(labels, TCO, crops, depth, K, n_rounds, max(2 * self.settings.score_tau, 0.02),
                                      self.settings.track_icp_iterations)
        t_refine = time.perf_counter() - t0
        t = time.perf_counter()
        obs = observation(depth, rgb, K)
        if n_rounds > 0:   # the ICP's own surface samples, moved to the refined poses: no render
            checked = self._verify_moved(labels, refined, crops, moved, obs)
        else:
            checked = self._verify(labels, refined, crops, obs, None)
        t_scoring = time.perf_counter() - t
        new_boxes = self.project_boxes(labels, refined.float(), K_t)
        total = time.perf_counter() - t0
        for j, i in enumerate(keep):
            r = results[i]
            r.TCO = normalize_T(refined[j].double()).numpy()
            r.score = r.coarse_score = float(checked.score[j])
            r.verification = checked.terms(j)
            r.box = tuple(float(v) for v in new_boxes[j])
            r.timings = {"refiner": t_refine, "scoring": t_scoring, "total": total}
        return results

    def project_boxes(self, labels: Sequence[str], TCO: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """[B, 4] boxes of the projected mesh points at poses TCO [B, 4, 4] with K [3, 3]."""
        points = self.mesh_db.sample_points(list(labels), N_POINTS)
        return boxes_from_uv(project_points(points, K[None].expand(len(labels), 3, 3), TCO.float()))


def _valid(depth: np.ndarray) -> np.ndarray:
    """float32 copy of depth values with every invalid one (0, NaN, inf, negative) set to 0."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))


def _clip_box(box: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """[4] box clipped to an (H, W) image: the part of a detection box that the visible silhouette can cover."""
    H, W = hw
    return torch.stack((box[0].clamp(0, W), box[1].clamp(0, H), box[2].clamp(0, W), box[3].clamp(0, H)))
