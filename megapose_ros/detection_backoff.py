"""Back-off of new detections whose full estimate failed, so that they do not starve the others (pure Python).

A new object's detection whose estimate fails (e.g. "no valid depth in the box" over a hole of the depth
image) would otherwise be retried on every frame, and with max_new_objects_per_frame it is the one retried
if the detector scores it highest: the other objects never get their turn. Here a failed detection is
remembered by label and box (the same object in the next frames: same label, box IoU >= `same_iou`) and
  * is not retried for 1, 2, 4, ... frames after its 1st, 2nd, 3rd ... failure in a row (at most
    `max_wait_frames`), and
  * once it may be retried again, comes after the detections that have not failed.
A detection that stops appearing is forgotten after `forget_after_frames` frames; one whose estimate
succeeds is forgotten at once. Frames are counted by `next_frame()` (frames with detections).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

Box = tuple[float, float, float, float]  # x1, y1, x2, y2 in pixels


@dataclass
class _Failure:
    label: str
    box: Box
    failures: int     # failed estimates in a row
    retry_frame: int  # first frame at which it may be estimated again
    seen_frame: int   # last frame it was among the detections


class DetectionBackoff:
    """Which new detections to estimate now, and in what order (see the module docstring).

    `iou(a, b)` is the box IoU function (x1, y1, x2, y2 boxes); detections have .label, .box, .score.
    """

    def __init__(self, iou: Callable[[Box, Box], float], same_iou: float = 0.5, max_wait_frames: int = 16,
                 forget_after_frames: int = 30):
        self._iou = iou
        self.same_iou = float(same_iou)
        self.max_wait_frames = int(max_wait_frames)
        self.forget_after_frames = int(forget_after_frames)
        self._failures: list[_Failure] = []
        self.frame = 0

    def next_frame(self) -> None:
        """Start a new frame with detections; forget the failures not seen for `forget_after_frames`."""
        self.frame += 1
        self._failures = [f for f in self._failures if self.frame - f.seen_frame <= self.forget_after_frames]

    def reset(self) -> None:
        self._failures = []

    def _find(self, det: Any) -> _Failure | None:
        best, best_iou = None, self.same_iou
        for f in self._failures:
            if f.label == det.label:
                iou = self._iou(f.box, tuple(det.box))
                if iou >= best_iou:
                    best, best_iou = f, iou
        return best

    def order(self, detections: Sequence[Any]) -> tuple[list[Any], int]:
        """(the detections that may be estimated this frame, those that never failed first, each group by
        decreasing score (None counts as 1.0); how many wait out a back-off)."""
        ready, held = [], 0
        for det in detections:
            f = self._find(det)
            if f is not None:
                f.seen_frame = self.frame
                if self.frame < f.retry_frame:
                    held += 1
                    continue
            ready.append((f is not None, -(det.score if det.score is not None else 1.0), len(ready), det))
        ready.sort(key=lambda r: r[:3])
        return [r[3] for r in ready], held

    def record(self, det: Any, ok: bool) -> None:
        """The outcome of the estimate of a new detection."""
        f = self._find(det)
        if ok:
            if f is not None:
                self._failures.remove(f)
            return
        if f is None:
            f = _Failure(det.label, tuple(det.box), 0, 0, self.frame)
            self._failures.append(f)
        f.failures += 1
        f.box, f.seen_frame = tuple(det.box), self.frame
        f.retry_frame = self.frame + 1 + min(2 ** (f.failures - 1), self.max_wait_frames)

    @property
    def waiting(self) -> int:
        """Failed detections remembered."""
        return len(self._failures)
