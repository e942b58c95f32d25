"""The MegaPose pose network: a backbone and one or two linear heads (M ``models/pose_rigid.py``).

Only the network part of the official ``PosePredictor`` lives here (no renderer, no mesh
database, which add no checkpoint keys). State-dict keys: ``backbone.*``, ``pose_fc.*`` (refiner)
and ``views_logits_head.*`` (coarse).

Features follow the official ``net_forward``: a 4-D backbone output (WideResNet) is averaged over
H×W, a 2-D one (vanilla ResNet, the output of its ``fc``) is used as is, and the heads are applied
directly, with no activation in between.

CPU speed: :meth:`PoseNetwork.configure_inference` switches on bf16 autocast and/or channels_last
(outputs stay float32). ``torch.compile(model)`` is optional and works on top; nothing here needs it.
"""
from __future__ import annotations

import copy
import dataclasses
import warnings
from typing import Dict, Optional, Sequence

import torch
from torch import nn

from .config import POSE_DIM, ConfigError, PoseModelConfig, config_for_channels
from .resnet import resnet18, resnet34
from .wide_resnet import WideResNet18, WideResNet34

__all__ = ["PoseNetwork", "create_pose_model", "make_backbone", "random_pose_model"]


def make_backbone(backbone_str: str, n_inputs: int) -> nn.Module:
    """Backbone for an official ``backbone_str`` (M ``create_model_pose``), random weights.

    - ``"vanilla_resnet34"``: torchvision ResNet-34 with ``fc`` 512→512 (the released models);
    - ``"vanilla_resnet18"``: the same with ResNet-18 stages (this package's smaller option);
    - ``"resnet34"`` / ``"resnet18"``: WideResNet34 / WideResNet18 (width 1);
    - ``"resnet34_width=W"``: WideResNet34 with width W;
    - ``"resnet18_width=W"``: WideResNet18 with width W (this package's, for the small embedded model;
      W may be a fraction, e.g. 0.25 → stages of 16, 32, 64, 128 channels).

    The returned module has ``n_features`` (size of the feature vector fed to the heads).
    """
    if backbone_str == "vanilla_resnet34":
        return resnet34(num_classes=512, n_input_channels=n_inputs)
    if backbone_str == "vanilla_resnet18":
        return resnet18(num_classes=512, n_input_channels=n_inputs)
    if backbone_str == "resnet34":
        return WideResNet34(n_inputs=n_inputs)
    if backbone_str == "resnet18":
        return WideResNet18(n_inputs=n_inputs)
    if isinstance(backbone_str, str) and "resnet34_width=" in backbone_str:
        width_text = backbone_str.split("resnet34_width=")[1]
        try:
            width = int(width_text)
        except ValueError:
            raise ConfigError(f"bad width in backbone_str {backbone_str!r}") from None
        return WideResNet34(n_inputs=n_inputs, width=width)
    if isinstance(backbone_str, str) and backbone_str.startswith("resnet18_width="):
        try:
            width = float(backbone_str.split("=", 1)[1])
        except ValueError:
            raise ConfigError(f"bad width in backbone_str {backbone_str!r}") from None
        if not 0 < width <= 4 or 64 * width != int(64 * width):
            raise ConfigError(f"width in {backbone_str!r} must make 64·W a positive integer (e.g. 0.25, 0.5, 1)")
        return WideResNet18(n_inputs=n_inputs, width=width)
    raise ConfigError(
        f"unknown backbone_str {backbone_str!r}; expected 'vanilla_resnet34', 'vanilla_resnet18', "
        "'resnet34', 'resnet18', 'resnet34_width=W' or 'resnet18_width=W'"
    )


class PoseNetwork(nn.Module):
    """Backbone + heads of a MegaPose coarse or refiner model.

    ``forward(x [B, C, 240, 320]) -> [B, n_rendered_views]`` logits for a coarse model (``[B, 1]``
    for the released one; score = sigmoid(logit)) or ``[B, 9]`` for a refiner: 6D rotation in
    ``[:, 0:6]``, then (vx, vy, vz) in ``[:, 6:9]``. A network with both heads returns the pose.
    :meth:`net_forward` returns every head by its official name (``"pose"``,
    ``"renderings_logits"``).

    Attributes: ``config`` (:class:`PoseModelConfig`), ``kind``, ``n_input_channels``,
    ``backbone_str``; after :func:`~megapose_core.models.load_pose_model` also ``run_dir`` and
    ``epoch``.
    """

    def __init__(self, backbone: nn.Module, config: PoseModelConfig) -> None:
        super().__init__()
        n_features = getattr(backbone, "n_features", None)
        assert isinstance(n_features, int), "backbone must expose an integer n_features"
        self.backbone = backbone
        # Registration order as in the official PosePredictor (pose head first).
        if config.predict_pose_update:
            self.pose_fc = nn.Linear(n_features, POSE_DIM, bias=True)
        if config.predict_rendered_views_logits:
            self.views_logits_head = nn.Linear(n_features, config.n_rendered_views, bias=True)
        self.config = config
        self.n_features = n_features
        self.run_dir: Optional[str] = None
        self.epoch: Optional[int] = None
        self.autocast_dtype: Optional[torch.dtype] = None
        self.channels_last = False
        self.cast_weights = False
        self.freeze = False
        object.__setattr__(self, "_frozen_heads", None)  # not a registered submodule (see configure_inference)
        # Training-time reparameterisation of the pose head (None = official forward); see
        # set_pose_output_scale. Checkpoints hold the folded head, so loaders never see it.
        self.pose_output_scale: Optional[torch.Tensor] = None

    # -- facts for the pipeline ------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def n_input_channels(self) -> int:
        return int(self.config.n_input_channels)

    @property
    def backbone_str(self) -> str:
        return str(self.config.backbone_str)

    @property
    def n_rendered_views(self) -> int:
        return self.config.n_rendered_views

    # -- speed options ---------------------------------------------------------------------------
    def configure_inference(
        self, autocast_dtype: Optional[torch.dtype] = None, channels_last: bool = False,
        cast_weights: bool = False, freeze: bool = False,
    ) -> "PoseNetwork":
        """Set CPU/GPU speed options; returns ``self``.

        ``autocast_dtype=torch.bfloat16`` runs the forward under ``torch.autocast`` (CPU or CUDA,
        following the input's device); outputs are cast back to float32. Results then differ from
        float32 by ~1e-2 relative, so keep it off where official numbers must be matched.
        ``cast_weights=True`` (with an ``autocast_dtype``) stores the weights in that dtype and casts the
        input once instead: no per-layer casts, which on a small network at batch 1 are ~40 % of the CPU
        time (batch-norm then also runs in that dtype). Casting rounds the weights: a later call without
        it keeps the rounded values (reload the model to get the float32 weights back).
        ``channels_last=True`` converts the weights (and each input) to NHWC, usually faster with oneDNN
        on CPU. ``torch.compile`` is optional and can wrap the configured module.
        ``freeze=True`` runs inference forwards (eval mode, no grad) through a TorchScript trace of the
        heads frozen at the first such call: the same kernels without the Python of ~50 module calls
        (about 1 ms of a small network's CPU forward at batch 1; outputs bit-identical, tested). It
        snapshots the weights of that call: configure again after changing them. Not with autocast
        (``autocast_dtype`` without ``cast_weights``).
        """
        if autocast_dtype not in (None, torch.bfloat16, torch.float16):
            raise ValueError(f"autocast_dtype must be None, bfloat16 or float16, got {autocast_dtype}")
        if cast_weights and autocast_dtype is None:
            raise ValueError("cast_weights needs an autocast_dtype (the dtype to cast the weights to)")
        if freeze and autocast_dtype is not None and not cast_weights:
            raise ValueError("freeze does not trace autocast: use cast_weights=True with an autocast_dtype")
        self.autocast_dtype = autocast_dtype
        self.cast_weights = bool(cast_weights)
        self.channels_last = bool(channels_last)
        self.freeze = bool(freeze)
        object.__setattr__(self, "_frozen_heads", None)
        self.to(dtype=autocast_dtype if cast_weights else torch.float32)
        self.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        return self

    def set_pose_output_scale(self, scale: Optional[Sequence[float]],
                              keep_outputs: bool = False) -> "PoseNetwork":
        """Multiply the 9 pose outputs by ``scale`` [9] (training only; None = official forward).

        The official outputs vx, vy are pixels of the crop (tens of px for a centimetre), while the other
        outputs are O(1): with Adam, whose steps are ~lr per weight, a head that must reach tens learns
        that part slowly. Scaling those outputs is a change of variables of the head only;
        :meth:`folded` gives the equivalent plain network (head rows and bias multiplied), which is
        what checkpoints store. ``keep_outputs=True`` divides the head rows by the scale first, so that
        the network's outputs stay what they were (the inverse of :meth:`folded`).
        """
        if scale is None:
            self.pose_output_scale = None
            return self
        if not hasattr(self, "pose_fc"):
            raise ValueError("only a network with a pose head (refiner) has pose outputs to scale")
        t = torch.as_tensor(scale, dtype=torch.float32).flatten()
        if t.shape != (POSE_DIM,) or not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
            raise ValueError(f"pose output scale must be {POSE_DIM} positive numbers, got {scale!r}")
        self.pose_output_scale = t.to(self.pose_fc.weight.device)
        if keep_outputs:
            with torch.no_grad():
                s = self.pose_output_scale.to(self.pose_fc.weight.dtype)
                self.pose_fc.weight.div_(s[:, None])
                self.pose_fc.bias.div_(s)
        return self

    def folded(self) -> "PoseNetwork":
        """A copy whose pose head includes :attr:`pose_output_scale` (the same forward, official form)."""
        frozen = self._frozen_heads  # a trace of these weights: not carried into the copy
        object.__setattr__(self, "_frozen_heads", None)
        try:
            net = copy.deepcopy(self)
        finally:
            object.__setattr__(self, "_frozen_heads", frozen)
        if net.pose_output_scale is not None:
            with torch.no_grad():
                s = net.pose_output_scale.to(net.pose_fc.weight.device, net.pose_fc.weight.dtype)
                net.pose_fc.weight.mul_(s[:, None])
                net.pose_fc.bias.mul_(s)
            net.pose_output_scale = None
        return net

    # -- forward ---------------------------------------------------------------------------------
    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Backbone features [B, n_features] (official ``net_forward`` pooling rule)."""
        feat = self.backbone(x)
        if feat.dim() == 4:
            feat = feat.flatten(2).mean(dim=-1)
        elif feat.dim() != 2:
            raise ValueError(f"backbone output must be 2-D or 4-D, got shape {tuple(feat.shape)}")
        return feat

    def _heads(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        feat = self.features(x)
        out: Dict[str, torch.Tensor] = {}
        if hasattr(self, "pose_fc"):
            out["pose"] = self.pose_fc(feat)
            if self.pose_output_scale is not None:
                out["pose"] = out["pose"] * self.pose_output_scale.to(out["pose"].dtype)
        if hasattr(self, "views_logits_head"):
            out["renderings_logits"] = self.views_logits_head(feat)
        return out

    def _run_heads(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``_heads``, through the frozen trace when ``freeze`` is on and this is an inference forward."""
        if not (self.freeze and not self.training and not torch.is_grad_enabled()):
            return self._heads(x)
        if self._frozen_heads is None:
            # TorchScript is deprecated in favour of torch.compile (no gain measured here, and minutes of
            # compilation); should a later torch drop or break it, the eager forward is used instead.
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    traced = torch.jit.trace(_Heads(self), x, strict=False, check_trace=False)
                    # optimize_numerics=False: no conv-BN folding, so the outputs stay bit-identical
                    frozen = torch.jit.freeze(traced.eval(), optimize_numerics=False)
            except Exception as e:  # noqa: BLE001 - any tracing failure: fall back, once
                warnings.warn(f"freeze: tracing the {self.kind} network failed ({type(e).__name__}: {e}); "
                              "using the eager forward", RuntimeWarning, stacklevel=2)
                self.freeze = False
                return self._heads(x)
            object.__setattr__(self, "_frozen_heads", frozen)
        return self._frozen_heads(x)

    def net_forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """All heads: ``{"pose": [B, 9]}`` and/or ``{"renderings_logits": [B, n_views]}``."""
        if x.dim() != 4 or x.shape[1] != self.n_input_channels:
            raise ValueError(
                f"{self.kind} network expects input [B, {self.n_input_channels}, H, W], "
                f"got {tuple(x.shape)}"
            )
        if self.cast_weights:
            x = x.to(dtype=self.autocast_dtype,
                     memory_format=torch.channels_last if self.channels_last else torch.contiguous_format)
            return {k: v.float() for k, v in self._run_heads(x).items()}
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.autocast_dtype is None:
            return self._run_heads(x)
        with torch.autocast(device_type=x.device.type, dtype=self.autocast_dtype):
            out = self._heads(x)
        return {k: v.float() for k, v in out.items()}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.net_forward(x)
        return out["pose"] if "pose" in out else out["renderings_logits"]


class _Heads(nn.Module):
    """``network._heads`` as a module of its own, for tracing."""

    def __init__(self, network: PoseNetwork):
        super().__init__()
        self.network = network

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        return self.network._heads(x)


def create_pose_model(config: PoseModelConfig) -> PoseNetwork:
    """Network for ``config`` with random weights, in train mode (as ``nn.Module`` defaults)."""
    if config.backbone_str is None:
        raise ConfigError("config has no backbone_str")
    backbone = make_backbone(config.backbone_str, int(config.n_input_channels))
    return PoseNetwork(backbone, config)


def random_pose_model(
    kind: str = "coarse",
    n_input_channels: Optional[int] = None,
    backbone_str: str = "vanilla_resnet34",
    seed: int = 0,
    render_size: Optional[Sequence[int]] = None,
) -> PoseNetwork:
    """Smoke-mode network with random (seeded) weights, in eval mode; no trained weights needed.

    ``render_size`` (H, W): crop size of the network (default: the official 240 x 320).

    ``kind``: ``"coarse"`` (default 9 channels, output [B, 1]) or ``"refiner"`` (default 27
    channels; 32 gives the RGB-D layout; output [B, 9]). BatchNorm running statistics are left at
    their defaults (mean 0, var 1). The refiner's ``pose_fc`` is made a near-identity update:
    weights ×0.01 and bias (1, 0, 0, 0, 1, 0, 0, 0, 1), i.e. 6D rotation ≈ identity, vx = vy ≈ 0,
    vz ≈ 1, so a refinement step from random weights stays a small pose change.
    """
    config = config_for_channels(kind, n_input_channels, backbone_str)
    config = dataclasses.replace(config, run_id=f"random-{kind}-{config.n_input_channels}ch-seed{seed}")
    if render_size is not None:
        config = dataclasses.replace(config, render_size=tuple(render_size))
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = create_pose_model(config)
        if hasattr(model, "pose_fc"):
            with torch.no_grad():
                model.pose_fc.weight.mul_(0.01)
                model.pose_fc.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1]))
    finally:
        torch.random.set_rng_state(generator_state)
    return model.eval()
