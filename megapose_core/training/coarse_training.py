"""The MegaPose coarse recipe: 1 positive vs. many cube-camera negatives, binary cross-entropy.

``megapose-train coarse --data DIR... --run-dir RUN --max-minutes M`` (``add_arguments`` / ``run``);
under ``torchrun`` the same command trains with DistributedDataParallel.

Official recipe (M ``scripts/run_megapose_training.py:make_coarse_cfg``, ``training/megapose_forward_loss.py``
``hypotheses_init_method="coarse_classif_multiview_paper"``; paper appendix "Pose hypotheses in the
coarse model"):

* per sample, the GT is perturbed as for the refiner (T'), 104 candidates are made around it (26
  cube cameras × 4 in-plane rotations, candidate 0 = T'), 6 hypotheses are drawn, candidate 0 forced
  into slot 0 with probability 0.7 when the draw missed it (:mod:`.perturbation`);
* network: 1 rendered view (the hypothesis) with normals, 9 channels (``multiview_type="1view_TCO"``,
  ``remove_TCO_rendering=True``, ``predict_rendered_views_logits=True``), input built by
  :func:`~megapose_core.inference.network_inputs.build_network_inputs` as at inference;
* loss: BCE with logits (temperature 1), label 1 for candidate 0, averaged over the 6 hypotheses and
  the batch; one iteration; random ambient light on the render as for the refiner.

Simplifications / differences, documented:

* hypotheses are expressed at the object's position (``--placement object``, see
  :mod:`.perturbation`): the public code uses T_VO as the pose in the input camera, which moves each
  hypothesis onto the optical axis (``--placement principal_point`` reproduces it);
* the training render of a hypothesis uses the 2000-point crop intrinsics of the observation crop,
  as inference does (the official training path renders it with the 200-point multiview K);
* with 6 hypotheses, ≈ 0.7 + 0.3 · 6/104 ≈ 72 % of the samples hold one positive, i.e. ≈ 12 % of the
  hypotheses (the paper quotes ≈ 30 % of the images of a mini-batch).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Dict, Optional, Sequence

import torch

from ..inference.network_inputs import InputLayout, build_network_inputs
from ..inference.stages import layout_of
from ..models import RENDER_SIZE, config_from_dict, create_pose_model
from .bop_samples import BopTrainingData, TrainingBatch, batch_iterator
from .distributed import (train_and_report, DistContext, LoopOptions, StepContext, TrainingResult, add_common_arguments,
                          init_distributed, loop_options_from_args, process_renderer,
                          train_loop)
from .losses import coarse_loss
from .perturbation import (DEFAULT_EULER_DEG_STD, DEFAULT_TRANS_STD, N_COARSE_HYPOTHESES, P_FORCE_POSITIVE,
                           PLACEMENTS, perturb_poses, sample_coarse_hypotheses)
from .refiner_training import _make_data, random_ambient

DEFAULT_BACKBONE = "resnet18"   # official WideResNet18 (loadable by the official code); 11.2 M params


class CoarseRecipe:
    """What a coarse run learns from (everything but the loop)."""

    def __init__(self, backbone: str = DEFAULT_BACKBONE, n_hypotheses: int = N_COARSE_HYPOTHESES,
                 p_force_positive: float = P_FORCE_POSITIVE, placement: str = "object",
                 euler_deg_std: Sequence[float] = DEFAULT_EULER_DEG_STD, trans_std: Sequence[float] = DEFAULT_TRANS_STD,
                 random_ambient_light: bool = True, temperature: float = 1.0,
                 render_size: Sequence[int] = RENDER_SIZE):
        if placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
        self.backbone, self.n_hypotheses, self.p_force_positive = backbone, n_hypotheses, p_force_positive
        self.placement, self.euler_deg_std, self.trans_std = placement, tuple(euler_deg_std), tuple(trans_std)
        self.random_ambient_light, self.temperature = random_ambient_light, temperature
        self.render_size = tuple(int(v) for v in render_size)


def coarse_config_dict(recipe: CoarseRecipe, opts: LoopOptions, data_paths: Sequence[str], world_size: int = 1
                       ) -> Dict[str, Any]:
    """config.yaml of a coarse run (official keys of ``make_coarse_cfg`` + this package's)."""
    return {
        "backbone_str": recipe.backbone, "n_rendered_views": 1, "multiview_type": "1view_TCO",
        "remove_TCO_rendering": True, "predict_rendered_views_logits": True, "predict_pose_update": False,
        "render_normals": True, "input_depth": False, "render_depth": False,
        "depth_normalization_type": "tCR_scale_clamp_center", "depth_augmentation": False,
        "views_inplane_rotations": True, "hypotheses_init_method": "coarse_classif_multiview_paper",
        "coarse_hypotheses_placement": recipe.placement, "n_hypotheses": recipe.n_hypotheses,
        "p_force_positive": recipe.p_force_positive, "n_iterations": 1,
        "init_euler_deg_std": [float(v) for v in recipe.euler_deg_std],
        "init_trans_std": [float(v) for v in recipe.trans_std],
        "random_ambient_light": recipe.random_ambient_light,
        "renderings_logits_temperature": recipe.temperature, "loss_alpha_renderings_confidence": 1.0,
        "loss_alpha_pose": 1.0,
        "optimizer": "adam", "lr": opts.lr, "weight_decay": opts.weight_decay, "clip_grad_norm": opts.clip_grad_norm,
        "batch_size": opts.batch_size, "global_batch_size": opts.batch_size * world_size,
        "epoch_size": opts.epoch_size, "max_minutes": opts.max_minutes, "max_steps": opts.max_steps,
        "warmup_fraction": opts.warmup_fraction, "decay_fraction": opts.decay_fraction, "amp": opts.amp,
        "train_datasets": [{"ds_name": str(p)} for p in data_paths], "renderer": "megapose_core",
        "hardware": {"n_gpus": world_size}, "render_size": list(recipe.render_size),
    }


class CoarseStep:
    """One optimisation step of the coarse model on a :class:`TrainingBatch`."""

    def __init__(self, recipe: CoarseRecipe, mesh_db, renderer, layout: InputLayout):
        self.recipe, self.mesh_db, self.renderer, self.layout = recipe, mesh_db, renderer, layout

    def __call__(self, sctx: StepContext, batch: TrainingBatch) -> Dict[str, float]:
        r, rng = self.recipe, sctx.rng
        B, n = len(batch), r.n_hypotheses
        TCO_noise = perturb_poses(batch.TCO.float(), rng, r.euler_deg_std, r.trans_std)
        hyps, labels, _ = sample_coarse_hypotheses(TCO_noise, rng, n, r.p_force_positive, r.placement)
        image_ids = torch.arange(B).repeat_interleave(n)
        with torch.no_grad():
            inputs = build_network_inputs(batch.images[:, :3], batch.K[image_ids], hyps.reshape(B * n, 4, 4),
                                          [batch.labels[i] for i in image_ids.tolist()], self.mesh_db,
                                          self.renderer, self.layout, image_ids=image_ids)
            x = random_ambient(inputs.x, self.layout, rng) if r.random_ambient_light else inputs.x
        with sctx.autocast():
            logits = sctx.model(sctx.to_input(x))
        logits = logits.float().cpu()[:, 0].reshape(B, n)
        loss = coarse_loss(logits, labels, r.temperature)
        sctx.backward(loss.mean())
        with torch.no_grad():
            pos = labels > 0.5
            pred = logits > 0
            out = {"loss": float(loss.mean()), "loss_renderings_confidence": float(loss.mean()),
                   "accuracy": float((pred == pos).float().mean()),
                   "positive_fraction": float(pos.float().mean())}
            if pos.any():
                out["logit_positive"] = float(logits[pos].mean())
                out["recall_positive"] = float(pred[pos].float().mean())
            if (~pos).any():
                out["logit_negative"] = float(logits[~pos].mean())
            has_pos = pos.any(1)
            if has_pos.any():   # is the positive the top-scored hypothesis of its sample?
                top = logits[has_pos].argmax(1) == pos[has_pos].float().argmax(1)
                out["top1_positive"] = float(top.float().mean())
        return out


def train_coarse(data: BopTrainingData, recipe: CoarseRecipe, opts: LoopOptions, ctx: Optional[DistContext] = None,
                 renderer=None, workers: int = 0, data_paths: Sequence[str] = ()) -> TrainingResult:
    """Train (or resume) a coarse run; see the module doc."""
    ctx = ctx or DistContext()
    mesh_db = data.mesh_database()
    config = coarse_config_dict(recipe, opts, data_paths or [str(p) for p in data.models_dirs], ctx.world_size)
    config["object_region"] = list(data.object_region) if data.object_region else None   # how samples were cut
    torch.manual_seed(opts.seed)
    model = create_pose_model(config_from_dict(config))
    layout = layout_of(model)
    batches = lambda restart: batch_iterator(data, opts.batch_size, seed=opts.seed + 1, rank=ctx.rank,
                                             restart=restart, workers=workers)
    renderer = renderer if renderer is not None else process_renderer(mesh_db)
    renderer.add_meshes(mesh_db)
    step = CoarseStep(recipe, mesh_db, renderer, layout)
    return train_loop(model.to(ctx.device), config, opts, ctx, batches, step, log_prefix="[coarse] ")


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """``megapose-train coarse`` arguments."""
    add_common_arguments(p, batch_size=4, backbone=DEFAULT_BACKBONE, epoch_size=512)
    g = p.add_argument_group("coarse")
    g.add_argument("--n-hypotheses", type=int, default=N_COARSE_HYPOTHESES,
                   help="hypotheses per image (official 6: the network sees batch x 6 crops)")
    g.add_argument("--p-force-positive", type=float, default=P_FORCE_POSITIVE,
                   help="probability to put the positive in a draw that missed it (official 0.7)")
    g.add_argument("--placement", choices=PLACEMENTS, default="object",
                   help="where hypotheses sit: on the object (default) or on the optical axis (public code)")
    g.add_argument("--euler-deg-std", type=float, nargs=3, default=list(DEFAULT_EULER_DEG_STD))
    g.add_argument("--trans-std", type=float, nargs=3, default=list(DEFAULT_TRANS_STD), help="metres")
    g.add_argument("--no-random-ambient", action="store_true")


def run(args: argparse.Namespace) -> int:
    """``megapose-train coarse``: train, print a JSON summary line (rank 0); 0 on success, 2 on bad input."""
    try:
        opts = loop_options_from_args(args)
        recipe = CoarseRecipe(backbone=args.backbone, n_hypotheses=args.n_hypotheses,
                              p_force_positive=args.p_force_positive, placement=args.placement,
                              euler_deg_std=args.euler_deg_std, trans_std=args.trans_std,
                              random_ambient_light=not args.no_random_ambient,
                              render_size=args.render_size)
        if args.placement == "principal_point" and not args.no_object_region:
            raise ValueError("--placement principal_point moves the hypotheses away from the object: "
                             "give --no-object-region (samples must then be whole images)")
        ctx = init_distributed(opts.device, opts.threads)
        data = _make_data(args, depth=False)
    except ValueError as exc:
        print(f"megapose-train coarse: error: {exc}", file=sys.stderr)
        return 2
    return train_and_report(train_coarse, data, recipe, opts, ctx, args)
