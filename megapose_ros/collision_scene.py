"""Which planning-scene operation each tracked object needs this frame (pure Python, no ROS).

ADD once when an object id (``<tf_prefix><label>[_n]``, see frame_names) is first seen, MOVE while it is
tracked, REMOVE when its track is lost (the id is absent from a frame) or on `clear` (~/reset, the
lifecycle cleanup).
"""
from __future__ import annotations

from typing import Any, Sequence


class CollisionScene:
    """The ids this node has added to the planning scene and their labels."""

    def __init__(self):
        self._present: dict[str, str] = {}   # object id -> label

    def update(self, objects: Sequence[tuple[str, str, Any]]) -> list[tuple[str, str, str, Any]]:
        """[(object id, label, pose)] of one frame -> [(operation, object id, label, pose or None)]: the
        REMOVEs of ids no longer seen first, then ADD or MOVE for each object, in order. An id now held by
        another label (a name freed and taken in one frame) is removed and added again."""
        seen = {object_id: label for object_id, label, _ in objects}
        ops = [("remove", oid, label, None) for oid, label in self._present.items()
               if seen.get(oid) != label]
        for object_id, label, pose in objects:
            ops.append(("move" if self._present.get(object_id) == label else "add", object_id, label, pose))
        self._present = seen
        return ops

    def clear(self) -> list[tuple[str, str, str, Any]]:
        """REMOVE for every id added and not yet removed; the scene is then empty."""
        ops = [("remove", oid, label, None) for oid, label in self._present.items()]
        self._present = {}
        return ops

    @property
    def ids(self) -> list[str]:
        return sorted(self._present)
