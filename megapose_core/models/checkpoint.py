"""Official training-run folders: ``<run_dir>/config.yaml`` + ``<run_dir>/checkpoint.pth.tar``.

The checkpoint is ``{"state_dict": model.state_dict(), "epoch": epoch}`` (M
``training/utils.py:write_logs``); the official loader reads ``["state_dict"]``, renames keys of
older models (``backbone.backbone.`` → ``backbone.``, ``backbone.head.0.`` → ``views_logits_head.``,
M ``utils/models_compat.py``) and loads strictly (M ``inference/utils.py:load_pose_models``).

Safety: weights are read with ``torch.load(weights_only=True)``; a file that would need arbitrary
code to unpickle is refused with :class:`UnsafeCheckpointError` and nothing in it runs. The YAML is
read with a SafeLoader subclass (see :mod:`.config`).
"""
from __future__ import annotations

import dataclasses
import os
import pickle
import re
import tempfile
import warnings
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
import yaml

from .config import (
    RENDER_SIZE,
    PoseModelConfig,
    config_from_dict,
    load_config_yaml,
)
from .pose_network import PoseNetwork, create_pose_model

__all__ = [
    "CHECKPOINT_NAME",
    "CONFIG_NAME",
    "CheckpointError",
    "CheckpointMismatchError",
    "UnsafeCheckpointError",
    "change_keys_of_older_models",
    "infer_backbone_str",
    "load_pose_model",
    "read_checkpoint",
    "save_run_dir",
]

CONFIG_NAME = "config.yaml"
CHECKPOINT_NAME = "checkpoint.pth.tar"
PathLike = Union[str, os.PathLike]


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read as a MegaPose run checkpoint."""


class UnsafeCheckpointError(CheckpointError):
    """The checkpoint needs arbitrary code to unpickle; it was refused and nothing in it ran."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's keys or shapes do not match the network described by config.yaml."""


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------
def read_checkpoint(path: PathLike) -> Tuple[Dict[str, torch.Tensor], Optional[int]]:
    """``(state_dict, epoch)`` of a ``checkpoint.pth.tar``, loaded on CPU with ``weights_only=True``.

    Accepts the official ``{"state_dict", "epoch"}`` dict, or a bare state dict (epoch ``None``).
    Raises :class:`UnsafeCheckpointError` for pickles that reference code (classes, callables),
    :class:`CheckpointError` for unreadable or oddly shaped files.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    try:
        with warnings.catch_warnings():  # torch warns about protocol > 2 pickles; not actionable
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only load failed" not in str(e).lower():
            raise CheckpointError(f"cannot read checkpoint {path}: {e}") from None
        raise UnsafeCheckpointError(
            f"refused to load {path}: the file needs arbitrary code to unpickle (it references "
            "Python objects beyond tensors and plain containers, or it is not a torch checkpoint), "
            "so torch.load(weights_only=True) refused it and nothing in it was run. Only use "
            "checkpoints from a trusted source, saved as {'state_dict': {name: tensor}, 'epoch': int}. "
            f"Reason: {_weights_only_reason(str(e))}"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {e}") from e

    epoch: Optional[int] = None
    if isinstance(obj, Mapping) and "state_dict" in obj:
        state_dict = obj["state_dict"]
        raw_epoch = obj.get("epoch")
        if isinstance(raw_epoch, (int, float)) and not isinstance(raw_epoch, bool):
            epoch = int(raw_epoch)
        elif isinstance(raw_epoch, torch.Tensor) and raw_epoch.numel() == 1:
            epoch = int(raw_epoch.item())
    else:
        state_dict = obj
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise CheckpointError(
            f"{path} holds no state_dict: expected {{'state_dict': {{name: tensor}}, 'epoch': int}}"
        )
    bad = [k for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: state_dict entries that are not tensors: {bad[:5]}")
    return dict(state_dict), epoch


def _weights_only_reason(message: str) -> str:
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    for line in lines:
        if "GLOBAL" in line or "nsupported" in line or "not an allowed" in line:
            return line
    return lines[-1] if lines else "unknown"


def change_keys_of_older_models(state_dict: Mapping[str, Any]) -> Dict[str, Any]:
    """Official key compatibility: ``backbone.backbone.*`` → ``backbone.*``, ``backbone.head.0.*`` →
    ``views_logits_head.*``; other keys unchanged. A DataParallel ``module.`` prefix is dropped too.
    """
    out: Dict[str, Any] = {}
    for key, value in state_dict.items():
        new = key[len("module."):] if key.startswith("module.") else key
        if new.startswith("backbone.backbone."):
            new = "backbone." + new[len("backbone.backbone."):]
        elif new.startswith("backbone.head.0."):
            new = "views_logits_head." + new[len("backbone.head.0."):]
        out[new] = value
    return out


def infer_backbone_str(state_dict: Mapping[str, torch.Tensor]) -> str:
    """Guess ``backbone_str`` from (renamed) checkpoint keys: conv1 7×7 + ``fc`` → vanilla ResNet,
    5×5 without ``fc`` → WideResNet; depth from the number of layer3 blocks, width from conv1."""
    conv1 = state_dict.get("backbone.conv1.weight")
    if conv1 is None or conv1.dim() != 4:
        raise CheckpointError("cannot infer the backbone: no backbone.conv1.weight in the checkpoint")
    blocks = {
        int(m.group(1))
        for k in state_dict
        if (m := re.match(r"backbone\.layer3\.(\d+)\.", k))
    }
    depth = {6: 34, 2: 18}.get(len(blocks))
    kernel = conv1.shape[-1]
    if kernel == 7 and "backbone.fc.weight" in state_dict and depth is not None:
        return f"vanilla_resnet{depth}"
    if kernel == 5 and "backbone.fc.weight" not in state_dict and depth is not None:
        width = conv1.shape[0] / 64
        if width == 1:
            return f"resnet{depth}"
        if depth == 34 and width == int(width):
            return f"resnet34_width={int(width)}"
    raise CheckpointError(
        f"cannot infer the backbone from the checkpoint (conv1 {tuple(conv1.shape)}, "
        f"{len(blocks)} layer3 blocks); set backbone_str in config.yaml"
    )


def _check_state_dict(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor]) -> None:
    expected = model.state_dict()
    missing = [
        k for k in expected if k not in state_dict and not k.endswith("num_batches_tracked")
    ]  # BatchNorm tolerates a missing counter in pre-metadata checkpoints
    unexpected = [k for k in state_dict if k not in expected]
    wrong = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs network {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if not (missing or unexpected or wrong):
        return
    lines = ["checkpoint does not match the network built from config.yaml:"]
    for title, items in (("wrong shapes", wrong), ("missing keys", missing), ("unexpected keys", unexpected)):
        if items:
            more = f" (+{len(items) - 8} more)" if len(items) > 8 else ""
            lines.append(f"  {title} ({len(items)}): " + "; ".join(items[:8]) + more)
    try:
        guess = infer_backbone_str(state_dict)
    except CheckpointError:
        guess = None
    cfg = getattr(model, "config", None)
    if cfg is not None:
        lines.append(
            f"  config: backbone_str={cfg.backbone_str!r}, kind={cfg.kind!r}, "
            f"n_input_channels={cfg.n_input_channels}"
            + (f"; the checkpoint looks like backbone_str={guess!r}" if guess else "")
        )
    raise CheckpointMismatchError("\n".join(lines))


def load_pose_model(run_dir: PathLike, device: Union[str, torch.device] = "cpu") -> PoseNetwork:
    """Load an official (or :func:`save_run_dir`-written) run folder as a :class:`PoseNetwork`.

    Reads ``config.yaml`` (safe loader, official defaults), builds the backbone and heads it
    describes, renames old checkpoint keys, loads strictly and returns the module in eval mode on
    ``device``, with ``.config`` (:class:`PoseModelConfig`), ``.run_dir`` and ``.epoch`` set.
    """
    run_dir = Path(run_dir)
    config_path, ckpt_path = run_dir / CONFIG_NAME, run_dir / CHECKPOINT_NAME
    missing = [p.name for p in (config_path, ckpt_path) if not p.is_file()]
    if missing:
        raise FileNotFoundError(
            f"{run_dir} is not a MegaPose run folder: missing {', '.join(missing)} "
            f"(expected {CONFIG_NAME} and {CHECKPOINT_NAME})"
        )
    config = config_from_dict(load_config_yaml(config_path), run_id=run_dir.name)
    state_dict, epoch = read_checkpoint(ckpt_path)
    state_dict = change_keys_of_older_models(state_dict)
    if config.backbone_str is None:
        config = dataclasses.replace(config, backbone_str=infer_backbone_str(state_dict))
    model = create_pose_model(config)
    _check_state_dict(model, state_dict)
    model.load_state_dict(state_dict, strict=True)
    model.run_dir = str(run_dir)
    model.epoch = epoch
    return model.to(device).eval()


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------
_YAML_SCALARS = (str, int, float, bool, type(None))


def _plain(value: Any, _seen: Optional[Dict[int, Tuple[bool, Any]]] = None) -> Tuple[bool, Any]:
    """(ok, value) with tuples → lists; ok=False for what safe_dump would not write plainly
    (objects, bytes, cycles). Shared containers are converted once and stay shared."""
    if isinstance(value, _YAML_SCALARS):
        return True, value
    seen: Dict[int, Tuple[bool, Any]] = {} if _seen is None else _seen
    if not isinstance(value, (list, tuple, Mapping)):
        return False, None
    if id(value) in seen:
        return seen[id(value)]
    seen[id(value)] = (False, None)  # reached again while converting itself: a cycle
    result: Tuple[bool, Any]
    if isinstance(value, Mapping):
        out = {}
        result = (True, out)
        for k, v in value.items():
            ok, pv = _plain(v, seen)
            if not isinstance(k, str) or not ok:
                result = (False, None)
                break
            out[k] = pv
    else:
        items = [_plain(v, seen) for v in value]
        result = (all(ok for ok, _ in items), [v for _, v in items])
    seen[id(value)] = result
    return result


def _config_yaml_dict(config: PoseModelConfig) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in dict(config.raw).items():
        ok, plain = _plain(value)
        if ok and isinstance(key, str) and key not in ("is_coarse_compat", "n_input_channels"):
            out[key] = plain
    fields = config.to_dict()
    pinned = fields.pop("n_input_channels")
    render_size = fields.pop("render_size")
    fields.pop("is_coarse_compat")
    run_id = fields.pop("run_id")
    out.update(fields)
    if run_id is not None:
        out["run_id"] = run_id
    if pinned != config.formula_input_channels:
        out["n_input_channels"] = pinned  # not an official key; only this package writes it
    out.pop("render_size", None)
    if tuple(render_size) != RENDER_SIZE:
        out["render_size"] = render_size  # not an official key either: official runs are 240 x 320
    # Without this key the official loader forces depth_normalization_type="tCR_scale".
    out.setdefault("depth_augmentation", False)
    return out


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_run_dir(
    model: torch.nn.Module,
    run_dir: PathLike,
    config: Optional[Union[PoseModelConfig, Mapping[str, Any]]] = None,
    epoch: int = 0,
) -> Path:
    """Write ``model`` as an official-format run folder that :func:`load_pose_model` reads back.

    ``config.yaml``: plain YAML (as ``OmegaConf.save`` writes), the network fields of ``config``
    (default ``model.config``) plus the other plain keys of its ``raw`` dict; a mapping is read
    like a config.yaml (official defaults applied). ``checkpoint.pth.tar``:
    ``{"state_dict": model.state_dict(), "epoch": epoch}`` with CPU tensors.
    Raises ``ValueError`` when the model's parameters do not fit the config.
    """
    if config is None:
        config = getattr(model, "config", None)
        if not isinstance(config, PoseModelConfig):
            raise ValueError("model has no PoseModelConfig .config; pass config=")
    elif not isinstance(config, PoseModelConfig):
        config = config_from_dict(config)
    if config.backbone_str is None:
        raise ValueError("config has no backbone_str")
    state_dict = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with torch.device("meta"):
        reference = create_pose_model(config)
    expected = {k: tuple(v.shape) for k, v in reference.state_dict().items()}
    actual = {k: tuple(v.shape) for k, v in state_dict.items()}
    if expected != actual:
        diff = sorted(set(expected.items()) ^ set(actual.items()))[:6]
        raise ValueError(f"model parameters do not fit the config (first differences: {diff})")

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(_config_yaml_dict(config), sort_keys=False, default_flow_style=False)
    _atomic_write(run_dir / CONFIG_NAME, lambda p: Path(p).write_text(text))
    payload = {"state_dict": state_dict, "epoch": int(epoch)}
    _atomic_write(run_dir / CHECKPOINT_NAME, lambda p: torch.save(payload, p))
    return run_dir
