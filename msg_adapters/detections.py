"""vision_msgs/Detection2DArray -> labelled boxes."""
from __future__ import annotations

import math
from typing import NamedTuple

from vision_msgs.msg import Detection2D, Detection2DArray

MIN_BOX_SIZE_PX = 1.0


class BoxDetection(NamedTuple):
    """One 2D detection: class label, axis-aligned box (x1, y1, x2, y2) in pixels, score (None if unknown)."""
    label: str
    box: tuple[float, float, float, float]
    score: float | None


def best_hypothesis(results):
    """The ObjectHypothesisWithPose of highest finite `hypothesis.score` in `results` (the first of equal
    ones; the first one when no score is finite). `results` must not be empty."""
    def key(i):
        score = float(results[i].hypothesis.score)
        return (score if math.isfinite(score) else -math.inf, -i)
    return results[max(range(len(results)), key=key)]


def detection_to_box(det: Detection2D, image_size: tuple[int, int] | None = None) -> BoxDetection:
    """Detection2D -> BoxDetection.

    The label and score are those of the hypothesis of highest score (vision_msgs does not order `results`;
    a NaN score counts as lowest, so with no finite score the first hypothesis is taken). A rotated box
    (`bbox.center.theta` != 0) is replaced by the axis-aligned box that encloses it. With `image_size`
    (H, W) the box is clipped to the image [0, W] x [0, H].

    Raises:
        ValueError: no class hypothesis, empty class_id, non-finite box, size < 1 px, or (with image_size)
            a box that lies outside the image; the message says which.
    """
    if len(det.results) == 0:
        raise ValueError("detection has no class hypothesis (results is empty)")
    hyp = best_hypothesis(det.results).hypothesis
    label = str(hyp.class_id)
    if not label:
        raise ValueError("detection has an empty class_id")
    c, sx, sy = det.bbox.center, float(det.bbox.size_x), float(det.bbox.size_y)
    cx, cy, theta = float(c.position.x), float(c.position.y), float(c.theta)
    if not all(math.isfinite(v) for v in (cx, cy, sx, sy, theta)):
        raise ValueError(f"detection {label!r} has a non-finite box "
                         f"(center {cx}, {cy}, size {sx} x {sy}, theta {theta})")
    if sx < MIN_BOX_SIZE_PX or sy < MIN_BOX_SIZE_PX:
        raise ValueError(f"detection {label!r} has a degenerate box of {sx} x {sy} px")
    if theta != 0.0:
        ct, st = abs(math.cos(theta)), abs(math.sin(theta))
        sx, sy = sx * ct + sy * st, sx * st + sy * ct
    x1, y1, x2, y2 = cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2
    if image_size is not None:
        h, w = image_size
        x1, y1, x2, y2 = max(x1, 0.0), max(y1, 0.0), min(x2, float(w)), min(y2, float(h))
        if x2 - x1 < MIN_BOX_SIZE_PX or y2 - y1 < MIN_BOX_SIZE_PX:
            raise ValueError(f"detection {label!r} box (center {cx:.1f}, {cy:.1f}, size {sx:.1f} x {sy:.1f}) "
                             f"lies outside the {w}x{h} image")
    score = float(hyp.score)
    return BoxDetection(label, (x1, y1, x2, y2), score if math.isfinite(score) else None)


def detections_to_boxes_checked(msg: Detection2DArray, image_size: tuple[int, int] | None = None
                                ) -> tuple[list[BoxDetection], list[str]]:
    """Detection2DArray -> (accepted boxes, reasons for the rejected ones), in message order.

    See `detection_to_box` for the conversion and the reasons a detection is rejected.
    """
    boxes, rejected = [], []
    for i, det in enumerate(msg.detections):
        try:
            boxes.append(detection_to_box(det, image_size))
        except ValueError as e:
            rejected.append(f"detection {i}: {e}")
    return boxes, rejected


def detections_to_boxes(msg: Detection2DArray, image_size: tuple[int, int] | None = None) -> list[BoxDetection]:
    """Detection2DArray -> [(label, (x1, y1, x2, y2), score)] in pixels, degenerate detections left out.

    Use `detections_to_boxes_checked` to also get the reason each left-out detection was rejected.
    """
    return detections_to_boxes_checked(msg, image_size)[0]


def boxes_to_detections(boxes, header=None) -> Detection2DArray:
    """[(label, (x1, y1, x2, y2), score or None)] pixels -> Detection2DArray (the inverse of
    `detections_to_boxes`: one hypothesis per detection, axis-aligned box, score NaN when None), each
    detection with `header` (default: an empty header)."""
    from vision_msgs.msg import ObjectHypothesisWithPose
    out = Detection2DArray()
    if header is not None:
        out.header = header
    for label, (x1, y1, x2, y2), *rest in boxes:
        score = rest[0] if rest else None
        det = Detection2D()
        if header is not None:
            det.header = header
        det.bbox.center.position.x, det.bbox.center.position.y = (x1 + x2) / 2.0, (y1 + y2) / 2.0
        det.bbox.size_x, det.bbox.size_y = float(x2 - x1), float(y2 - y1)
        hyp = ObjectHypothesisWithPose()
        hyp.hypothesis.class_id = str(label)
        hyp.hypothesis.score = float("nan") if score is None else float(score)
        det.results.append(hyp)
        out.detections.append(det)
    return out
