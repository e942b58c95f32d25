"""MegaPose networks and the official checkpoint loader (pure torch, no torchvision).

- :func:`load_pose_model` (run folder → eval-mode :class:`PoseNetwork`), :func:`save_run_dir`;
- :func:`random_pose_model` (smoke mode, random weights);
- :data:`NAMED_MODELS` / :func:`load_named_model` (the published ``megapose-1.0-*`` variants);
- backbones: :func:`resnet34`, :func:`resnet18` (torchvision layout), :class:`WideResNet34`,
  :class:`WideResNet18`; :func:`make_backbone` maps the official ``backbone_str``.

Speed: ``model.configure_inference(autocast_dtype=torch.bfloat16, channels_last=True)``; wrapping
in ``torch.compile`` is optional.
"""
from .checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    UnsafeCheckpointError,
    change_keys_of_older_models,
    infer_backbone_str,
    load_pose_model,
    read_checkpoint,
    save_run_dir,
)
from .config import (
    POSE_DIM,
    RENDER_SIZE,
    ConfigError,
    PlainYamlLoader,
    PoseModelConfig,
    check_update_config,
    config_for_channels,
    config_from_dict,
    count_input_channels,
    load_config_yaml,
    parse_config_yaml,
)
from .named_models import (
    MODEL_MIRRORS,
    NAMED_MODELS,
    LoadedNamedModel,
    ModelsNotFoundError,
    NamedModel,
    default_models_dir,
    get_named_model,
    load_named_model,
    resolve_named_model,
)
from .pose_network import PoseNetwork, create_pose_model, make_backbone, random_pose_model
from .resnet import BasicBlock, ResNet, resnet18, resnet34
from .wide_resnet import BasicBlockV2, WideResNet, WideResNet18, WideResNet34

__all__ = [
    "BasicBlock",
    "BasicBlockV2",
    "CheckpointError",
    "CheckpointMismatchError",
    "ConfigError",
    "LoadedNamedModel",
    "MODEL_MIRRORS",
    "ModelsNotFoundError",
    "NAMED_MODELS",
    "NamedModel",
    "POSE_DIM",
    "PlainYamlLoader",
    "PoseModelConfig",
    "PoseNetwork",
    "RENDER_SIZE",
    "ResNet",
    "UnsafeCheckpointError",
    "WideResNet",
    "WideResNet18",
    "WideResNet34",
    "change_keys_of_older_models",
    "check_update_config",
    "config_for_channels",
    "config_from_dict",
    "count_input_channels",
    "create_pose_model",
    "default_models_dir",
    "get_named_model",
    "infer_backbone_str",
    "load_config_yaml",
    "load_named_model",
    "load_pose_model",
    "make_backbone",
    "parse_config_yaml",
    "random_pose_model",
    "read_checkpoint",
    "resnet18",
    "resnet34",
    "resolve_named_model",
    "save_run_dir",
]
