"""One PoseStamped topic per tracked instance: ``~/objects/<label>/pose``, ``~/objects/<label>_2/pose``, ...

The instance name is the TF child frame's without its prefix (see frame_names: the first tracked
instance of a label is ``<label>``, further ones at the same time ``<label>_2``, ``_3``, ...; a name stays
with its track). Characters a ROS name cannot hold (anything but letters, digits and ``_``) become
``_``, and a name starting with a digit gets a leading ``_``. Publishers are created on first use and
kept: a name freed by a lost track is taken by the next new instance of the label.
"""
from __future__ import annotations

import re
from typing import Any, Callable

_NOT_NAME = re.compile(r"[^A-Za-z0-9_]")


def instance_topic(instance_name: str) -> str:
    """``~/objects/<instance_name>/pose`` with `instance_name` made a valid ROS name token."""
    token = _NOT_NAME.sub("_", instance_name) or "_"
    if token[0].isdigit():
        token = "_" + token
    return f"~/objects/{token}/pose"


class InstancePublishers:
    """Publishers by instance name, created on first use by ``create(topic)``."""

    def __init__(self, create: Callable[[str], Any]):
        self._create = create
        self._publishers: dict[str, Any] = {}

    def publish(self, instance_name: str, msg: Any) -> None:
        topic = instance_topic(instance_name)
        if topic not in self._publishers:
            self._publishers[topic] = self._create(topic)
        self._publishers[topic].publish(msg)

    @property
    def topics(self) -> list[str]:
        return sorted(self._publishers)
