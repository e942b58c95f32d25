"""Detector class ids -> mesh labels (the `label_map` parameter; pure Python, no ROS).

A detector's ``class_id`` is often a number (``"5"``) or a COCO name (``"cup"``) rather than the name of a
mesh. ``label_map`` holds either an inline YAML map, ``{"5": obj_000005, "cup": mug}``, or the path of a
YAML file holding such a map. Keys and values are read as strings (YAML ``5:`` is the id ``"5"``). A
class id that the map does not name is kept as it is: it may already be a mesh label; if it is not, the
tracker reports it as an unknown label (a throttled warning) and ignores it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import yaml


def _as_label_map(data: object, where: str) -> dict[str, str]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ValueError(f"label_map {where} must be a map from class id to mesh label, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        if value is None or str(value) == "":
            raise ValueError(f"label_map {where}: class id {key!r} has no mesh label")
        out[str(key)] = str(value)
    return out


def parse_label_map(text: str) -> dict[str, str]:
    """The `label_map` parameter -> {class id: mesh label}; "" -> {} (class ids are the mesh labels).

    Raises:
        ValueError: neither a YAML map nor the path of a readable YAML file holding one.
    """
    text = text.strip()
    if not text:
        return {}
    try:
        inline = yaml.safe_load(text)
    except yaml.YAMLError:
        inline = None
    if isinstance(inline, Mapping):
        return _as_label_map(inline, "(inline)")
    path = Path(text).expanduser()
    if not path.is_file():
        raise ValueError(f"label_map is neither an inline YAML map nor an existing file: {text!r}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"label_map file {path}: {e}") from None
    return _as_label_map(data, f"file {path}")


def map_label(label_map: Mapping[str, str], class_id: str) -> str:
    """The mesh label of a detector's class id (the id itself when the map does not name it)."""
    return label_map.get(class_id, class_id)
