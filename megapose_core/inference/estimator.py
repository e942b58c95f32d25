"""``NetworkPoseEstimator``: MegaPose inference with the networks for one image — coarse → top-K → refine →
rescore → optional ICP — and the tracking step (refine from the previous pose + the coarse score as a
confidence). It implements :class:`~megapose_core.estimation.interface.PoseEstimator` (inputs, results and
errors as described there).
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from ..estimation.interface import PoseEstimator
from ..estimation.results import Detection, PoseEstimate, check_previous_poses
from ..geometry.camera import check_K
from ..geometry.depth import valid_depth
from ..hypotheses import DEFAULT_SO3_GRID_SIZE
from ..meshes import MeshDatabase
from .icp import refine_poses_icp
from .stages import (Observation, coarse_hypotheses, layout_of, refine_and_score_input, refine_poses, score_poses,
                     shares_view0_input)


@dataclasses.dataclass
class InferenceSettings:
    """Pipeline knobs (defaults: the official ``megapose-1.0-RGB`` settings).

    Attributes:
        so3_grid_size: 72, 576 or 4608 coarse rotations per detection.
        n_pose_hypotheses: top-K coarse hypotheses refined (1, or 5 for multi-hypothesis).
        n_refiner_iterations: refiner iterations of a full estimate.
        run_icp: ICP on depth after scoring (needs depth).
        coarse_chunk / refiner_chunk: hypotheses per network batch (memory bound).
        progress: show tqdm progress bars (stderr) on the coarse and refiner stages.
        track_rescore: tracking scores the refined pose with its own render (the official order of
            ``forward_scoring_model``) instead of the pose fed to the last refiner iteration, whose
            rendering the refiner input already holds (one render and one crop fewer per object).
    """

    so3_grid_size: int = DEFAULT_SO3_GRID_SIZE
    n_pose_hypotheses: int = 1
    n_refiner_iterations: int = 5
    run_icp: bool = False
    coarse_chunk: int = 32
    refiner_chunk: int = 8
    progress: bool = False
    track_rescore: bool = False


class NetworkPoseEstimator(PoseEstimator):
    """MegaPose for a set of meshes, a coarse and a refiner network.

    Args:
        mesh_db: the objects (labels = detection class ids).
        coarse_model: coarse network (9 input channels for the released one).
        refiner_model: refiner network (27 RGB / 32 RGB-D channels).
        settings: :class:`InferenceSettings`.
        device: torch device of the networks ("cpu" or "cuda").
        renderer: a :class:`megapose_core.rendering.Renderer` over ``mesh_db`` (created if None).
        model_name: a name for logs and diagnostics.
    """

    def __init__(self, mesh_db: MeshDatabase, coarse_model, refiner_model, settings: InferenceSettings | None = None,
                 device: str | torch.device = "cpu", renderer=None, model_name: str = "custom"):
        if coarse_model.kind not in ("coarse", "coarse+refiner") or coarse_model.config.n_rendered_views != 1:
            raise ValueError(f"coarse_model must be a 1-view coarse network, got a {coarse_model.kind} network")
        if refiner_model.kind not in ("refiner", "coarse+refiner"):
            raise ValueError(f"refiner_model must be a refiner network, got a {refiner_model.kind} network")
        super().__init__(mesh_db, model_name, renderer)
        self.device = torch.device(device)
        self.coarse_model = coarse_model.to(self.device).eval()
        self.refiner_model = refiner_model.to(self.device).eval()
        layout_of(self.coarse_model)
        self.refiner_layout = layout_of(self.refiner_model)
        self.scorer_reads_refiner_input = shares_view0_input(layout_of(self.coarse_model), self.refiner_layout)
        self.settings = settings or InferenceSettings()
        self.renderer   # every network input holds renders: the renderer is made now, not at the first frame

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def create(cls, meshes_dir: str | Path, mesh_units: str = "mm", model: str = "default",
               models_dir: str | Path | None = None, device: str = "cpu", use_depth: bool = False,
               labels: Sequence[str] | None = None, dtype: str = "auto", num_threads: int | None = None,
               compile: bool = False, coarse_run_dir: str | Path | None = None,
               refiner_run_dir: str | Path | None = None, **settings) -> "NetworkPoseEstimator":
        """Estimator from a meshes folder and a network model (what
        :func:`megapose_core.estimators.create_estimator` calls for every model but ``geometric``).

        Args:
            meshes_dir: folder of meshes (``<label>.ply`` or ``<label>/<mesh>``).
            model: "default" (the embedded model), "random" (smoke mode: random weights, ResNet-34 as the
                official networks), "random:<backbone_str>[@<H>x<W>]" (random weights of another backbone and
                crop size, e.g. ``random:resnet18_width=0.25@120x160``, the embedded model's, to time it), or an
                official name (``megapose-1.0-RGB``, ``-RGBD``, ``-RGB-multi-hypothesis``,
                ``-RGB-multi-hypothesis-icp``) resolved in ``models_dir``.
            use_depth: depth images will be given: ICP on depth when the model asks for it (named ``-icp``).
            dtype: "fp32", "bf16" (autocast) or "auto" (bf16 on CPUs with native bf16, fp32 elsewhere).
            num_threads: torch intra-op threads (default: all cores).
            coarse_run_dir, refiner_run_dir: training run folders (official format, e.g. written by
                ``megapose-train``); when both are given they are used instead of ``model``.
            compile: wrap the backbones in ``torch.compile`` (faster steady state; the first calls of
                each batch size compile, which takes a minute on CPU).
            settings: overrides of :class:`InferenceSettings` fields (others are ignored).
        """
        from ..models import load_named_model, random_pose_model
        from ..runtime import configure_runtime, resolve_dtype
        configure_runtime(num_threads)
        mesh_db = MeshDatabase.from_folder(meshes_dir, units=mesh_units, labels=labels)
        base = InferenceSettings()
        if coarse_run_dir or refiner_run_dir:
            if not (coarse_run_dir and refiner_run_dir):
                raise ValueError("give both coarse_run_dir and refiner_run_dir")
            from ..models import load_pose_model
            coarse, refiner = load_pose_model(coarse_run_dir, device=device), load_pose_model(refiner_run_dir, device=device)
            model = f"{Path(coarse_run_dir).name}+{Path(refiner_run_dir).name}"
        elif model == "random" or model.startswith("random:"):
            backbone, render_size = parse_random_model(model)
            coarse = random_pose_model("coarse", seed=0, backbone_str=backbone, render_size=render_size)
            refiner = random_pose_model("refiner", seed=1, backbone_str=backbone, render_size=render_size)
        elif model == "default":
            from ..models.embedded import load_default_model
            coarse, refiner = load_default_model(device=device)
        else:
            loaded = load_named_model(model, models_dir, device=device)
            coarse, refiner = loaded.coarse, loaded.refiner
            spec = loaded.spec
            base = InferenceSettings(n_pose_hypotheses=spec.n_pose_hypotheses,
                                     n_refiner_iterations=spec.n_refiner_iterations,
                                     run_icp=bool(spec.run_depth_refiner and use_depth))
        fields = {f.name for f in dataclasses.fields(InferenceSettings)}
        merged = dataclasses.replace(base, **{k: v for k, v in settings.items() if k in fields and v is not None})
        autocast = resolve_dtype(dtype, device)
        for net in (coarse, refiner):
            # On CPU the weights are cast once (no per-layer casts) and the forward is a frozen trace;
            # CUDA keeps autocast.
            on_cpu = torch.device(device).type == "cpu"
            net.configure_inference(autocast_dtype=autocast, channels_last=True,
                                    cast_weights=autocast is not None and on_cpu, freeze=on_cpu and not compile)
            if compile:
                net.backbone = torch.compile(net.backbone, dynamic=False)
        estimator = cls(mesh_db, coarse, refiner, merged, device=device, model_name=model)
        estimator.autocast_dtype = autocast
        return estimator

    # -- facts -------------------------------------------------------------------------------------
    @property
    def requires_depth(self) -> bool:
        return self.refiner_layout.input_depth

    def describe(self) -> dict:
        dtype = getattr(self, "autocast_dtype", None)
        return {"model": self.model_name, "backbone": self.refiner_model.backbone_str,
                "dtype": "bf16" if dtype is torch.bfloat16 else "fp32"}

    # -- inputs ------------------------------------------------------------------------------------
    def _observation(self, rgb: np.ndarray, K: np.ndarray, depth: np.ndarray | None) -> Observation:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be an [H, W, 3] uint8 image, got {rgb.shape} {rgb.dtype}")
        K_t = torch.as_tensor(np.asarray(K, dtype=np.float32)).reshape(1, 3, 3)
        check_K(K_t)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255)
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != rgb.shape[:2]:
                raise ValueError(f"depth must be [H, W] = {rgb.shape[:2]} like the image, got {depth.shape}")
            depth = valid_depth(depth)    # missing or invalid values are 0, the official "no measurement"
            image = torch.cat((image, torch.from_numpy(depth)[None]), 0)
        elif self.requires_depth:
            raise ValueError(f"model {self.model_name!r} needs a depth image (RGB-D refiner)")
        return Observation(images=image[None], K=K_t)

    # -- the two entry points -----------------------------------------------------------------------
    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: Iterable[Detection | tuple],
                 depth: np.ndarray | None = None, n_refiner_iterations: int | None = None,
                 n_pose_hypotheses: int | None = None) -> list[PoseEstimate]:
        """Full MegaPose estimate of every detection of one image.

        Args:
            rgb: [H, W, 3] uint8. K: [3, 3]. detections: :class:`Detection` or (label, box[, score]) tuples.
            depth: [H, W] metres (0 / NaN = missing), needed by RGB-D models and ICP.

        Returns:
            one :class:`PoseEstimate` per detection, in order.

        Raises:
            ValueError: a bad image, K or depth (these concern every detection).
        """
        s = self.settings
        n_iter = s.n_refiner_iterations if n_refiner_iterations is None else int(n_refiner_iterations)
        top_k = s.n_pose_hypotheses if n_pose_hypotheses is None else int(n_pose_hypotheses)
        t0 = time.perf_counter()
        obs = self._observation(rgb, K, depth)
        dets, results, keep = self.accepted_detections(detections, obs.hw)
        if not keep:
            return results
        labels = [dets[i].label for i in keep]
        boxes = torch.tensor([dets[i].box for i in keep], dtype=torch.float32)
        image_ids = torch.zeros(len(keep), dtype=torch.long)
        timings = {}

        # Coarse: every grid rotation of every detection, scored by the coarse network.
        t = time.perf_counter()
        grid = self.so3_grid(s.so3_grid_size)
        M = grid.shape[0]
        TCO_init = coarse_hypotheses(obs, image_ids, boxes, labels, grid, self.mesh_db)      # [D, M, 4, 4]
        flat_labels = [l for l in labels for _ in range(M)]
        flat_ids = image_ids.repeat_interleave(M)
        with self._progress(len(flat_labels), "coarse hypotheses") as bar:
            coarse_logits = score_poses(self.coarse_model, obs, flat_ids, TCO_init.reshape(-1, 4, 4), flat_labels,
                                        self.mesh_db, self.renderer, s.coarse_chunk, bar).reshape(len(keep), M)
        k = max(1, min(top_k, M))
        # Stable descending sort: among equal logits the lower grid index wins (deterministic).
        top_idx = torch.sort(coarse_logits, dim=1, descending=True, stable=True).indices[:, :k]   # [D, k]
        top_logits = torch.gather(coarse_logits, 1, top_idx)
        TCO_top = torch.gather(TCO_init, 1, top_idx[..., None, None].expand(-1, -1, 4, 4)).reshape(-1, 4, 4)
        timings["coarse"] = time.perf_counter() - t

        # Refine every kept hypothesis, rescore with the coarse network, keep the best per detection.
        t = time.perf_counter()
        hyp_labels = [l for l in labels for _ in range(k)]
        hyp_ids = image_ids.repeat_interleave(k)
        with self._progress(n_iter, "refiner iterations") as bar:
            refined = refine_poses(self.refiner_model, obs, hyp_ids, TCO_top, hyp_labels, self.mesh_db,
                                   self.renderer, n_iter, s.refiner_chunk, bar)[-1]
        timings["refiner"] = time.perf_counter() - t
        t = time.perf_counter()
        pose_logits = score_poses(self.coarse_model, obs, hyp_ids, refined, hyp_labels, self.mesh_db,
                                  self.renderer, s.coarse_chunk).reshape(len(keep), k)
        best = torch.sort(pose_logits, dim=1, descending=True, stable=True).indices[:, 0]
        rows = torch.arange(len(keep)) * k + best
        final = refined[rows]
        timings["scoring"] = time.perf_counter() - t

        icp_notes = [None] * len(keep)
        if s.run_icp:
            if not obs.has_depth:
                raise ValueError("ICP needs a depth image")
            t = time.perf_counter()
            outcomes = refine_poses_icp(final, labels, obs.images[0, 3].numpy(), obs.K[0].numpy(), self.renderer)
            for j, o in enumerate(outcomes):
                if o.accepted:
                    final[j] = torch.from_numpy(o.TCO).float()
                icp_notes[j] = "accepted" if o.accepted else f"rejected: {o.reason}"
            timings["icp"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0

        for j, i in enumerate(keep):
            r = results[i]
            r.TCO = final[j].double().numpy()
            r.coarse_score = _sigmoid(float(top_logits[j, best[j]]))
            r.score = _sigmoid(float(pose_logits[j, best[j]]))
            r.timings = dict(timings)
            r.icp = icp_notes[j]
        return results

    def track(self, rgb: np.ndarray, K: np.ndarray, previous: Iterable[tuple[str, np.ndarray]],
              depth: np.ndarray | None = None, n_refiner_iterations: int = 1,
              rescore: bool | None = None) -> list[PoseEstimate]:
        """Tracking step: refine each object from its previous pose and score it with the coarse network.

        The score (sigmoid of a coarse logit) is the confidence a caller thresholds to detect a lost track.
        By default it is the score of the pose fed to the last refiner iteration — with one iteration, the
        previous pose on this image — read from the refiner's own input (its view 0 is the coarse input),
        so it costs one coarse forward and no render. ``rescore=True`` (or ``settings.track_rescore``)
        scores the refined pose with a render of its own instead (the official order; one render more).

        Args:
            previous: (label, TCO [4, 4]) of each tracked object.
            n_refiner_iterations: refiner iterations (0: only score the previous pose).
            rescore: see above; None = ``settings.track_rescore``.

        Returns:
            one :class:`PoseEstimate` per object; ``box`` is the box of the projected refined pose;
            ``timings`` has "refiner", "scoring" (0 when the score came with the refiner input) and "total".
        """
        t0 = time.perf_counter()
        n_iter = int(n_refiner_iterations)
        if n_iter < 0:
            raise ValueError(f"n_refiner_iterations must be >= 0, got {n_refiner_iterations}")
        rescore = self.settings.track_rescore if rescore is None else bool(rescore)
        obs = self._observation(rgb, K, depth)
        results, keep, labels, TCO = check_previous_poses(previous, self.mesh_db)
        if not keep:
            return results
        ids = torch.zeros(len(keep), dtype=torch.long)
        t = time.perf_counter()
        if rescore or n_iter == 0 or not self.scorer_reads_refiner_input:
            refined = refine_poses(self.refiner_model, obs, ids, TCO, labels, self.mesh_db, self.renderer,
                                   n_iter, self.settings.refiner_chunk)[-1]
            t_ref = time.perf_counter() - t
            t = time.perf_counter()
            logits = score_poses(self.coarse_model, obs, ids, refined, labels, self.mesh_db, self.renderer,
                                 self.settings.coarse_chunk)
            t_score = time.perf_counter() - t
        else:
            history, logits = refine_and_score_input(self.refiner_model, self.coarse_model, obs, ids, TCO, labels,
                                                     self.mesh_db, self.renderer, n_iter,
                                                     self.settings.refiner_chunk)
            refined = history[-1]
            t_ref, t_score = time.perf_counter() - t, 0.0
        boxes = self.project_boxes(labels, refined.double().numpy(), obs.K[0].double().numpy())
        total = time.perf_counter() - t0
        for j, i in enumerate(keep):
            r = results[i]
            r.TCO = refined[j].double().numpy()
            r.score = r.coarse_score = _sigmoid(float(logits[j]))
            r.box = tuple(float(v) for v in boxes[j])
            r.timings = {"refiner": t_ref, "scoring": t_score, "total": total}
        return results

    # -- helpers ------------------------------------------------------------------------------------
    def _progress(self, total: int, desc: str):
        import contextlib
        if not self.settings.progress:
            return contextlib.nullcontext(None)
        from tqdm import tqdm
        return tqdm(total=total, desc=desc, unit="hyp" if "hypotheses" in desc else "it", leave=False)


def _sigmoid(x: float) -> float:
    if x == float("-inf"):
        return 0.0
    return 1.0 / (1.0 + math.exp(-x)) if x > -50 else 0.0


def parse_random_model(name: str) -> tuple[str, tuple[int, int] | None]:
    """(backbone_str, render_size or None) of a ``"random[:<backbone_str>[@<H>x<W>]]"`` model name.

    Raises:
        ValueError: a malformed ``@HxW`` suffix.
    """
    spec = name.split(":", 1)[1] if ":" in name else "vanilla_resnet34"
    if "@" not in spec:
        return spec, None
    backbone, size = spec.rsplit("@", 1)
    try:
        h, w = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ValueError(f"model {name!r}: the crop size after '@' must be <H>x<W>, e.g. 120x160") from None
    return backbone or "vanilla_resnet34", (h, w)
