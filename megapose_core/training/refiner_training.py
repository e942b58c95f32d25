"""The MegaPose refiner recipe: perturbed GT → n render-and-compare iterations → disentangled loss.

``megapose-train refiner --data DIR... --run-dir RUN --max-minutes M`` (``add_arguments`` / ``run``);
under ``torchrun --nproc_per_node N`` the same command trains with DistributedDataParallel.

Official recipe (M ``scripts/run_megapose_training.py:make_refiner_cfg``, ``training_config.py``,
``training/megapose_forward_loss.py``, ``training/train_megapose.py``) and what is kept here:

* initial poses: the GT perturbed by ``add_noise`` (σ 15° per Euler angle, σ_t (0.01, 0.01, 0.05) m;
  :mod:`.perturbation`), one hypothesis per sample;
* input: ``TCO+front_3views``, 4 rendered views with normals — 27 channels (RGB-D: + observed and
  rendered depth, ``tCR_scale_clamp_center``, depth augmentation — 32 channels), built by
  :func:`megapose_core.inference.network_inputs.build_network_inputs`, the same code as inference;
  renders lit by a random ambient intensity U(0.7, 1) per view (official ``random_ambient_light``,
  applied here as a factor on the rendered RGB, normals untouched);
* ``n_iterations = 3`` iterations per sample, the pose detached between them (the renderer is not
  differentiable anyway); the loss of each iteration is the disentangled point-matching loss
  (:func:`.losses.refiner_loss`, 2000 surface points, symmetries when the data has them), averaged
  over iterations and samples; official iterations ramp ``min(epoch // 100 + 1, 3)`` over 700 epochs,
  i.e. 1 iteration for the first 1/7 of the run and 2 for the next 1/7 (``--add-iteration-fraction``);
* Adam, lr 3e-4, warm-up, ÷10 late, grad-norm clip 1000 (:mod:`.distributed`); batch 16 per GPU.

This package's choices (documented, switchable): the pose head starts as the identity update
(``--pose-head-init identity``: weights ×0.01, bias = 6D identity, vx = vy = 0, vz = 1; official:
PyTorch's default init), which matters for short runs; an update that leaves the image (non-finite
or t_z < 5 cm) restarts the next iteration from the previous pose, like inference.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..geometry.transforms import apply_refiner_output
from ..inference.network_inputs import InputLayout, build_network_inputs
from ..inference.stages import layout_of
from ..models import RENDER_SIZE, config_from_dict, create_pose_model
from .augmentation import AugmentationConfig
from .bop_samples import BopTrainingData, SurfacePoints, TrainingBatch, batch_iterator, possible_gt
from .distributed import (train_and_report, DistContext, LoopOptions, StepContext, TrainingResult, add_common_arguments,
                          init_distributed, loop_options_from_args, process_renderer,
                          train_loop)
from .losses import pose_errors, refiner_loss
from .perturbation import DEFAULT_EULER_DEG_STD, DEFAULT_TRANS_STD, perturb_poses

DEFAULT_BACKBONE = "resnet18"   # official WideResNet18 (loadable by the official code); 11.2 M params
OFFICIAL_ADD_ITERATION_FRACTION = 100 / 700
MIN_DEPTH_M = 0.05


@dataclasses.dataclass
class RefinerRecipe:
    """What a refiner run learns from (everything but the loop)."""

    backbone: str = DEFAULT_BACKBONE
    depth: bool = False
    n_iterations: int = 3
    add_iteration_fraction: float = OFFICIAL_ADD_ITERATION_FRACTION
    euler_deg_std: Sequence[float] = DEFAULT_EULER_DEG_STD
    trans_std: Sequence[float] = DEFAULT_TRANS_STD
    n_points_loss: int = 2000
    random_ambient_light: bool = True
    pose_head_init: str = "identity"
    vxvy_scale: float = 1.0
    render_size: Tuple[int, int] = RENDER_SIZE

    def n_iterations_at(self, progress: float) -> int:
        """Official ramp ``min(epoch // interval + 1, n_iterations)`` in run fractions."""
        if self.add_iteration_fraction <= 0:
            return self.n_iterations
        return int(min(progress // self.add_iteration_fraction + 1, self.n_iterations))


def refiner_config_dict(recipe: RefinerRecipe, opts: LoopOptions, data_paths: Sequence[str], world_size: int = 1,
                        run_id: Optional[str] = None) -> Dict[str, Any]:
    """config.yaml of a refiner run: official TrainingConfig keys (+ a few of this package's)."""
    d = {
        "run_id": run_id, "backbone_str": recipe.backbone,
        "n_rendered_views": 4, "multiview_type": "TCO+front_3views", "remove_TCO_rendering": False,
        "predict_pose_update": True, "predict_rendered_views_logits": False, "render_normals": True,
        "input_depth": recipe.depth, "render_depth": recipe.depth,
        "depth_normalization_type": "tCR_scale_clamp_center", "depth_augmentation": recipe.depth,
        "depth_augmentation_level": 2, "views_inplane_rotations": False,
        "hypotheses_init_method": "refiner_gt+noise", "n_hypotheses": 1,
        "init_euler_deg_std": [float(v) for v in recipe.euler_deg_std],
        "init_trans_std": [float(v) for v in recipe.trans_std],
        "n_iterations": recipe.n_iterations, "add_iteration_fraction": recipe.add_iteration_fraction,
        "random_ambient_light": recipe.random_ambient_light, "n_points_loss": recipe.n_points_loss,
        "loss_alpha_pose": 1.0, "loss_alpha_renderings_confidence": 0.0, "renderings_logits_temperature": 1.0,
        "optimizer": "adam", "lr": opts.lr, "weight_decay": opts.weight_decay, "clip_grad_norm": opts.clip_grad_norm,
        "batch_size": opts.batch_size, "global_batch_size": opts.batch_size * world_size,
        "epoch_size": opts.epoch_size, "max_minutes": opts.max_minutes, "max_steps": opts.max_steps,
        "warmup_fraction": opts.warmup_fraction, "decay_fraction": opts.decay_fraction,
        "amp": opts.amp, "pose_head_init": recipe.pose_head_init, "train_vxvy_output_scale": recipe.vxvy_scale,
        "train_datasets": [{"ds_name": str(p)} for p in data_paths], "renderer": "megapose_core",
        "hardware": {"n_gpus": world_size}, "render_size": [int(v) for v in recipe.render_size],
    }
    if run_id is None:
        d.pop("run_id")
    return d


def init_pose_head_identity(model: torch.nn.Module) -> None:
    """Refiner head → near-identity update (6D (1,0,0,0,1,0), vx = vy = 0, vz = 1)."""
    with torch.no_grad():
        model.pose_fc.weight.mul_(0.01)
        model.pose_fc.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1]))


def random_ambient(x: torch.Tensor, layout: InputLayout, rng: np.random.Generator, low: float = 0.7,
                   high: float = 1.0) -> torch.Tensor:
    """Scale each view's rendered RGB by U(low, high) (official random ambient light intensity)."""
    B = x.shape[0]
    factors = torch.from_numpy(rng.uniform(low, high, size=(B, layout.n_views)).astype(np.float32))
    start = 3 + layout.input_depth
    for v in range(layout.n_views):
        c = start + v * layout.channels_per_view
        x[:, c:c + 3] *= factors[:, v, None, None, None]
    return x


class RefinerStep:
    """One optimisation step of the refiner on a :class:`TrainingBatch` (forward + backward)."""

    def __init__(self, recipe: RefinerRecipe, data: BopTrainingData, mesh_db, renderer, layout: InputLayout):
        self.recipe, self.data, self.mesh_db, self.renderer, self.layout = recipe, data, mesh_db, renderer, layout
        self.points = SurfacePoints(mesh_db)

    def __call__(self, sctx: StepContext, batch: TrainingBatch) -> Dict[str, float]:
        recipe, layout = self.recipe, self.layout
        rng = sctx.rng
        n_iter = recipe.n_iterations_at(sctx.progress)
        images = batch.images if layout.input_depth else batch.images[:, :3]
        TCO_gt = batch.TCO.float()
        TCO_possible = possible_gt(TCO_gt, [self.data.symmetries(l) for l in batch.labels])
        points = self.points.sample(batch.labels, recipe.n_points_loss, rng)
        TCO = perturb_poses(TCO_gt, rng, recipe.euler_deg_std, recipe.trans_std)
        out: Dict[str, float] = {"n_iterations": float(n_iter)}
        total = 0.0
        for it in range(n_iter):
            with torch.no_grad():
                inputs = build_network_inputs(images, batch.K, TCO, batch.labels, self.mesh_db, self.renderer, layout)
                x = inputs.x
                if recipe.random_ambient_light:
                    x = random_ambient(x, layout, rng)
            with sctx.autocast():
                net_out = sctx.model(sctx.to_input(x))
            net_out = net_out.float().cpu() if sctx.device.type != "cpu" else net_out.float()
            loss, terms = refiner_loss(TCO_possible, inputs.TCO, net_out, inputs.K_crop, points, inputs.tCR)
            sctx.backward(loss.mean() / n_iter, last=it == n_iter - 1)
            mean = float(loss.detach().mean())
            total += mean / n_iter
            out[f"loss_TCO-iter={it + 1}"] = mean
            for k, v in terms.items():
                out[f"{k}-iter={it + 1}"] = float(v.detach().mean())
            with torch.no_grad():
                new = apply_refiner_output(inputs.TCO, inputs.K_crop, net_out.detach(), inputs.tCR)
                bad = ~torch.isfinite(new).all(-1).all(-1) | (new[:, 2, 3] < MIN_DEPTH_M)
                new[bad] = inputs.TCO[bad]
                TCO = new
        out["loss"] = total
        errs = pose_errors(TCO, TCO_gt)
        out.update({k: float(v.mean()) for k, v in errs.items()})
        return out


def object_region_of(render_size: Sequence[int]) -> Tuple[int, int]:
    """(H, W) of the object region a sample is cut to for a network with ``render_size`` crops: twice the
    crop size, as the region spans two crop boxes of the GT pose (the crops keep their resolution)."""
    return 2 * int(render_size[0]), 2 * int(render_size[1])


def _make_data(args, depth: bool) -> BopTrainingData:
    aug = AugmentationConfig.disabled() if args.no_augmentation else AugmentationConfig(cutout_p=args.cutout_p,
                                                                                        depth=depth)
    if args.no_augmentation and depth:
        aug = dataclasses.replace(aug, depth=False)
    region = None if args.no_object_region else object_region_of(args.render_size)
    return BopTrainingData(args.data, min_visib_fract=args.min_visib_fract, load_depth=depth, augmentation=aug,
                           resize=tuple(args.resize) if args.resize else None, object_region=region,
                           cache_mb=args.cache_mb if region else 0)


def train_refiner(data: BopTrainingData, recipe: RefinerRecipe, opts: LoopOptions, ctx: Optional[DistContext] = None,
                  renderer=None, workers: int = 0, data_paths: Sequence[str] = ()) -> TrainingResult:
    """Train (or resume) a refiner run; see the module doc. ``renderer``: reuse this process's renderer."""
    ctx = ctx or DistContext()
    mesh_db = data.mesh_database()
    config = refiner_config_dict(recipe, opts, data_paths or [str(p) for p in data.models_dirs], ctx.world_size)
    config["object_region"] = list(data.object_region) if data.object_region else None   # how samples were cut
    torch.manual_seed(opts.seed)
    model = create_pose_model(config_from_dict(config))
    if recipe.pose_head_init == "identity":
        init_pose_head_identity(model)
    elif recipe.pose_head_init != "default":
        raise ValueError(f"pose head init must be identity or default, got {recipe.pose_head_init!r}")
    if recipe.vxvy_scale != 1.0:
        scale = [1.0] * 9
        scale[6] = scale[7] = float(recipe.vxvy_scale)
        model.set_pose_output_scale(scale, keep_outputs=True)   # the initial update stays the identity
    layout = layout_of(model)
    batches = lambda restart: batch_iterator(data, opts.batch_size, seed=opts.seed, rank=ctx.rank, restart=restart,
                                             workers=workers)
    renderer = renderer if renderer is not None else process_renderer(mesh_db)
    renderer.add_meshes(mesh_db)
    step = RefinerStep(recipe, data, mesh_db, renderer, layout)
    return train_loop(model.to(ctx.device), config, opts, ctx, batches, step, log_prefix="[refiner] ")


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """``megapose-train refiner`` arguments."""
    add_common_arguments(p, batch_size=16, backbone=DEFAULT_BACKBONE, epoch_size=1024)
    g = p.add_argument_group("refiner")
    g.add_argument("--depth", action="store_true", help="RGB-D refiner (32 channels, depth augmentation)")
    g.add_argument("--n-iterations", type=int, default=3, help="training iterations per sample (official 3)")
    g.add_argument("--add-iteration-fraction", type=float, default=OFFICIAL_ADD_ITERATION_FRACTION,
                   help="one more iteration every this fraction of the run (official 100/700; 0: all from the start)")
    g.add_argument("--euler-deg-std", type=float, nargs=3, default=list(DEFAULT_EULER_DEG_STD))
    g.add_argument("--trans-std", type=float, nargs=3, default=list(DEFAULT_TRANS_STD), help="metres")
    g.add_argument("--n-points-loss", type=int, default=2000)
    g.add_argument("--no-random-ambient", action="store_true", help="renders at full ambient light")
    g.add_argument("--pose-head-init", choices=("identity", "default"), default="identity")
    g.add_argument("--vxvy-scale", type=float, default=1.0,
                   help="training-time scale of the vx, vy outputs (pixels; e.g. 20 learns the x-y shift much "
                        "sooner); folded into the saved head, so checkpoints stay official (1 = official)")


def run(args: argparse.Namespace) -> int:
    """``megapose-train refiner``: train, print a JSON summary line (rank 0); 0 on success, 2 on bad input."""
    try:
        opts = loop_options_from_args(args)
        recipe = RefinerRecipe(backbone=args.backbone, depth=args.depth, n_iterations=args.n_iterations,
                               add_iteration_fraction=args.add_iteration_fraction,
                               euler_deg_std=tuple(args.euler_deg_std), trans_std=tuple(args.trans_std),
                               n_points_loss=args.n_points_loss, random_ambient_light=not args.no_random_ambient,
                               pose_head_init=args.pose_head_init, vxvy_scale=args.vxvy_scale,
                               render_size=tuple(args.render_size))
        ctx = init_distributed(opts.device, opts.threads)
        data = _make_data(args, args.depth)
    except ValueError as exc:
        print(f"megapose-train refiner: error: {exc}", file=sys.stderr)
        return 2
    return train_and_report(train_refiner, data, recipe, opts, ctx, args)
