"""Training-run ``config.yaml``: safe parsing, the official defaults, and the network-shaping facts.

Official behaviour being matched (M ``inference/utils.py:load_cfg``,
``training/pose_models_cfg.py:check_update_config`` / ``create_model_pose``):

- the official loader uses ``yaml.UnsafeLoader``, so released files may carry Python tags
  (``!!python/object:...``, ``!!python/object/new:``, ``!!python/tuple``, ``!!python/name:``).
  :class:`PlainYamlLoader` reads them as plain dicts / lists / strings and never imports or
  constructs anything; OmegaConf-written YAML is plain already;
- missing keys get the *loader's* defaults (not TrainingConfig's), legacy ``input_strategy`` and
  old ``multiview_type`` names are updated (:func:`check_update_config`);
- input channels = (3 + input_depth) + n_rendered_views × (3 + 3·render_normals + render_depth).
"""
from __future__ import annotations

import base64
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import yaml

__all__ = [
    "ConfigError",
    "PlainYamlLoader",
    "PoseModelConfig",
    "RENDER_SIZE",
    "POSE_DIM",
    "check_render_size",
    "check_update_config",
    "config_from_dict",
    "config_for_channels",
    "count_input_channels",
    "load_config_yaml",
    "parse_config_yaml",
]

RENDER_SIZE: Tuple[int, int] = (240, 320)  # (H, W) of crops and renders; hard-coded officially
MIN_RENDER_SIZE: Tuple[int, int] = (48, 64)  # smallest crop a run of this package may ask for
POSE_DIM = 9  # refiner output: 6D rotation first, then (vx, vy, vz)

_PY = "tag:yaml.org,2002:python/"


class ConfigError(ValueError):
    """A config.yaml that cannot describe a MegaPose pose network."""


# --------------------------------------------------------------------------------------------------
# Safe YAML
# --------------------------------------------------------------------------------------------------
class PlainYamlLoader(yaml.SafeLoader):
    """SafeLoader that also accepts PyYAML's Python tags, reading them as plain data.

    - ``!!python/object:X`` mapping → dict (the object's state);
    - ``!!python/object/new:X`` / ``!!python/object/apply:X`` → their arguments list (sequence form),
      or the ``state`` dict merged with ``dictitems`` / the ``listitems`` / the ``args`` list;
    - ``!!python/tuple`` → list; ``!!python/name:X`` / ``!!python/module:X`` → the string ``"X"``;
    - ``!!python/str|unicode|bytes|int|long|float|bool|none|complex`` → that plain value;
    - any other unknown tag → the plain value of its node (str / list / dict).

    Nothing is imported, called or instantiated; recursive anchors work as in SafeLoader.
    """


def _plain_node(loader: yaml.SafeLoader, node: yaml.Node):
    if isinstance(node, yaml.MappingNode):
        return _plain_mapping(loader, node)
    if isinstance(node, yaml.SequenceNode):
        return _plain_sequence(loader, node)
    return loader.construct_scalar(node)


def _plain_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode):
    data: Dict[Any, Any] = {}
    yield data
    loader.flatten_mapping(node)
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if isinstance(key, (list, dict)):  # unhashable keys (e.g. a tagged tuple) become strings
            key = repr(key)
        data[key] = loader.construct_object(value_node)  # shallow: recursive anchors resolve


def _plain_sequence(loader: yaml.SafeLoader, node: yaml.SequenceNode):
    data: list = []
    yield data
    data.extend(loader.construct_object(child) for child in node.value)


_REDUCE_KEYS = {"args", "kwds", "state", "listitems", "dictitems"}


def _reduce_form(loader: yaml.SafeLoader, node: yaml.Node):
    """``object/new`` and ``object/apply``: keep the data, drop the callable.

    Generator (container first, filled after) so recursive anchors resolve as in SafeLoader.
    """
    if isinstance(node, yaml.SequenceNode):
        yield from _plain_sequence(loader, node)
        return
    if not isinstance(node, yaml.MappingNode):
        yield loader.construct_scalar(node)
        return
    loader.flatten_mapping(node)
    keys = [k.value if isinstance(k, yaml.ScalarNode) else None for k, _ in node.value]
    if not keys or not set(keys) <= _REDUCE_KEYS:
        yield from _plain_mapping(loader, node)
        return
    nodes = dict(zip(keys, (v for _, v in node.value)))
    state_node = nodes.get("state")
    if "dictitems" not in nodes and isinstance(state_node, yaml.MappingNode):
        # The common case: the object's state is a mapping. Share that dict (built shallowly, so
        # anchors that point back at this object resolve to it).
        yield loader.construct_object(state_node)
        return
    if state_node is not None or "dictitems" in nodes:
        merged: Dict[Any, Any] = {}
        yield merged
        parts = {k: loader.construct_object(v, deep=True) for k, v in nodes.items()}
        state, dictitems = parts.get("state"), parts.get("dictitems")
        if isinstance(state, list) and len(state) == 2 and all(
            isinstance(s, (dict, type(None))) for s in state
        ):  # (dict_state, slots_state)
            for part in state:
                merged.update(part or {})
        elif isinstance(state, dict):
            merged.update(state)
        if isinstance(dictitems, dict):
            merged.update(dictitems)
        return
    items: list = []
    yield items
    parts = {k: loader.construct_object(v, deep=True) for k, v in nodes.items()}
    source = parts.get("listitems") if parts.get("listitems") is not None else parts.get("args")
    if isinstance(source, list):
        items.extend(source)


def _python_tag(loader: yaml.SafeLoader, suffix: str, node: yaml.Node):
    kind = suffix.split(":", 1)[0]
    if kind == "object":
        return _plain_mapping(loader, node) if isinstance(node, yaml.MappingNode) else _plain_node(
            loader, node
        )
    if kind in ("object/new", "object/apply"):
        return _reduce_form(loader, node)
    if kind in ("name", "module"):
        return suffix.split(":", 1)[1] if ":" in suffix else loader.construct_scalar(node)
    if kind == "tuple":
        return _plain_sequence(loader, node) if isinstance(node, yaml.SequenceNode) else []
    if not isinstance(node, yaml.ScalarNode):
        return _plain_node(loader, node)
    text = loader.construct_scalar(node)
    if kind in ("str", "unicode"):
        return text
    if kind == "bytes":
        return base64.decodebytes(text.encode("ascii"))
    if kind in ("int", "long"):
        return loader.construct_yaml_int(node)
    if kind == "float":
        return loader.construct_yaml_float(node)
    if kind == "bool":
        return loader.construct_yaml_bool(node)
    if kind == "none":
        return None
    if kind == "complex":
        return complex(text.replace(" ", ""))
    return text


def _unknown_tag(loader: yaml.SafeLoader, node: yaml.Node):
    return _plain_node(loader, node)


PlainYamlLoader.add_multi_constructor(_PY, _python_tag)
PlainYamlLoader.add_constructor(None, _unknown_tag)


def _unwrap_omegaconf(value: Any, memo: Optional[Dict[int, Any]] = None) -> Any:
    """Collapse a pickled-OmegaConf state (``_content`` / ``_val`` / ``_metadata``) to plain data.

    Shared (aliased) containers stay shared, so an alias bomb cannot blow up; cycles stay cycles.
    """
    memo = {} if memo is None else memo
    if not isinstance(value, (dict, list)):
        return value
    if id(value) in memo:
        return memo[id(value)]
    if isinstance(value, dict):
        markers = {"_metadata", "_parent", "_flags_cache"}
        inner = "_content" if "_content" in value else "_val" if "_val" in value else None
        if inner is not None and markers & set(value):
            memo[id(value)] = None  # a node reached again through its own content
            memo[id(value)] = result = _unwrap_omegaconf(value[inner], memo)
            return result
        out: Dict[Any, Any] = {}
        memo[id(value)] = out
        for k, v in value.items():
            out[k] = _unwrap_omegaconf(v, memo)
        return out
    items: list = []
    memo[id(value)] = items
    items.extend(_unwrap_omegaconf(v, memo) for v in value)
    return items


def parse_config_yaml(text: str) -> Dict[str, Any]:
    """Parse the text of a run's config.yaml (plain, OmegaConf-written or Python-tagged) to a dict."""
    try:
        data = yaml.load(text, Loader=PlainYamlLoader)  # noqa: S506 - PlainYamlLoader is a SafeLoader
    except (yaml.YAMLError, ValueError, TypeError) as e:
        raise ConfigError(f"config.yaml is not valid YAML: {e}") from e
    data = _unwrap_omegaconf(data)
    if not isinstance(data, dict):
        raise ConfigError(f"config.yaml must hold a mapping of training options, got {type(data).__name__}")
    return data


def load_config_yaml(path: Union[str, Path]) -> Dict[str, Any]:
    """Read ``path`` (a config.yaml) with :func:`parse_config_yaml`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no config.yaml at {path}")
    return parse_config_yaml(path.read_text())


# --------------------------------------------------------------------------------------------------
# Official defaults
# --------------------------------------------------------------------------------------------------
_MULTIVIEW_RENAMES = {
    "front_3views": "TCO+front_3views",
    "front_5views": "TCO+front_5views",
    "front_1view": "TCO+front_1view",
}


def check_update_config(cfg: Mapping[str, Any]) -> Dict[str, Any]:
    """Return a copy of ``cfg`` with the official loader's updates and defaults (spec §2.3).

    Legacy ``input_strategy="input=obs+one_render"`` → a 1-view coarse model; old multiview names
    are renamed; missing keys get the loader's defaults (``render_normals=False``,
    ``n_rendered_views`` from ``n_views`` or 1, ...); without ``depth_augmentation`` the depth
    normalisation is forced to ``"tCR_scale"``.
    """
    cfg = dict(cfg)
    cfg["is_coarse_compat"] = False
    if cfg.get("input_strategy") == "input=obs+one_render":
        cfg.update(
            is_coarse_compat=True,
            n_rendered_views=1,
            multiview_type="1view_TCO",
            predict_rendered_views_logits=True,
            remove_TCO_rendering=True,
            predict_pose_update=False,
        )
    if cfg.get("multiview_type") in _MULTIVIEW_RENAMES:
        cfg["multiview_type"] = _MULTIVIEW_RENAMES[cfg["multiview_type"]]
    cfg.setdefault("predict_pose_update", True)
    cfg.setdefault("remove_TCO_rendering", False)
    cfg.setdefault("predict_rendered_views_logits", False)
    if "n_rendered_views" not in cfg:
        cfg["n_rendered_views"] = cfg.pop("n_views") if "n_views" in cfg else 1
    cfg.setdefault("render_normals", False)
    cfg.setdefault("render_depth", False)
    cfg.setdefault("input_depth", False)
    if "multiview_type" not in cfg:
        cfg["multiview_type"] = "TCO"
        if cfg["remove_TCO_rendering"]:
            raise ConfigError("remove_TCO_rendering=True needs an explicit multiview_type")
    # Official line `if not "views_inplane_rotation" not in cfg` only fires for the (never used)
    # singular key; the flag itself is unused at inference. Default it so the field always exists.
    if "views_inplane_rotation" in cfg:
        cfg["views_inplane_rotations"] = False
    cfg.setdefault("views_inplane_rotations", False)
    if "depth_augmentation" not in cfg:
        cfg["depth_normalization_type"] = "tCR_scale"
    cfg.setdefault("renderer", "panda3d")
    return cfg


def count_input_channels(
    n_rendered_views: int, render_normals: bool, render_depth: bool, input_depth: bool
) -> int:
    """Official formula: (3 + [input_depth]) + n_views × (3 + [3 if normals] + [1 if depth])."""
    per_view = 3 + (3 if render_normals else 0) + (1 if render_depth else 0)
    return 3 + (1 if input_depth else 0) + int(n_rendered_views) * per_view


# --------------------------------------------------------------------------------------------------
# The facts a pose network and its pipeline need
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseModelConfig:
    """Network-shaping options of a MegaPose run (after :func:`check_update_config`).

    ``kind`` is ``"coarse"`` (one logit per rendered view, ``views_logits_head``), ``"refiner"``
    (9 numbers, ``pose_fc``) or ``"coarse+refiner"`` (both heads). ``raw`` holds every key of the
    updated config.yaml. ``n_input_channels`` follows the official formula unless the run was
    written by :func:`~megapose_core.models.checkpoint.save_run_dir` with an explicit override.
    """

    backbone_str: Optional[str] = "vanilla_resnet34"
    n_rendered_views: int = 1
    multiview_type: str = "TCO"
    remove_TCO_rendering: bool = False
    predict_rendered_views_logits: bool = False
    predict_pose_update: bool = True
    render_normals: bool = False
    render_depth: bool = False
    input_depth: bool = False
    depth_normalization_type: str = "tCR_scale"
    views_inplane_rotations: bool = False
    renderer: str = "panda3d"
    is_coarse_compat: bool = False
    n_input_channels: Optional[int] = None
    render_size: Tuple[int, int] = RENDER_SIZE
    run_id: Optional[str] = None
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self) -> None:
        if self.n_rendered_views < 1:
            raise ConfigError(f"n_rendered_views must be >= 1, got {self.n_rendered_views}")
        if not (self.predict_pose_update or self.predict_rendered_views_logits):
            raise ConfigError(
                "config predicts nothing: both predict_pose_update and "
                "predict_rendered_views_logits are False"
            )
        if self.n_input_channels is None:
            object.__setattr__(self, "n_input_channels", self.formula_input_channels)
        elif self.n_input_channels < 1:
            raise ConfigError(f"n_input_channels must be >= 1, got {self.n_input_channels}")
        object.__setattr__(self, "render_size", check_render_size(self.render_size))

    @property
    def kind(self) -> str:
        if self.predict_pose_update and self.predict_rendered_views_logits:
            return "coarse+refiner"
        return "refiner" if self.predict_pose_update else "coarse"

    @property
    def formula_input_channels(self) -> int:
        return count_input_channels(
            self.n_rendered_views, self.render_normals, self.render_depth, self.input_depth
        )

    @property
    def n_render_channels_per_view(self) -> int:
        """Channels of one rendered view: RGB, then normals (3) and depth (1) when enabled."""
        return 3 + (3 if self.render_normals else 0) + (1 if self.render_depth else 0)

    @property
    def n_observation_channels(self) -> int:
        """Channels of the observed crop: RGB (+ depth when ``input_depth``)."""
        return 4 if self.input_depth else 3

    @property
    def requires_depth(self) -> bool:
        return bool(self.input_depth or self.render_depth)

    def to_dict(self) -> Dict[str, Any]:
        """Plain dict of the network fields (no ``raw``), YAML-safe."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "raw"}
        out["render_size"] = list(self.render_size)
        return out


_CONFIG_FIELDS = {f.name for f in dataclasses.fields(PoseModelConfig)} - {"raw", "n_input_channels", "run_id"}


def config_from_dict(
    cfg: Mapping[str, Any], *, apply_defaults: bool = True, run_id: Optional[str] = None
) -> PoseModelConfig:
    """Build a :class:`PoseModelConfig` from a parsed config.yaml (defaults applied first).

    ``backbone_str`` may be absent (a few old configs); it is then ``None`` here and must be
    inferred from the checkpoint (see ``checkpoint.infer_backbone_str``).
    """
    updated = check_update_config(cfg) if apply_defaults else dict(cfg)
    kwargs: Dict[str, Any] = {}
    for name in _CONFIG_FIELDS:
        if name in updated and updated[name] is not None:
            kwargs[name] = updated[name]
    for name in ("n_rendered_views",):
        if name in kwargs:
            kwargs[name] = _as_int(kwargs[name], name)
    for name in (
        "remove_TCO_rendering",
        "predict_rendered_views_logits",
        "predict_pose_update",
        "render_normals",
        "render_depth",
        "input_depth",
        "views_inplane_rotations",
        "is_coarse_compat",
    ):
        if name in kwargs:
            kwargs[name] = _as_bool(kwargs[name], name)
    for name in ("backbone_str", "multiview_type", "depth_normalization_type", "renderer"):
        if name in kwargs:
            kwargs[name] = str(kwargs[name])
    # Our own runs may pin a channel count that the formula does not give (smoke models).
    if updated.get("n_input_channels") is not None:
        kwargs["n_input_channels"] = _as_int(updated["n_input_channels"], "n_input_channels")
    if "backbone_str" not in kwargs:
        kwargs["backbone_str"] = None
    if run_id is None:
        run_id = updated.get("run_id") if isinstance(updated.get("run_id"), str) else None
    return PoseModelConfig(**kwargs, run_id=run_id, raw=updated)


def check_render_size(value: Any) -> Tuple[int, int]:
    """``render_size`` (H, W) of a run: crops and renders at this size (official: always 240 x 320).

    This package's own runs may use a smaller crop of the same 4:3 shape (e.g. 120 x 160, a quarter of
    the pixels), written into their config.yaml so that inference crops and renders at the same size;
    the official crop maths do not depend on it (the boxes follow the input image, K_crop scales).
    """
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ConfigError(f"render_size must be [H, W], got {value!r}")
    h, w = (_as_int(v, "render_size") for v in value)
    if 3 * w != 4 * h or h < MIN_RENDER_SIZE[0]:
        raise ConfigError(f"render_size must be [H, W] with W = 4/3 H and H >= {MIN_RENDER_SIZE[0]} "
                          f"(official [240, 320]), got {value!r}")
    return h, w


def _as_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise ConfigError(f"config field {name} must be an integer, got {value!r}")
    return int(value)


def _as_bool(value: Any, name: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.lower() in ("true", "false"):
        return value.lower() == "true"
    raise ConfigError(f"config field {name} must be a boolean, got {value!r}")


_REFINER_VIEWS_ORDER = (4, 1, 2, 3, 5, 6, 7, 8)
_MULTIVIEW_BY_VIEWS = {1: "TCO", 2: "TCO+front_1view", 4: "TCO+front_3views", 6: "TCO+front_5views"}


def config_for_channels(
    kind: str, n_input_channels: Optional[int] = None, backbone_str: str = "vanilla_resnet34"
) -> PoseModelConfig:
    """The official-like config of a ``kind`` network with ``n_input_channels`` inputs.

    9 coarse → the released coarse layout (1 view, RGB + normals); 27 refiner → 4 views RGB +
    normals; 32 refiner → RGB-D with rendered depth. Other counts are matched by the formula when
    possible; a coarse network always gets one rendered view (one logit), pinning the channel count
    when the formula cannot give it. Default channels: coarse 9, refiner 27.
    """
    if kind not in ("coarse", "refiner"):
        raise ValueError(f"kind must be 'coarse' or 'refiner', got {kind!r}")
    coarse = kind == "coarse"
    if n_input_channels is None:
        n_input_channels = 9 if coarse else 27
    n_input_channels = int(n_input_channels)
    flag_options = [  # (input_depth, render_normals, render_depth), in order of preference
        (False, True, False),
        (True, True, True),
        (False, False, False),
        (True, False, True),
        (True, True, False),
        (True, False, False),
    ]
    views_options = (1,) if coarse else _REFINER_VIEWS_ORDER
    chosen = None
    for n_views in views_options:
        for input_depth, normals, depth in flag_options:
            if count_input_channels(n_views, normals, depth, input_depth) == n_input_channels:
                chosen = (n_views, input_depth, normals, depth)
                break
        if chosen:
            break
    pinned = None
    if chosen is None:
        if not coarse and n_input_channels < 6:
            raise ValueError(f"a refiner needs at least 6 input channels, got {n_input_channels}")
        chosen = (1, False, True, False)
        pinned = n_input_channels
    n_views, input_depth, normals, depth = chosen
    if coarse:
        multiview_type, remove_tco = "1view_TCO", True
    else:
        multiview_type = _MULTIVIEW_BY_VIEWS.get(n_views, f"TCO+front_{n_views - 1}views")
        remove_tco = False
    return PoseModelConfig(
        backbone_str=backbone_str,
        n_rendered_views=n_views,
        multiview_type=multiview_type,
        remove_TCO_rendering=remove_tco,
        predict_rendered_views_logits=coarse,
        predict_pose_update=not coarse,
        render_normals=normals,
        render_depth=depth,
        input_depth=input_depth,
        depth_normalization_type="tCR_scale_clamp_center" if (input_depth or depth) else "tCR_scale",
        n_input_channels=pinned,
    )
