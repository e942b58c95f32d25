"""TF child-frame names of tracked objects, stable while an object is tracked (pure Python, no ROS).

The first instance of a label is ``<prefix><label>``, further instances ``<prefix><label>_<n>`` with
n = 2, 3, ... (the n-th instance tracked at once). A name belongs to a track id for as long as that track
lives; when the track is dropped the name is free again and the next new instance of the label takes the
lowest free one.
"""
from __future__ import annotations

from typing import Sequence


def node_frame_prefix(namespace: str, node_name: str) -> str:
    """Default TF prefix of a node: its namespace and name without the leading slash, and a slash:
    ("/", "megapose") -> "megapose/", ("/cam1", "megapose") -> "cam1/megapose/"."""
    return "/".join(p for p in (*namespace.strip("/").split("/"), node_name) if p) + "/"


class InstanceFrameNames:
    """Assigns child-frame names to (track id, label) pairs, frame after frame."""

    def __init__(self, prefix: str = "megapose/"):
        self.prefix = prefix
        self._index: dict[int, tuple[str, int]] = {}   # track id -> (label, instance number 1, 2, ...)

    def names(self, tracks: Sequence[tuple[int, str]]) -> list[str]:
        """Names of this frame's tracks, in order; tracks absent from ``tracks`` release their names."""
        alive = {track_id for track_id, _ in tracks}
        self._index = {k: v for k, v in self._index.items() if k in alive}
        out = []
        for track_id, label in tracks:
            if track_id not in self._index or self._index[track_id][0] != label:
                used = {n for l, n in self._index.values() if l == label}
                self._index[track_id] = (label, next(n for n in range(1, len(used) + 2) if n not in used))
            n = self._index[track_id][1]
            out.append(f"{self.prefix}{label}" if n == 1 else f"{self.prefix}{label}_{n}")
        return out

    def reset(self) -> None:
        """Forget every name (after ~/reset the tracks are new)."""
        self._index.clear()
